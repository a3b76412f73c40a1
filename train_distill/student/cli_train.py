"""``anytalk-rt train``: distil a teacher set into the Audio2Feat/Feat2BS student.

Examples::

    anytalk-rt train --data teacher/ --out runs/default --epochs 20 --max-minutes 25
    anytalk-rt train --data teacher/ --out runs/ll --lookahead-ms 20 --seed 1
    anytalk-rt train --out runs/default --resume          # continue an interrupted run
    anytalk-rt train --config my.json --out runs/x        # JSON TrainConfig (CLI options win)
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from anytalk_rt.errors import AnyTalkError

#: CLI option -> TrainConfig field, for options that map one to one.
_OPTIONS = {"data": "data", "out": "out", "epochs": "epochs", "max_minutes": "max_minutes",
            "lookahead_ms": "lookahead_ms", "seed": "seed", "threads": "threads", "batch_workers": "batch_workers", "batch": "batch",
            "norm": "norm", "seal_weight": "seal_weight", "vel_weight": "vel_weight", "max_clips": "max_clips",
            "gap_weight": "gap_weight", "gap_asym": "gap_asym", "gate_weight": "gate_weight", "open_weight": "open_weight",
            "jerk_weight": "jerk_weight", "still_weight": "still_weight", "jerk_mode": "jerk_mode",
            "jerk_window": "jerk_window", "soft_targets": "soft_targets", "soft_mix": "soft_mix",
            "phone_weight": "phone_weight", "focus_weight": "focus_weight",
            "focus_radius": "focus_radius_frames", "rest_weight": "rest_weight",
            "start_weight": "start_weight", "ema_decay": "ema_decay",
            "vowel_open_weight": "vowel_open_weight", "vowel_open_target": "vowel_open_target",
            "close_weight": "close_weight", "close_target": "close_target",
            "settle_weight": "settle_weight", "settle_speed": "settle_speed",
            "feat2bs_fit_epochs": "feat2bs_fit_epochs"}


def _int_list(text: str) -> list[int]:
    """``"1,2,4"`` -> ``[1, 2, 4]`` (an argparse type: a bad value is a usage error)."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``anytalk-rt train``."""
    parser.add_argument("--data", metavar="DIR", help="teacher set directory (anytalk-rt teacher build)")
    parser.add_argument("--out", metavar="RUN",
                        help="run directory to create (or resume); default: the --config JSON's 'out'")
    parser.add_argument("--epochs", type=int, help="passes over the training audio (default 360, the paper's)")
    parser.add_argument("--max-minutes", type=float, metavar="M",
                        help="wall-clock budget; the one-cycle schedule is compressed to fit")
    parser.add_argument("--lookahead-ms", type=int, metavar="L",
                        help="student lookahead in ms, a multiple of 10 (default 60; 20 = low latency)")
    parser.add_argument("--seed", type=int, help="random seed (default 0)")
    parser.add_argument("--threads", type=int, help="torch threads (default 1)")
    parser.add_argument("--batch-workers", type=int, metavar="K",
                        help="child processes making the next batches while the trainer steps "
                             "(default 1; 0 = in-process; the run is the same either way)")
    parser.add_argument("--batch", type=int, help="crops per step (default 128)")
    parser.add_argument("--norm", choices=("mse", "l1"), help="loss distance (default mse)")
    parser.add_argument("--seal-weight", type=float, help="weight of the lip-sealing cue on P/B/M (default 0)")
    parser.add_argument("--gap-weight", type=float,
                        help="weight of the asymmetric inner-lip-gap term (default 0)")
    parser.add_argument("--gap-asym", type=float,
                        help="factor on that term where the student's mouth is less open (default 3)")
    parser.add_argument("--open-weight", type=float,
                        help="weight of the opening cue: under-opening where the teacher's mouth is "
                             "clearly open (default 0)")
    parser.add_argument("--jerk-weight", type=float,
                        help="weight of the L1 jerk penalty on the student's lip gap and weights (default 0)")
    parser.add_argument("--jerk-mode", choices=("absolute", "excess"),
                        help="jerk penalty on all of the student's jerk (default) or only on its excess "
                             "over the teacher's (within --jerk-window frames)")
    parser.add_argument("--jerk-window", type=int, metavar="FRAMES",
                        help="odd window over which the teacher's jerk is max-pooled in excess mode (default 5)")
    parser.add_argument("--still-weight", type=float,
                        help="weight of the stillness cue where the teacher's mouth is at rest (default 0)")
    parser.add_argument("--vowel-open-weight", type=float,
                        help="weight of the vowel-opening hinge at the middle of open vowels (AA AE AH AO, "
                             ">= 50 ms) where the student's lips are nearer than --vowel-open-target (default 0)")
    parser.add_argument("--vowel-open-target", type=float, metavar="JAW_GAPS",
                        help="lip gap that hinge asks for, capped by the teacher's (default 0.32)")
    parser.add_argument("--close-weight", type=float,
                        help="weight of the closure hinge at the middle of P/B/M where the student's lips "
                             "are wider apart than --close-target (default 0)")
    parser.add_argument("--close-target", type=float, metavar="JAW_GAPS",
                        help="lip gap that hinge allows, or the teacher's if wider (default 0.06)")
    parser.add_argument("--settle-weight", type=float,
                        help="weight of the settling hinge: at-rest frames whose fastest shape moves faster "
                             "than --settle-speed (default 0)")
    parser.add_argument("--settle-speed", type=float, metavar="UNITS_PER_S",
                        help="speed above which --settle-weight charges a rest frame (default 0.3; "
                             "the silence check allows 0.5)")
    parser.add_argument("--smooth-sigma", type=float, metavar="FRAMES",
                        help="student's fixed causal smoothing, Gaussian sigma in 10 ms frames "
                             "(default 1.0; 0 = off)")
    parser.add_argument("--smooth-half-width", type=int, metavar="FRAMES",
                        help="half-width of that smoothing kernel in frames (taps = 2*W+1; default 2)")
    parser.add_argument("--smooth-on", choices=("hidden", "features"),
                        help="run that smoothing on the body's hidden sequence (default) or on the "
                             "talk-landmark features just before Feat2BS")
    parser.add_argument("--smooth-weights-sigma", type=float, metavar="FRAMES",
                        help="a second fixed causal Gaussian, on the output weights after Feat2BS: "
                             "sigma in 10 ms frames (default 0 = off)")
    parser.add_argument("--smooth-weights-half-width", type=int, metavar="FRAMES",
                        help="half-width of the weight smoothing kernel in frames (taps = 2*W+1; default 0)")
    parser.add_argument("--body-stride", type=int, choices=(1, 2, 3, 4),
                        help="output frames per body step: 1 (the body at 100 Hz), 2 (at 50 Hz, half "
                             "its cost), 3 or 4; needs --lookahead-ms >= 10 x stride (default 1)")
    parser.add_argument("--n-fft", type=int, metavar="N",
                        help="analysis window and DFT length in samples, a multiple of 4 "
                             "(default 320 = 20 ms; 256 costs ~25%% less in the front end)")
    parser.add_argument("--dilations", type=_int_list, metavar="D,D,...",
                        help="dilation of each residual block in body steps, e.g. 1,2,4,8,16,16 "
                             "(default 1,2,4,8,16,32)")
    parser.add_argument("--speech-gate", action="store_true",
                        help="add the speech-presence gate (features x gate; still in silence)")
    parser.add_argument("--gate-weights", action="store_true",
                        help="also multiply the output weights by the speech gate (with --speech-gate): "
                             "a closing gate then takes the mouth exactly to the rest pose")
    parser.add_argument("--gate-weight", type=float,
                        help="weight of the gate's cross-entropy target (default 0; with --speech-gate)")
    parser.add_argument("--vel-weight", type=float, help="weight of the velocity-matching term (default 0)")
    parser.add_argument("--phone-weight", type=float,
                        help="weight of the auxiliary phone-classification loss (a training-only head "
                             "on the body; default 0 = off)")
    parser.add_argument("--focus-weight", type=float,
                        help="weight of a reconstruction term on P/B/M frames and the open vowels "
                             "next to them (times the recon weight; default 0 = off)")
    parser.add_argument("--focus-radius", type=int, metavar="FRAMES",
                        help="open vowels within this many 10 ms frames of a P/B/M are in the "
                             "focus term (default 8)")
    parser.add_argument("--start-weight", type=float,
                        help="weight of a stream-start rest term: a fresh stream of silence or quiet "
                             "noise is pulled to the rest pose (times the recon weight; default 0 = off)")
    parser.add_argument("--focus-rounded", action="store_true",
                        help="also put every rounded-vowel frame (UW UH OW OY W) in the focus term")
    parser.add_argument("--rest-weight", type=float,
                        help="weight of a rest-pose anchor: Feat2BS's output at the neutral "
                             "features is pulled to all zeros (times the recon weight; default 0 = off)")
    parser.add_argument("--feat2bs-fit-epochs", type=int, metavar="N",
                        help="first fit Feat2BS alone on the teacher's features for N passes "
                             "(default 0 = off: joint training from random weights)")
    parser.add_argument("--freeze-feat2bs", action="store_true",
                        help="keep that fitted Feat2BS fixed while Audio2Feat is distilled "
                             "(needs --feat2bs-fit-epochs)")
    parser.add_argument("--ema-decay", type=float, metavar="D",
                        help="ship an exponential moving average of the parameters with this decay "
                             "(e.g. 0.999; default 0 = off)")
    parser.add_argument("--soft-targets", metavar="FILE.npz",
                        help="train towards a blend of the teacher and these soft targets (the mean "
                             "output of trained students: 'anytalk-rt soft-targets')")
    parser.add_argument("--soft-mix", type=float, metavar="F",
                        help="share of the soft targets in the blend, 0..1 (default 0.5)")
    parser.add_argument("--max-clips", type=int, help="use only the first N clips (quick tests)")
    parser.add_argument("--config", metavar="JSON", help="TrainConfig as JSON (a run's config.json works too)")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def resolve_config(args: argparse.Namespace):
    """TrainConfig from ``--config`` (or the run's own config with ``--resume``) plus CLI options."""
    from anytalk_rt.train_distill.student.train import CONFIG_FILE, TrainConfig, TrainError

    run_cfg = Path(args.out) / CONFIG_FILE if args.out else None
    if args.resume and run_cfg is not None and run_cfg.is_file():
        base = TrainConfig.load(run_cfg).to_dict()
    elif args.config:
        base = TrainConfig.load(args.config).to_dict()
    else:
        base = TrainConfig().to_dict()
    for opt, key in _OPTIONS.items():
        v = getattr(args, opt, None)
        if v is not None:
            base[key] = v
    if args.no_progress:
        base["progress"] = False
    for opt, key in (("smooth_sigma", "smooth_sigma_frames"), ("smooth_half_width", "smooth_half_width"),
                     ("smooth_on", "smooth_on"), ("smooth_weights_sigma", "smooth_weights_sigma"),
                     ("smooth_weights_half_width", "smooth_weights_half_width"),
                     ("body_stride", "body_stride"), ("dilations", "dilations"), ("n_fft", "n_fft")):
        v = getattr(args, opt, None)
        if v is not None:
            base["model"] = {**base.get("model", {}), key: v}
    if getattr(args, "freeze_feat2bs", False):
        base["freeze_feat2bs"] = True
    if getattr(args, "focus_rounded", False):
        base["focus_rounded"] = True
    if getattr(args, "speech_gate", False):
        base["model"] = {**base.get("model", {}), "speech_gate": True}
    if getattr(args, "gate_weights", False):
        base["model"] = {**base.get("model", {}), "gate_weights": True}
    cfg = TrainConfig.from_dict(base)
    if not cfg.data:
        raise TrainError("no teacher set given: pass --data DIR (a directory made by 'anytalk-rt teacher build')")
    if not cfg.out:
        raise TrainError("no run directory given: pass --out RUN (or put \"out\" in the --config JSON)")
    return cfg


def run(args: argparse.Namespace) -> int:
    """Train, then print where the run is and its validation headline."""
    from anytalk_rt.errors import require

    require("torch", "train")
    from anytalk_rt.train_distill.student.train import METRICS_FILE, train

    cfg = resolve_config(args)
    data = Path(cfg.data)
    if not data.is_dir():
        raise AnyTalkError(f"{data}: teacher set directory not found (build one with "
                           "'anytalk-rt teacher build --out DIR')")
    run_dir = train(cfg, resume=bool(args.resume))
    m = json.loads((run_dir / METRICS_FILE).read_text())
    print(f"run: {run_dir}")
    for k, v in m.get("headline", {}).items():
        print(f"  {k}: {v:.4f}" if isinstance(v, float) else f"  {k}: {v}")
    for line in m.get("summary", []):
        print(f"  {line}")
    return 0
