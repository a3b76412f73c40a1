"""``anytalk-rt wav2csv``: convert audio files to blendshape curves (Live Link Face CSV,
plain CSV or JSON) with the student model.

One input and an output path that is not a folder -> that file. Several inputs, or a
folder -> OUT is a folder (created) and each output is named after its input. A file
that fails prints one ``error:`` line and the others still convert; the exit code is
non-zero if any failed. Outputs are written atomically: never a partial file.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

#: Exit code when at least one file of a batch failed (same as a user error).
EXIT_FAILED = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``wav2csv`` options."""
    parser.add_argument("inputs", nargs="+", metavar="IN",
                        help="audio files (WAV/FLAC/OGG/...) or folders of them")
    parser.add_argument("-o", "--output", required=True, metavar="OUT",
                        help="output file (one input) or folder (several inputs / a folder)")
    parser.add_argument("--model", metavar="PATH", default=None,
                        help="student ONNX model (default: the built-in model)")
    parser.add_argument("--lookahead", choices=("default", "low"), default=None,
                        help="built-in model variant: 'default' (<= 100 ms lookahead) or "
                             "'low' latency (20 ms lookahead); not with --model")
    parser.add_argument("--fps", type=float, default=60.0, help="output frames per second (default 60)")
    parser.add_argument("--format", choices=("llf", "plain", "json"), default=None,
                        help="llf: Live Link Face CSV (default for ARKit models); plain: time + one "
                             "column per shape (default for models with the rig's own names); json")
    parser.add_argument("--map", metavar="MAP.json", default=None,
                        help="rename/mix an ARKit model's output into a rig's own shape names "
                             "(target -> {ARKit source: weight}; see docs/RETARGET.md)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _collect_inputs(specs: list[str]) -> tuple[list[Path], list[str], bool]:
    """(files, problems, folder_given): folders expand to their audio files, sorted."""
    from anytalk_rt.runtime.audio_io import list_audio_files

    files: list[Path] = []
    problems: list[str] = []
    folder_given = False
    for spec in specs:
        p = Path(spec)
        if p.is_dir():
            folder_given = True
            found = list_audio_files(p)
            if not found:
                problems.append(f"{p}: folder contains no audio files")
            files.extend(found)
        else:
            files.append(p)  # missing files are reported per file by read_audio
    return files, problems, folder_given


def _output_names(files: list[Path], ext: str) -> list[str]:
    """Output file names after the inputs; clashes (a.wav + a.flac) keep the input suffix."""
    stems = [f.stem for f in files]
    names: list[str] = []
    used: set[str] = set()
    for f, stem in zip(files, stems):
        base = stem if stems.count(stem) == 1 else f"{stem}_{f.suffix.lstrip('.').lower()}"
        name, k = base + ext, 2
        while name in used:  # same name from different folders
            name, k = f"{base}_{k}{ext}", k + 1
        used.add(name)
        names.append(name)
    return names


def plan_outputs(files: list[Path], output: str, ext: str, folder_given: bool) -> list[Path]:
    """Output path for each input file (creates the output folder in batch mode)."""
    from anytalk_rt.errors import AnyTalkError

    out = Path(output)
    single = len(files) == 1 and not folder_given
    if single and not (out.is_dir() or output.endswith(("/", os.sep))):
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            raise AnyTalkError(f"{out}: output folder '{parent}' does not exist; create it first")
        return [out]
    if out.exists() and not out.is_dir():
        raise AnyTalkError(f"{out}: is a file, but several inputs need an output folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AnyTalkError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from exc
    return [out / n for n in _output_names(files, ext)]


def _model_path(args: argparse.Namespace) -> Path:
    """The ONNX model to use: ``--model`` or the built-in variant picked by ``--lookahead``."""
    from anytalk_rt.errors import AnyTalkError

    from anytalk_rt.runtime.models import builtin_model_path, resolve_model

    if args.model is not None:
        if args.lookahead is not None:
            raise AnyTalkError("--lookahead picks a built-in model; leave it out when giving --model")
        return resolve_model(args.model)  # a file, or a folder holding one
    return builtin_model_path("lowlatency" if args.lookahead == "low" else "default")


def _format_for(requested: str | None, names: list[str]) -> str:
    """The output format: as requested, else llf for ARKit names and plain for a rig's own."""
    from anytalk_rt.errors import AnyTalkError

    from anytalk_rt.runtime.writers import is_arkit_model

    arkit = is_arkit_model(names)
    if requested is None:
        return "llf" if arkit else "plain"
    if requested == "llf" and not arkit:
        raise AnyTalkError("--format llf writes the 52 ARKit columns, but this model's shapes are the rig's "
                           f"own ({', '.join(names[:4])}...); use --format plain or json")
    return requested


def run(args: argparse.Namespace) -> int:
    """Convert every input; returns 0 if all converted, :data:`EXIT_FAILED` otherwise."""
    from tqdm import tqdm

    from anytalk_rt.errors import AnyTalkError

    from anytalk_rt.runtime.audio_io import read_audio, to_mono
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.namemap import apply_name_map
    from anytalk_rt.runtime.writers import FORMATS, write_curves

    if not (0 < args.fps <= 1000):
        raise AnyTalkError(f"--fps must be in (0, 1000], got {args.fps:g}")
    files, problems, folder_given = _collect_inputs(args.inputs)
    if not files:
        raise AnyTalkError("; ".join(problems) or "no input files given")
    model = _model_path(args)
    engine = StreamingEngine(model)  # a bad model stops everything (ModelError), before any output
    names = list(engine.card.shape_names)
    mapping = None
    if args.map is not None:
        from anytalk_rt.runtime.namemap import load_name_map, map_matrix

        mapping = load_name_map(args.map)
        map_matrix(mapping, names)  # a map naming shapes the model lacks fails before any output
        names = list(mapping)
    fmt = _format_for(args.format, names)
    outputs = plan_outputs(files, args.output, FORMATS[fmt], folder_given)

    failed = len(problems)
    for msg in problems:
        print(f"error: {msg}", file=sys.stderr)
    bar = tqdm(list(zip(files, outputs)), unit="file", disable=args.no_progress or len(files) < 2,
               file=sys.stderr)
    for src, dst in bar:
        bar.set_postfix_str(src.name, refresh=False)
        try:
            audio, sr = read_audio(src)
            times, weights, _feats = engine.convert(to_mono(audio), sr, args.fps)
            if mapping is not None:
                weights, _ = apply_name_map(weights, engine.card.shape_names, mapping)
            meta = {"source": src.name, "model": model.name, "duration_s": round(len(audio) / sr, 6)}
            write_curves(dst, fmt, times, weights, names, args.fps, meta)
        except AnyTalkError as exc:
            failed += 1
            tqdm.write(f"error: {exc}", file=sys.stderr)
    bar.close()
    n_ok = len(files) - (failed - len(problems))
    if len(files) > 1:
        print(f"converted {n_ok} of {len(files)} file(s) -> {args.output}"
              + (f"; {failed} failed" if failed else ""), file=sys.stderr)
    return EXIT_FAILED if failed else 0
