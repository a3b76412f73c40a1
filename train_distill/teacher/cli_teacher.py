"""``anytalk-rt teacher``: build, inspect, verify and plot teacher data sets.

    anytalk-rt teacher build --source phonetic --clips 1600 --out DIR [--engines piper,espeak,...]
                             [--voices SUBSTR,...] [--workers N] [--seed S] [--text FILE]
    anytalk-rt teacher build --source align --corpus DIR --out DIR
    anytalk-rt teacher build --source video --videos DIR --rig R --out DIR
    anytalk-rt teacher anytalk-bundle | anytalk-run | anytalk-ingest   (see cli_bundle.py)
    anytalk-rt teacher info DIR [--json]
    anytalk-rt teacher verify DIR
    anytalk-rt teacher plot DIR CLIP -o clip.png
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter


def _csv(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``teacher`` sub-commands."""
    sub = parser.add_subparsers(dest="teacher_cmd", metavar="ACTION")
    b = sub.add_parser("build", help="build (or resume) a teacher set", description=(
        "Build (or resume) a teacher set. Reproducible: each clip depends on its plan entry "
        "only (not on --workers or on the clips built before it), so two builds with the same "
        "arguments on the same machine and package versions give byte-identical clips and "
        "manifests (piper noise is seeded from text and voice; espeak-ng speaks each utterance "
        "from a fresh library state; flite and festival run a fresh process each). Every "
        "manifest line records 'reproducible' and, where an engine cannot promise it, "
        "'not_reproducible' with the reason."))
    b.add_argument("--source", choices=("phonetic", "align", "video"), default="phonetic",
                   help="phonetic: TTS with phone timings; align: real WAV+TXT via forced alignment; "
                        "video: frontal talking-head videos of the rig")
    b.add_argument("--clips", type=int, default=1600, help="number of clips (default 1600)")
    b.add_argument("--out", required=True, help="output set directory (re-run to resume)")
    b.add_argument("--engines", type=_csv, default=None,
                   help="comma list of TTS engines (piper,espeak,flite,festival; default all found)")
    b.add_argument("--voices", type=_csv, default=None,
                   help="comma list of substrings; keep voices whose id/speaker contains one")
    b.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)),
                   help="worker processes (default: min(2, CPUs))")
    b.add_argument("--seed", type=int, default=0, help="plan seed (default 0)")
    b.add_argument("--val-speakers", default="gender", metavar="MODE|SPEAKERS",
                   help="held-out speakers (phonetic): 'gender', one female and one male (default); "
                        "'per-engine', one of every engine with several speakers; or speaker ids "
                        "separated by commas, e.g. flite:rms,espeak:en-gb-scotland+steph3")
    b.add_argument("--text", default=None, help="text file, one sentence per line (phonetic)")
    b.add_argument("--corpus", default=None, help="folder of WAV+TXT (or LibriSpeech) files (align)")
    b.add_argument("--videos", default=None, help="folder of talking-head videos (video)")
    b.add_argument("--rig", default="builtin", help="rig of the videos (video; default builtin)")
    b.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    i = sub.add_parser("info", help="summarise a teacher set")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true", help="print JSON instead of text")
    i.add_argument("--no-checks", action="store_true", help="skip the phonetic checks (faster)")
    v = sub.add_parser("verify", help="check every file of a teacher set (exit 1 on problems)")
    v.add_argument("dir")
    p = sub.add_parser("plot", help="plot one clip: waveform, phones, mouth weights, lip gap")
    p.add_argument("dir")
    p.add_argument("clip")
    p.add_argument("-o", "--output", required=True, help="output image (.png)")
    from anytalk_rt.train_distill.teacher.video import cli_bundle

    cli_bundle.add_parsers(sub)
    parser.set_defaults(_teacher_parser=parser)


def run(args: argparse.Namespace) -> int:
    """Dispatch to the chosen action; returns the exit code."""
    cmd = getattr(args, "teacher_cmd", None)
    if cmd == "build":
        return _build(args)
    if cmd == "info":
        return _info(args)
    if cmd == "verify":
        return _verify(args)
    if cmd in ("anytalk-bundle", "anytalk-run", "anytalk-ingest"):
        from anytalk_rt.train_distill.teacher.video import cli_bundle

        return cli_bundle.run(args)
    if cmd == "plot":
        from anytalk_rt.train_distill.teacher.plot import plot_clip
        from anytalk_rt.train_distill.teacher.store import TeacherSet

        out = plot_clip(TeacherSet(args.dir), args.clip, args.output)
        print(f"wrote {out}")
        return 0
    args._teacher_parser.print_help()
    return 1


def _build(args: argparse.Namespace) -> int:
    from anytalk_rt.train_distill.teacher.build import build_aligned_set, build_phonetic_set
    from anytalk_rt.train_distill.teacher.build_plan import BuildError

    if args.workers < 1:
        raise BuildError(f"--workers must be >= 1, got {args.workers}")
    if args.source == "video":
        return _build_video(args)
    if args.source == "align":
        if not args.corpus:
            raise BuildError("--source align needs --corpus DIR (a folder of WAV + TXT files)")
        s = build_aligned_set(args.out, args.corpus, clips=args.clips if args.clips else None,
                              seed=args.seed, workers=args.workers, progress=not args.quiet)
    else:
        s = build_phonetic_set(args.out, clips=args.clips, engines=args.engines, voices=args.voices,
                               seed=args.seed, workers=args.workers, text_file=args.text,
                               progress=not args.quiet, val_speakers=args.val_speakers)
    if s.clips == 0:
        print("error: no clip could be built (see the warnings above)", file=sys.stderr)
        return 2
    return 0


def _build_video(args: argparse.Namespace) -> int:
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.train_distill.teacher.build_plan import BuildError
    from anytalk_rt.train_distill.teacher.video.video_teacher import build_video_set, find_videos

    if not args.videos:
        raise BuildError("--source video needs --videos DIR (a folder of talking-head videos)")
    s = build_video_set(args.out, find_videos(args.videos), load_rig(args.rig), progress=not args.quiet)
    for line in s.lines():
        print(line)
    return 0 if s.written or s.skipped else 2


def set_info(path: str, checks: bool = True) -> dict:
    """Summary of a teacher set as a JSON-able dict (what ``teacher info --json`` prints)."""
    import numpy as np

    from anytalk_rt.train_distill.teacher import metrics
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ts = TeacherSet(path)
    man = ts.manifest
    voices: dict[str, dict] = {}
    for e in man:
        d = voices.setdefault(e.get("voice", ""), {"clips": 0, "seconds": 0.0, "split": e.get("split"),
                                                   "engine": e.get("engine"), "speaker": e.get("speaker"),
                                                   "gender": e.get("gender")})
        d["clips"] += 1
        d["seconds"] = round(d["seconds"] + float(e.get("duration", 0.0)), 3)
    out: dict = {"dir": str(ts.dir), "rig_id": ts.rig_id, "fps": ts.fps, "source": ts.info.get("source"),
                 "seed": ts.info.get("seed"), "clips": len(man),
                 "hours": sum(float(e.get("duration", 0)) for e in man) / 3600.0,
                 "splits": dict(Counter(e.get("split") for e in man)),
                 "engines": dict(Counter(e.get("engine") for e in man)),
                 "speakers": len({e.get("speaker") for e in man}),
                 "voices": dict(sorted(voices.items(), key=lambda kv: (kv[1]["split"] != "train", kv[0])))}
    if not man:
        return out
    phone_time: Counter = Counter()
    phone_count: Counter = Counter()
    wsum = wsq = None
    wmax = None
    nfr = 0
    reps, reps_r, rmse, gerr = [], [], [], []
    rig = None
    if checks:
        from anytalk_rt.rig_io import load_rig

        rig = load_rig("builtin") if ts.rig_id == "facecap" else None
    for c in ts.clips():
        for p, s, e in c.phones:
            phone_count[p] += 1
            phone_time[p] += e - s
        w = c.weights.astype(np.float64)
        wsum = w.sum(0) if wsum is None else wsum + w.sum(0)
        wsq = (w ** 2).sum(0) if wsq is None else wsq + (w ** 2).sum(0)
        wmax = w.max(0) if wmax is None else np.maximum(wmax, w.max(0))
        nfr += w.shape[0]
        if rig is not None:
            reps.append(metrics.phonetic_report(c.weights, ts.shape_names, c.phones, c.fps, rig))
            reps_r.append(metrics.phonetic_report(c.weights_resolved, ts.shape_names, c.phones, c.fps,
                                                  rig, reference=c.weights))
        if "landmark_rmse_px" in c.meta:
            rmse.append(c.meta["landmark_rmse_px"])
            gerr.append(c.meta["lip_gap_err_rel"])
    from anytalk_rt.train_distill.teacher.speech.phones import INVENTORY

    out["phones"] = {"segments": sum(phone_count.values()),
                     "covered": sorted(p for p in INVENTORY if phone_count[p]),
                     "missing": sorted(p for p in INVENTORY if not phone_count[p]),
                     "count": dict(sorted(phone_count.items())),
                     "seconds": {k: round(v, 2) for k, v in sorted(phone_time.items())}}
    mean = wsum / nfr
    sd = np.sqrt(np.maximum(wsq / nfr - mean ** 2, 0))
    out["weights"] = {n: {"mean": round(float(m), 4), "sd": round(float(s), 4), "max": round(float(x), 4)}
                      for n, m, s, x in zip(ts.shape_names, mean, sd, wmax) if x > 0}
    if reps:
        out["checks"] = metrics.merge_reports(reps)
        out["checks_resolved"] = metrics.merge_reports(reps_r)
    if rmse:
        out["resolve"] = {"landmark_rmse_px": float(np.mean(rmse)), "lip_gap_err_rel": float(np.mean(gerr))}
    return out


def _info(args: argparse.Namespace) -> int:
    from anytalk_rt.train_distill.teacher.metrics import summary_lines

    info = set_info(args.dir, checks=not args.no_checks)
    if args.json:
        print(json.dumps(info, indent=1, default=float))
        return 0
    print(f"{info['dir']}: {info['clips']} clips, {info['hours']:.3f} h, rig {info['rig_id']}, "
          f"{info['fps']} fps, source {info['source']}, seed {info['seed']}")
    print("splits: " + ", ".join(f"{k} {v}" for k, v in info["splits"].items()))
    print("engines: " + ", ".join(f"{k} {v}" for k, v in info["engines"].items()))
    print(f"voices: {len(info['voices'])} ({info['speakers']} speakers)")
    for v, d in info["voices"].items():
        print(f"  {d['clips']:5d} clips {d['seconds'] / 60:7.1f} min  {d['split']:5s}  {v}")
    if "phones" in info:
        ph = info["phones"]
        print(f"phones: {ph['segments']} segments, {len(ph['covered'])} of the inventory covered"
              + (f", missing: {' '.join(ph['missing'])}" if ph["missing"] else ""))
        print("weights (mean / sd / max):")
        for n, d in info["weights"].items():
            print(f"  {n:20s} {d['mean']:.3f} / {d['sd']:.3f} / {d['max']:.3f}")
    if "checks" in info:
        print("phonetic checks (teacher weights):")
        for s in summary_lines(info["checks"]):
            print("  " + s)
        print("phonetic checks (re-solved weights):")
        for s in summary_lines(info["checks_resolved"]):
            print("  " + s)
    if "resolve" in info:
        r = info["resolve"]
        print(f"re-solve error: landmark RMSE {r['landmark_rmse_px']:.3f} px, inner-lip gap "
              f"{100 * r['lip_gap_err_rel']:.2f}% of the jawOpen=1 gap")
    return 0


def _verify(args: argparse.Namespace) -> int:
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ts = TeacherSet(args.dir)
    problems = ts.verify()
    for p in problems:
        print(f"problem: {p}")
    if problems:
        print(f"{args.dir}: {len(problems)} problem(s) in {len(ts)} clips", file=sys.stderr)
        return 1
    print(f"{args.dir}: {len(ts)} clips OK")
    return 0
