"""The ``anytalk-rt`` command line: one entry point, sub-commands imported on demand.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``. Only the chosen sub-command's module is imported (``--help`` imports
none), so start-up pays for nothing it does not run. Those modules import only light things
at module level (heavy packages such as torch are imported inside ``run``). A command whose
optional packages are missing (a base install has no torch) says which extra to install.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.extras import missing_message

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
    ("bench", "anytalk_rt.bench.cli", "benchmarks: solver, student, live, files, relay, noise, retarget, quality"),
]


def _command_in(argv: list[str]) -> str | None:
    """The sub-command named in ``argv``: its first word that is not an option."""
    for arg in argv:
        if arg == "--":
            return None
        if not arg.startswith("-"):
            return arg
    return None


def build_parser(command: str | None = None, *, load_all: bool = True) -> argparse.ArgumentParser:
    """The argument parser with every sub-command listed (from the table alone).

    Only ``command``'s module is imported and its options added; with no ``command``,
    every module when ``load_all`` (else none: enough for the top-level ``--help``).
    Raises ``ModuleNotFoundError`` when that module or one of its imports is missing.
    """
    from anytalk_rt import __version__

    parser = argparse.ArgumentParser(
        prog="anytalk-rt",
        description="AnyTalk-RT: speech to face animation for any character, in real time.",
    )
    parser.add_argument("--version", action="version", version=f"anytalk-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if command == name or (command is None and load_all):
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def _label(parser: argparse.ArgumentParser | None, argv: list[str], command: str) -> str:
    """``command`` plus its nested sub-command when ``argv`` names one (``bench student``)."""
    words = [a for a in argv if not a.startswith("-")]
    nxt = words[1] if len(words) > 1 else None
    sub = parser
    for name in (command, nxt):
        choices = [a.choices for a in (sub._actions if sub else ())  # argparse keeps them there
                   if isinstance(a, argparse._SubParsersAction)]
        sub = choices[0].get(name) if choices and name else None
        if sub is None:
            return command
    return f"{command} {nxt}"


def _missing(command: str | None, label: str, exc: ModuleNotFoundError) -> str | None:
    """The one-line error for a missing module, or None when it is not an optional package."""
    module_name = {n: m for n, m, _ in COMMANDS}.get(command or "", "")
    if exc.name and module_name.startswith(exc.name):
        return f"'anytalk-rt {command}' is not part of this installation (no module {exc.name})"
    return missing_message(label, exc.name or "")


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code (also used by ``sys.exit``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command_in(argv)
    if command not in {name for name, _, _ in COMMANDS}:
        command = None  # no or an unknown command: argparse prints the help or the choices
    parser = None
    try:
        parser = build_parser(command, load_all=False)
        args = parser.parse_args(argv)
        if not getattr(args, "_run", None):
            parser.print_help()
            return 1
        return int(args._run(args) or 0)
    except ModuleNotFoundError as exc:  # e.g. torch on a base install, at import or in run()
        message = _missing(command, _label(parser, argv, command or ""), exc)
        if message is None:
            return _internal_error(exc)
        print(f"error: {message}", file=sys.stderr)
        return 2
    except AnyTalkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # noqa: BLE001 - an internal bug: one line, or re-raised when debugging
        return _internal_error(exc)


def _internal_error(exc: Exception) -> int:
    """An internal bug: still one line (exit 3) unless ANYTALK_DEBUG asks for the traceback."""
    if os.environ.get("ANYTALK_DEBUG"):
        raise exc
    print(f"internal error: {type(exc).__name__}: {exc} (set ANYTALK_DEBUG=1 for a traceback; "
          "please report it)", file=sys.stderr)
    return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
