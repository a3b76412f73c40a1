"""``anytalk-rt bench retarget``: retarget the rig zoo end to end, one line per rig.

Each zoo rig (:mod:`anytalk_rt.bench.rigzoo`: the built-in head as a plain 20-shape rig
without landmark ids, scaled, moved, turned, renamed) and each ``--rig`` file is
retargeted with :func:`anytalk_rt.export.retarget.retarget`; the line says the automatic
landmarks' error against the hand-assigned ones (zoo rigs only, mean over the 68 and over
the inner lips, mouth widths), the phonetic checks of the solved teacher weights on the
rig (closure on P/B/M, opening on open vowels, stillness in silence) and the seconds the
retarget took. A rig that is refused prints its one-line error instead.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from anytalk_rt.errors import AnyTalkError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bench retarget``."""
    from anytalk_rt.bench.rigzoo import FILE_CASES, TRANSFORMS

    parser.add_argument("--data", required=True, metavar="TEACHER_SET", help="teacher set to retarget with")
    parser.add_argument("--run", default=None, metavar="RUN",
                        help="student run to retarget (default: the shipped model's checkpoint)")
    parser.add_argument("--zoo", default="builtin," + ",".join(TRANSFORMS) + ",plain:renamed,scale100:renamed,anime,subset12,"
                        + ",".join(FILE_CASES),
                        metavar="LIST",
                        help="zoo rigs, comma-separated TRANSFORM[:renamed], 'anime' (warped: dlib reads no face, "
                             "the geometric fallback finds the landmarks) or 'builtin' (the reference: all 52 "
                             "shapes, hand-assigned landmarks), 'subset12' (12 shapes) or a file case ("
                             + "; ".join(f"{k}: {v}" for k, v in FILE_CASES.items()) + ") (default: builtin, all "
                             "transforms plus two renamed, anime, subset12 and the file cases; "
                             f"transforms: {', '.join(TRANSFORMS)}); '' for none")
    parser.add_argument("--rig", action="append", default=[], metavar="CHAR",
                        help="also retarget this rig file or folder (repeatable)")
    parser.add_argument("--minutes", type=float, default=0.5, help="Feat2BS fit time per rig (default 0.5)")
    parser.add_argument("--max-clips", type=int, default=None, help="use only the first N clips")
    parser.add_argument("--out", default=None, metavar="DIR", help="keep the models here (default: a temp dir)")
    parser.add_argument("--json", action="store_true", help="one JSON object per rig instead of a table")


def _zoo(spec: str, folder: Path):
    """(name, rig, hand-assigned ids on its vertices or None) per ``--zoo`` item; file cases are
    written into ``folder`` and read back."""
    from anytalk_rt.bench.rigzoo import FILE_CASES, SUBSET12, TRANSFORMS, file_rig, styled_rig, zoo_rig
    from anytalk_rt.builtin import builtin_rig

    hand = builtin_rig().landmark_vertices
    for item in filter(None, (s.strip() for s in spec.split(","))):
        if item == "anime":
            yield item, styled_rig(), hand
            continue
        if item == "builtin":
            yield item, builtin_rig(), None
            continue
        if item == "subset12":
            yield item, zoo_rig("plain", shapes=SUBSET12, rig_id="zoo_subset12"), hand
            continue
        if item in FILE_CASES:
            yield (item, *file_rig(item, folder / f"{item}_file"))
            continue
        name, _, flag = item.partition(":")
        if name not in TRANSFORMS or flag not in ("", "renamed"):
            raise AnyTalkError(f"--zoo: unknown rig '{item}' (use TRANSFORM[:renamed], anime, builtin, subset12 or "
                               f"{', '.join(FILE_CASES)}; transforms: {', '.join(TRANSFORMS)})")
        yield item, zoo_rig(name, renamed=flag == "renamed"), hand


def bench_rig(name: str, rig, hand, data: str, run, cfg, out: Path) -> dict:
    """Retarget one rig; the row of the table (``error`` set when the rig was refused). ``hand``:
    the hand-assigned landmark ids on the rig's vertices (zoo rigs), or None."""
    from anytalk_rt.bench.rigzoo import landmark_group_errors
    from anytalk_rt.export.retarget import retarget
    from anytalk_rt.train_distill.teacher.rig_checks import ensure_landmarks

    row: dict = {"rig": name}
    t0 = time.perf_counter()
    try:
        res = retarget(rig, data, out / name.replace(":", "_"), run, cfg, progress=False)
    except AnyTalkError as exc:
        row.update(error=str(exc), seconds=time.perf_counter() - t0)
        return row
    row["seconds"] = time.perf_counter() - t0
    rep = res.report
    row.update({k: rep["phonetic"].get(k) for k in ("closure", "opening", "silence")},
               landmarks=rep["landmarks"], flags=rep["flags"])
    if hand is not None:
        turned, _how = ensure_landmarks(rig)
        errs = landmark_group_errors(turned, turned.landmark_vertices, hand)
        row.update(lm_err=errs["all"], lm_err_inner=errs["inner_lips"], lm_err_groups=errs)
    return row


def _fmt(row: dict) -> str:
    def pct(v):
        return "  n/a" if v is None else f"{100 * v:5.1f}"

    if "error" in row:
        return f"{row['rig']:<22} refused in {row['seconds']:.0f} s: {row['error']}"
    lm = (f"{row['lm_err']:.3f} {row['lm_err_inner']:.3f}" if "lm_err" in row else "  n/a   n/a")
    return (f"{row['rig']:<22} {lm}  {pct(row['closure'])} {pct(row['opening'])} {pct(row['silence'])}"
            f"  {row['seconds']:6.1f}  {'; '.join(row['flags']) or 'ok'}")


def run(args: argparse.Namespace) -> int:
    """Run the bench; exit code 1 when a rig was refused or flagged."""
    from anytalk_rt.export.retarget_config import RetargetConfig

    from anytalk_rt.rig_io import load_rig

    if args.minutes < 0:
        raise AnyTalkError(f"--minutes must be >= 0, got {args.minutes:g}")
    cfg = RetargetConfig(minutes=args.minutes, max_clips=args.max_clips)
    bad = 0
    with tempfile.TemporaryDirectory(prefix="bench_retarget_") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        rigs = list(_zoo(args.zoo, out)) + [(Path(p).name, load_rig(p), None) for p in args.rig]
        if not rigs:
            raise AnyTalkError("bench retarget: no rigs (give --zoo names or --rig files)")
        if not args.json:
            print(f"{'rig':<22} lm_err inner  clos%  open% still%  seconds  flags")
        for name, rig, hand in rigs:
            row = bench_rig(name, rig, hand, args.data, args.run, cfg, out)
            bad += "error" in row or bool(row.get("flags"))
            print(json.dumps(row) if args.json else _fmt(row), flush=True)
    if not args.json:
        print("lm_err: automatic vs hand-assigned landmark vertices, mean over the 68 / inner lips, "
              "mouth widths; clos/open/still: solved teacher weights on the rig")
    return 1 if bad else 0
