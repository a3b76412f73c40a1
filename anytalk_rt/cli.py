"""The ``anytalk-rt`` command line: one entry point, sub-commands registered lazily.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``. Those modules import only light things at module level (heavy
packages such as torch are imported inside ``run``) so ``--help`` and the runtime
commands start fast. A module that is not installed is simply not offered.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from anytalk_rt.errors import AnyTalkError

#: (command, module, one-line help)
COMMANDS: list[tuple[str, str, str]] = [
    ("wav2csv", "anytalk_rt.runtime.cli_wav2csv", "convert WAV/FLAC/OGG files to blendshape curves (CSV/JSON)"),
    ("live", "anytalk_rt.runtime.cli_live", "microphone/WAV -> blendshapes over VMC, OSC or Live Link"),
    ("devices", "anytalk_rt.runtime.cli_devices", "list audio input devices"),
    ("rig", "anytalk_rt.cli_rig", "inspect rigs (glTF/GLB, OBJ folder, .npz, 'builtin')"),
    ("teacher", "anytalk_rt.train_distill.teacher.cli_teacher", "build, inspect, verify and plot teacher data sets"),
    ("train", "anytalk_rt.train_distill.student.cli_train", "distil a teacher set into the Audio2Feat/Feat2BS student"),
    ("eval", "anytalk_rt.train_distill.student.cli_eval", "measure an exported model on a teacher set (runtime path)"),
    ("export", "anytalk_rt.export.cli_export", "export a trained run to ONNX with its model card"),
    ("render", "anytalk_rt.train_distill.teacher.video.cli_render", "render a rig animation to video"),
    ("retarget", "anytalk_rt.export.cli_retarget", "retarget the student to a new rig"),
    ("bench", "anytalk_rt.bench.cli", "benchmarks: solver, student, live"),
]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every installed sub-command."""
    from anytalk_rt import __version__

    parser = argparse.ArgumentParser(
        prog="anytalk-rt",
        description="AnyTalk-RT: speech to face animation for any character, in real time.",
    )
    parser.add_argument("--version", action="version", version=f"anytalk-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name, help_text in COMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                continue  # command not part of this installation (yet)
            raise
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code (also used by ``sys.exit``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 1
    try:
        return int(args._run(args) or 0)
    except AnyTalkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # an internal bug: still one line unless debugging
        if os.environ.get("ANYTALK_DEBUG"):
            raise
        print(f"internal error: {type(exc).__name__}: {exc} (set ANYTALK_DEBUG=1 for a traceback; "
              "please report it)", file=sys.stderr)
        return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
