"""``anytalk-rt bench noise``: noise never moves the mouth; speech under noise still does.

Measures only. Per model (``--models``, default ``default,lowlatency``, plus ``--model``):

* **case A** — each noise of :mod:`anytalk_rt.bench.noise_sources` alone at each
  ``--levels`` (dBFS RMS): is the mouth closed and still through wav2csv's chain?
* **case B** — a small held-out TTS teacher set (``teacher build --source phonetic
  --clips N --seed S``, cached in ``--work-dir``; or ``--data SET``) clean and with each ``--under`` noise
  at ``--snr`` dB: closure on P/B/M, opening on open vowels, lip-gap correlation
  against the clean teacher.

The arithmetic and the path are in :mod:`anytalk_rt.bench.noise_cases`. The noises are
seeded (``--seed``) and kept in the work dir, so runs repeat exactly.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from anytalk_rt.errors import AnyTalkError


def _csv(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def _floats(s: str) -> list[float]:
    try:
        return [float(x) for x in _csv(s)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: give numbers separated by commas, e.g. -50,-35,-20") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``bench noise`` options."""
    parser.add_argument("--models", type=_csv, default=["default", "lowlatency"],
                        help="built-in models to measure, comma separated (default default,lowlatency)")
    parser.add_argument("--model", default=None, help="also measure this .onnx model or model folder")
    parser.add_argument("--noises", type=_csv, default=None,
                        help="case A noises (default: all of keyboard,mouse,fan,breathing,music,game,babble,chorale "
                             "that can be made here)")
    parser.add_argument("--levels", type=_floats, default=[-50.0, -35.0, -20.0],
                        help="case A noise levels, dBFS RMS (default -50,-35,-20; write --levels=-40,-30)")
    parser.add_argument("--seconds", type=float, default=8.0, help="case A clip length, s (default 8)")
    parser.add_argument("--under", type=_csv, default=["music", "babble"],
                        help="case B noises under the speech (default music,babble; 'none': clean only)")
    parser.add_argument("--snr", type=float, default=10.0, help="case B speech-to-noise ratio, dB (default 10)")
    parser.add_argument("--clips", type=int, default=8, help="case B teacher clips (default 8; 0 skips case B)")
    parser.add_argument("--data", default=None,
                        help="case B on this teacher set's first --clips clips instead of building one")
    parser.add_argument("--seed", type=int, default=2026,
                        help="seed of the noises and the held-out set (default 2026; training sets use 0)")
    parser.add_argument("--work-dir", default=None,
                        help="cache of the noises and the teacher set (default $ANYTALK_CACHE/bench-noise)")
    parser.add_argument("--level-norm", action=argparse.BooleanOptionalAction, default=None,
                        help="run wav2csv's chain with (or without) the input level normaliser "
                             "(default: the chain's default)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")


def _check(args: argparse.Namespace) -> list[str]:
    import sys

    from anytalk_rt.bench.noise_sources import NOISES, available

    noises = args.noises
    if noises is None:  # every noise that can be made here
        noises = [n for n in NOISES if available(n) is None]
        for n in NOISES:
            if available(n):
                print(f"note: skipping noise {n}: {available(n)}", file=sys.stderr)
    under = [] if args.under == ["none"] else args.under
    for n in noises + under:
        if n not in NOISES:
            raise AnyTalkError(f"unknown noise {n!r}; choose from {', '.join(NOISES)}")
    if not args.seconds > 0.5:
        raise AnyTalkError("--seconds must be > 0.5")
    if args.clips < 0:
        raise AnyTalkError("--clips must be >= 0")
    if not args.levels:
        raise AnyTalkError("--levels needs at least one level, e.g. -50,-35,-20")
    if any(lv > 0 for lv in args.levels):
        raise AnyTalkError("--levels are dBFS and must be <= 0, e.g. -50,-35,-20")
    if not args.models and args.model is None:
        raise AnyTalkError("no model to measure: give --models default,lowlatency or --model PATH")
    return noises


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Run both cases on every model; returns the JSON-able result."""
    import tempfile

    from anytalk_rt.bench import noise_cases
    from anytalk_rt.bench.noise_cases import case_a, case_b, teacher_set
    from anytalk_rt.bench.noise_sources import make_noise
    from anytalk_rt.builtin import cache_dir
    from anytalk_rt.train_distill.student.evaluate import open_engine
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    noises = _check(args)
    noise_cases.LEVEL_NORM = getattr(args, "level_norm", None)
    under = [] if args.under == ["none"] else args.under
    work = Path(args.work_dir) if args.work_dir else cache_dir() / "bench-noise"
    work.mkdir(parents=True, exist_ok=True)
    models = list(args.models) + ([args.model] if args.model else [])
    engines = [(m, open_engine(m)) for m in models]  # bad model names fail before any work
    t0 = time.time()
    a_noise = {n: make_noise(n, args.seconds, args.seed, work / "noises") for n in noises}
    ts, ids = None, []
    if args.clips:
        ts = TeacherSet(args.data) if args.data else teacher_set(work, args.clips, args.seed)
        ids = ts.ids()[:args.clips]
    b_len = 1.7 * sum(ts.clip(c).duration for c in ids) + 10.0 if ts is not None else 0.0
    b_noise = {n: make_noise(n, round(b_len), args.seed + 1, work / "noises") for n in under}
    rows_a, rows_b = [], []
    with tempfile.TemporaryDirectory(dir=work) as tmp:
        for name, eng in engines:
            rows_a += case_a(eng, name, a_noise, args.levels, Path(tmp))
            if ts is not None:
                rows_b += case_b(eng, name, ts, ids, b_noise, args.snr, Path(tmp))
    return {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "models": models,
            "path": "wav2csv: engine streaming path + PostChain (PostConfig.offline: smoothing, gate)",
            "seed": args.seed, "case_a": {"seconds": args.seconds, "levels_dbfs": list(args.levels),
                                          "rows": rows_a},
            "case_b": {"snr_db": args.snr, "clips": len(ids),
                       "teacher_set": str(ts.dir) if ts is not None else None, "rows": rows_b},
            "wall_s": round(time.time() - t0, 1)}


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _num(x: float | None, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def format_tables(res: dict[str, Any]) -> str:
    """The two cases as text tables."""
    a = res["case_a"]
    lines = [(f"case A: noise alone, {a['seconds']:g} s per clip, through wav2csv's chain "
             "(still = closed and < 0.5 units/s; * speech-like, may move the mouth)"),
             (f"{'model':<11} {'noise':<11} {'level':>6} {'peak':>6} {'gate':>5} {'still':>7} "
             f"{'max_gap':>8} {'max_speed':>9} {'raw_still':>9}")]
    for r in a["rows"]:
        noise = r["noise"] + ("*" if r["speech_like"] else "")
        gate = {True: "open", False: "shut", None: "-"}[r["gate_opened"]]
        lines.append(f"{r['model']:<11} {noise:<11} {r['level_dbfs']:>6.0f} {r['peak_hop_dbfs']:>6.1f} "
                     f"{gate:>5} {_pct(r['still']):>7} {_num(r['max_gap'], '.3f'):>8} "
                     f"{_num(r['max_speed'], '.2f'):>9} {_pct(r['raw_still']):>9}")
    b = res["case_b"]
    if b["rows"]:
        lines += ["", (f"case B: speech with noise under it at {b['snr_db']:g} dB SNR, {b['clips']} held-out "
                      "TTS clips (lip_gap_r: against the clean teacher)"),
                  f"{'model':<11} {'condition':<10} {'closure':>8} {'opening':>8} {'silence':>8} {'lip_gap_r':>9}"]
        r0 = b["rows"][0]
        lines.insert(len(lines) - 1, f"({r0['closure_n']} P/B/M, {r0['opening_n']} open vowels, "
                                     f"{r0['silence_n']} pause frames per condition)")
        for r in b["rows"]:
            lines.append(f"{r['model']:<11} {r['condition']:<10} {_pct(r['closure']):>8} "
                         f"{_pct(r['opening']):>8} {_pct(r['silence']):>8} {_num(r['lip_gap_r'], '.3f'):>9}")
    lines.append(f"({res['date']}, {res['wall_s']:g} s)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``bench noise`` and print the tables (or JSON with ``--json``)."""
    res = run_bench(args)
    print(json.dumps(res) if args.json else format_tables(res))
    return 0
