"""``anytalk-rt retarget``: make a student model for a new character (glTF/GLB, VRM, OBJ folder, .npz).

Examples::

    anytalk-rt retarget --rig avatar.vrm --out models/avatar     # builds/reuses a cached teacher set
    anytalk-rt retarget --rig avatar.vrm --data sets/phonetic1600 --run runs/default --out models/avatar
    anytalk-rt wav2csv speech.wav -o speech.csv --model models/avatar --format plain
    anytalk-rt retarget --rig head.glb --write-map head_map.json   # name map only, no training

The model folder gets ``model.onnx`` + ``model.json`` (card with the rig's own shape
names), ``retarget_report.json`` and ``run/`` (the retargeted checkpoint).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.export.retarget_config import RetargetConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``anytalk-rt retarget``."""
    parser.add_argument("--rig", required=True, metavar="CHAR",
                        help="the character: .vrm, .glb/.gltf, .npz, an OBJ folder or 'builtin'")
    parser.add_argument("--data", metavar="TEACHER_SET",
                        help="teacher set whose feature tracks are re-solved (default: a phonetic set of "
                             "--clips clips built on first use, resumably, in the AnyTalk cache folder "
                             "$ANYTALK_CACHE or ~/.cache/anytalk-rt, and reused after)")
    parser.add_argument("--clips", type=int, default=400,
                        help="clips of that default teacher set (default 400: ~40 min of speech, "
                             "~2 minutes to build on 2 cores)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes for building that set (default: min(2, CPUs))")
    parser.add_argument("--out", metavar="MODEL_DIR", help="folder for model.onnx + model.json")
    parser.add_argument("--run", metavar="RUN",
                        help="trained student run (folder with checkpoint.pt) whose Audio2Feat is kept "
                             "(default: the built-in default model's own checkpoint)")
    parser.add_argument("--landmark-vertices", metavar="IDS.json",
                        help="68 iBUG landmark vertex ids of the rig (JSON list)")
    parser.add_argument("--minutes", type=float, default=RetargetConfig.minutes, metavar="M",
                        help=f"time budget for fitting Feat2BS (default {RetargetConfig.minutes:g}; "
                             "solving/export come on top)")
    parser.add_argument("--max-clips", type=int, default=None, help="use only the first N clips (quick tests)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--write-map", metavar="MAP.json",
                        help="only write the automatic name map (rig name -> ARKit sources) for "
                             "'wav2csv --map' and exit")
    parser.add_argument("--seal-weight", type=float, default=None, metavar="W",
                        help="weight of the lip-sealing cue on P/B/M frames (default 16; 0 = off)")
    parser.add_argument("--close-weight", type=float, default=None, metavar="W",
                        help="weight of the closure hinge at the middle of each P/B/M "
                             "(default 0.025, the training's; 0 = off)")
    parser.add_argument("--open-weight", type=float, default=None, metavar="W",
                        help="weight of the opening cue where the solved mouth is clearly open "
                             "(default 0.1; 0 = off)")
    parser.add_argument("--still-weight", type=float, default=None, metavar="W",
                        help="weight of the stillness cue where the teacher's mouth rests "
                             "(default 1; 0 = off; needs the audio pass)")
    parser.add_argument("--augmented-passes", type=int, default=None, metavar="N",
                        help="extra audio passes through the run's own training augmentation "
                             "(default 1; 0 = clean audio only)")
    parser.add_argument("--no-audio-pass", action="store_true",
                        help="fit Feat2BS on the teacher's features only (skip running Audio2Feat "
                             "over the set's audio; faster, closures less reliable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _write_map(rig, path: str) -> int:
    import os

    from anytalk_rt.runtime.namemap import auto_name_map

    mapping, unmatched = auto_name_map(rig.names)
    if not mapping:
        raise AnyTalkError(f"{rig.source or rig.rig_id}: no shape name looks like an ARKit shape or a VRM "
                           "preset; write the map by hand (docs/RETARGET.md) or retarget instead")
    p = Path(path)
    if not (p.parent if str(p.parent) else Path(".")).is_dir():
        raise AnyTalkError(f"{p}: output folder does not exist; create it first")
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(json.dumps(mapping, indent=2) + "\n")
    os.replace(tmp, p)
    print(f"wrote {p}: {len(mapping)} of {len(rig.names)} shapes mapped"
          + (f"; unmatched: {', '.join(unmatched)}" if unmatched else ""), file=sys.stderr)
    return 0


def default_teacher_set(clips: int, workers: int | None, progress: bool = True) -> Path:
    """The cached phonetic teacher set of ``clips`` clips (seed 0), built or resumed as needed.

    Building is deterministic and resumable (an interrupted build continues on the next
    call), so the set is made once per machine and every later retarget reuses it.
    """
    import os

    from anytalk_rt.builtin import cache_dir
    from anytalk_rt.train_distill.teacher.build import build_phonetic_set

    if clips < 16:
        raise AnyTalkError(f"--clips must be >= 16 for a usable teacher set, got {clips}")
    out = cache_dir() / "sets" / f"phonetic{clips}-seed0"
    if progress:
        print(f"teacher set: {out} ({clips} clips; built once, then reused)", file=sys.stderr, flush=True)
    n_workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    build_phonetic_set(out, clips=clips, seed=0, workers=max(1, n_workers), progress=progress)
    return out


def run(args: argparse.Namespace) -> int:
    """Retarget (or with ``--write-map`` only write the name map); returns the exit code."""
    from anytalk_rt.rig_io import load_rig

    rig = load_rig(args.rig, args.landmark_vertices)
    if args.write_map:
        return _write_map(rig, args.write_map)
    if not args.out:
        raise AnyTalkError("retarget needs --out MODEL_DIR (or --write-map MAP.json)")
    if args.minutes < 0:
        raise AnyTalkError(f"--minutes must be >= 0, got {args.minutes:g}")
    from anytalk_rt.export.retarget import retarget

    extra = {k: v for k, v in (("seal_weight", args.seal_weight), ("close_weight", args.close_weight),
                               ("open_weight", args.open_weight), ("still_weight", args.still_weight))
             if v is not None}
    if any(not v >= 0 for v in extra.values()):  # also refuses nan
        raise AnyTalkError("--seal-weight, --close-weight, --open-weight and --still-weight must be >= 0")

    if args.augmented_passes is not None:
        if args.augmented_passes < 0:
            raise AnyTalkError(f"--augmented-passes must be >= 0, got {args.augmented_passes}")
        extra["augmented_passes"] = args.augmented_passes

    if args.run is not None:  # before a teacher set is built for it (minutes on a first run)
        from anytalk_rt.export.retarget import load_source_run

        load_source_run(args.run)
    if not args.data:
        args.data = str(default_teacher_set(args.clips, args.workers, progress=not args.no_progress))

    cfg = RetargetConfig(**extra, minutes=args.minutes, seed=args.seed, threads=args.threads, max_clips=args.max_clips,
                         audio_pass=not args.no_audio_pass)
    res = retarget(rig, args.data, args.out, args.run, cfg, progress=not args.no_progress,
                   log=lambda s: print(s, file=sys.stderr, flush=True))
    r = res.report
    ph = r["phonetic"]

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    print(f"solved on the rig: closure {pct(ph['closure'])}, opening {pct(ph['opening'])}, "
          f"silence {pct(ph['silence'])}; fit: {r['fit']['steps']} steps, held-out lip-gap corr "
          f"{r['fit'].get('val_lip_gap_corr')}", file=sys.stderr)
    print(f"wrote {res.onnx_path} (+ model.json, retarget_report.json) in {res.timings['total_s']:.0f} s",
          file=sys.stderr)
    return 0
