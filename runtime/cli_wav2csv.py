"""``anytalk-rt wav2csv``: convert audio files to blendshape curves (Live Link Face CSV,
plain CSV or JSON) with the student model.

One input and an output path that is not a folder -> that file, in the format its
extension names (``.json``; ``.csv``: LLF or plain, see ``--format``). Several inputs,
or a folder -> OUT is a folder (created) and each output is named after its input
(``--recursive``: subfolders too, mirrored in OUT; what a folder holds besides audio is
reported, one line). A file that fails prints one ``error:`` line and the others still
convert; the exit code is non-zero if any failed. Outputs are written atomically (never
a partial file), in flat memory for audio of any length, and never over an input.
A float file whose samples go beyond +-1 is scaled to a peak of 1, with one warning line.

The curves go through live's post-processing chain with live's defaults (closure-preserving
smoothing, silence gate; blinks only with ``--blinks``), so a ``live --input-wav F --record``
take matches ``wav2csv F``; ``--raw`` writes the model's output as it is.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from anytalk_rt.runtime.post_options import add_post_arguments

#: Exit code when at least one file of a batch failed (same as a user error).
EXIT_FAILED = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``wav2csv`` options."""
    parser.add_argument("inputs", nargs="+", metavar="IN",
                        help="audio files (WAV/FLAC/OGG/...) or folders of them")
    parser.add_argument("-o", "--output", required=True, metavar="OUT",
                        help="output file (one input) or folder (several inputs / a folder)")
    parser.add_argument("--model", metavar="PATH", default=None,
                        help="student ONNX model, a model folder or a built-in name, default / "
                             "lowlatency (default: the built-in default model)")
    parser.add_argument("--lookahead", choices=("default", "low"), default=None,
                        help="built-in model variant: 'default' (<= 100 ms lookahead) or "
                             "'low' latency (20 ms lookahead); not with --model")
    parser.add_argument("--fps", type=float, default=60.0, help="output frames per second (default 60)")
    parser.add_argument("--format", choices=("llf", "plain", "json"), default=None,
                        help="llf: Live Link Face CSV (default for ARKit models); plain: time + one "
                             "column per shape (default for models with the rig's own names); json "
                             "(default for an output file named .json)")
    parser.add_argument("--map", metavar="MAP.json", default=None,
                        help="rename/mix an ARKit model's output into a rig's own shape names "
                             "(target -> {ARKit source: weight}; see docs/RETARGET.md)")
    parser.add_argument("--recursive", action="store_true",
                        help="folders: convert the audio in their subfolders too (mirrored in OUT)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("-q", "--quiet", action="store_true", help="no 'wrote ...' / summary line")
    add_post_arguments(parser, offline=True)


def _collect_inputs(specs: list[str], recursive: bool) -> tuple[list[tuple[Path, Path]], list[str], list[str], bool]:
    """(files, problems, notes, folder_given): files as (path, output subfolder), folders
    expanded to their audio files (sorted); notes say what a folder held besides audio."""
    from anytalk_rt.runtime.audio_io import scan_audio_folder

    files: list[tuple[Path, Path]] = []
    problems: list[str] = []
    notes: list[str] = []
    folder_given = False
    for spec in specs:
        p = Path(spec)
        if p.is_dir():
            folder_given = True
            found, skipped = scan_audio_folder(p, recursive)
            if not found:
                problems.append(f"{p}: folder contains no audio files"
                                + ("" if recursive or not any(s.is_dir() for s in skipped)
                                   else " (it has subfolders: add --recursive)"))
            files.extend((f, f.parent.relative_to(p)) for f in found)
            if skipped and found:
                notes.append(_skipped_note(p, skipped))
        else:
            files.append((p, Path()))  # missing files are reported per file by open_audio
    return files, problems, notes, folder_given


def _skipped_note(folder: Path, skipped: list[Path]) -> str:
    """One line naming what a folder scan left out."""
    dirs = [s for s in skipped if s.is_dir()]
    others = [s for s in skipped if not s.is_dir()]
    parts = []
    if dirs:
        parts.append(f"{len(dirs)} subfolder(s) ({', '.join(d.name for d in dirs[:3])}"
                     f"{', ...' if len(dirs) > 3 else ''}; add --recursive)")
    if others:
        parts.append(f"{len(others)} file(s) that are not audio by their extension "
                     f"({', '.join(o.name for o in others[:3])}{', ...' if len(others) > 3 else ''})")
    return f"{folder}: skipped " + " and ".join(parts)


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


def plan_outputs(files: list[tuple[Path, Path]], output: str, ext: str, folder_given: bool) -> list[Path]:
    """Output path for each (input file, output subfolder) (creates the output folder in batch mode)."""
    from anytalk_rt.errors import AnyTalkError
    from anytalk_rt.runtime.writers import FORMATS

    out = Path(output)
    if _single_output(files, output, folder_given):
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            raise AnyTalkError(f"{out}: output folder '{parent}' does not exist; create it first")
        return [out]
    why = "a folder input" if folder_given else "several inputs" if len(files) > 1 else "an OUT ending in /"
    if out.exists() and not out.is_dir():
        raise AnyTalkError(f"{out}: is a file, but {why} needs an output folder; give a folder name")
    if not out.exists() and out.suffix.lower() in set(FORMATS.values()):
        # A new folder named like an output file ('take.csv') is almost always a slip.
        raise AnyTalkError(f"{out}: {why} needs an output folder, and this is named like a "
                           f"{out.suffix} file; give a folder name (e.g. {out.with_suffix('')}/)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AnyTalkError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from exc
    plan: list[Path] = [out] * len(files)
    for sub in dict.fromkeys(rel for _, rel in files):  # names are unique within each subfolder
        picked = [i for i, (_, rel) in enumerate(files) if rel == sub]
        for i, name in zip(picked, _output_names([files[i][0] for i in picked], ext)):
            plan[i] = out / sub / name
    return plan


def _single_output(files: list[tuple[Path, Path]], output: str, folder_given: bool) -> bool:
    """True when OUT names one output file (one input file, OUT not a folder)."""
    return len(files) == 1 and not folder_given and not (Path(output).is_dir() or output.endswith(("/", os.sep)))


def _same_file(a: Path, b: Path) -> bool:
    """True when ``a`` and ``b`` are one file (links included): by device and inode where
    both exist, else by resolved path."""
    try:
        sa, sb = os.stat(a), os.stat(b)
        return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)
    except OSError:
        return a.resolve() == b.resolve()


def _refuse_overwriting_inputs(files: list[Path], outputs: list[Path]) -> None:
    """Raise when an output would replace an input file (it would destroy the audio)."""
    from anytalk_rt.errors import AnyTalkError

    for dst in outputs:
        for src in files:
            if _same_file(src, dst):
                raise AnyTalkError(f"{dst}: is the input file {src}; writing there would destroy the audio, "
                                   "give another output name")


def _model_path(args: argparse.Namespace) -> Path:
    """The ONNX model to use: ``--model`` or the built-in variant picked by ``--lookahead``."""
    from anytalk_rt.errors import AnyTalkError

    from anytalk_rt.runtime.models import builtin_model_path, resolve_model

    if args.model is not None:
        if args.lookahead is not None:
            raise AnyTalkError("--lookahead picks a built-in model; leave it out when giving --model")
        return resolve_model(args.model)  # a file, or a folder holding one
    return builtin_model_path("lowlatency" if args.lookahead == "low" else "default")


def _format_for(requested: str | None, names: list[str], single_out: Path | None) -> str:
    """The output format: as requested; else from a single output file's extension
    (.json -> json, .csv -> the default), the default being llf for ARKit names and
    plain for a rig's own."""
    from anytalk_rt.errors import AnyTalkError

    from anytalk_rt.runtime.writers import is_arkit_model

    arkit = is_arkit_model(names)
    if requested is None and single_out is not None:
        ext = single_out.suffix.lower()
        if ext == ".json":
            return "json"
        if ext != ".csv":
            raise AnyTalkError(f"{single_out}: cannot tell the output format from '{ext or 'no extension'}'; "
                               "name it .csv or .json, or give --format")
    if requested is None:
        return "llf" if arkit else "plain"
    if requested == "llf" and not arkit:
        raise AnyTalkError("--format llf writes the 52 ARKit columns, but this model's shapes are the rig's "
                           f"own ({', '.join(names[:4])}...); use --format plain or json")
    return requested


def _say(msg: str, file=None) -> None:
    """Print a line to ``file`` (stderr) when there is no progress bar to write around."""
    print(msg, file=file or sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Convert every input; returns 0 if all converted, :data:`EXIT_FAILED` otherwise."""
    from anytalk_rt.errors import AnyTalkError

    from anytalk_rt.runtime.audio_io import open_audio
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.file_convert import convert_stream
    from anytalk_rt.runtime.postprocess import post_config_from_args
    from anytalk_rt.runtime.writers import FORMATS, curve_file

    if not (0 < args.fps <= 1000):
        raise AnyTalkError(f"--fps must be in (0, 1000], got {args.fps:g}")
    post = post_config_from_args(args)
    entries, problems, notes, folder_given = _collect_inputs(args.inputs, args.recursive)
    if not entries:
        raise AnyTalkError("; ".join(problems) or "no input files given")
    files = [f for f, _ in entries]
    single = _single_output(entries, args.output, folder_given)
    if single:  # before the format check: '-o x.wav' is first of all the input itself
        _refuse_overwriting_inputs(files, [Path(args.output)])
    model = _model_path(args)
    engine = StreamingEngine(model)  # a bad model stops everything (ModelError), before any output
    names = list(engine.card.shape_names)
    mapping = None
    if args.map is not None:
        from anytalk_rt.runtime.namemap import load_name_map, map_matrix

        mapping = load_name_map(args.map)
        map_matrix(mapping, names)  # a map naming shapes the model lacks fails before any output
        names = list(mapping)
    fmt = _format_for(args.format, names, Path(args.output) if single else None)
    outputs = plan_outputs(entries, args.output, FORMATS[fmt], folder_given)
    _refuse_overwriting_inputs(files, outputs)

    failed = len(problems)
    for msg in problems:
        print(f"error: {msg}", file=sys.stderr)
    for msg in notes:
        print(f"warning: {msg}", file=sys.stderr)
    jobs = list(zip(files, outputs))
    bar, say = None, _say
    if len(files) >= 2 and not args.no_progress:
        from tqdm import tqdm  # only for a batch: importing it costs a tenth of a second

        bar, say = tqdm(jobs, unit="file", file=sys.stderr), tqdm.write
    for src, dst in bar if bar is not None else jobs:
        if bar is not None:
            bar.set_postfix_str(src.name, refresh=False)
        try:
            dst.parent.mkdir(parents=True, exist_ok=True)  # --recursive subfolders
            with open_audio(src) as reader:
                scaled = reader.fit_range()
                if scaled:
                    say(f"warning: {scaled}", file=sys.stderr)
                meta = {"source": src.name, "model": model.name, "duration_s": 0.0}
                with curve_file(dst, fmt, names, args.fps, meta) as writer:
                    done = convert_stream(engine, reader, writer, args.fps, mapping, post)
            if done.gate_opened is False:
                say(f"warning: {src}: the silence gate never opened (the input stays below "
                    f"{post.gate.open_db:g} dBFS), so the mouth stays shut; lower --gate-open-db "
                    "or give --no-gate", file=sys.stderr)
            if single and not args.quiet:
                print(f"wrote {dst} ({done.frames} frames at {args.fps:g} fps, {done.duration_s:.2f} s)")
        except AnyTalkError as exc:
            failed += 1
            say(f"error: {exc}", file=sys.stderr)
    if bar is not None:
        bar.close()
    n_ok = len(files) - (failed - len(problems))
    if len(files) > 1 and not args.quiet:
        print(f"converted {n_ok} of {len(files)} file(s) -> {args.output}"
              + (f"; {failed} failed" if failed else ""), file=sys.stderr)
    return EXIT_FAILED if failed else 0
