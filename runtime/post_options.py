"""The post-processing chain's defaults and its command-line options, shared by ``live``
and ``wav2csv`` so both paths run the same chain with the same settings.

Light on purpose (argparse only, no numpy): the CLI modules register these options at
``--help`` time. The chain itself is :mod:`anytalk_rt.runtime.postprocess`, whose
:class:`~anytalk_rt.runtime.postprocess.PostConfig` takes its defaults from here and
builds itself from parsed options (``post_config_from_args``).

Why these defaults (set from what each stage is for, not fitted to a score):

* smoothing 30 ms: a one-pole low-pass removes frame-to-frame jitter (cut-off ~5 Hz,
  above the syllable rate) while moves towards a closed mouth pass at once, so a 60 ms
  bilabial closure still seals fully;
* silence gate -45 / -55 dBFS, 0.2 s hold: speech at a normal level sits well above
  -45 dBFS and a quiet room's noise floor below -55 dBFS; the hold outlasts the short
  pauses between words, so the mouth relaxes only in real silence (over 0.1 s);
* blinks: random, seeded; on in live (an avatar that never blinks looks frozen), off
  offline by default (curves for an animator or a renderer are usually wanted as the
  speech alone; ``wav2csv --blinks`` adds the same blinks as live).
"""
from __future__ import annotations

import argparse

SMOOTHING_MS = 30.0  #: closure-preserving smoothing time constant, ms (0 = off)
GATE_OPEN_DB = -45.0  #: the silence gate opens at or above this input level, dBFS
GATE_CLOSE_DB = -55.0  #: ...and its hold timer runs below this level, dBFS
GATE_HOLD_S = 0.20  #: seconds below the close level before the gate closes
LEVEL_NORM = False  #: input level normaliser (runtime/level_norm.py) on by default? (docs/QUALITY.md)
GATE_ATTACK_S = 0.02  #: seconds to fade the mouth back in when the gate opens
GATE_RELEASE_S = 0.10  #: seconds to relax the mouth to neutral when it closes
#: How far past a frame the gate reads the input level (capped by the model's lookahead:
#: that audio has been heard before the frame exists, in live and offline alike).
GATE_AHEAD_S = 0.03
BLINK_INTERVAL_S = (2.0, 6.0)  #: seconds between blinks, uniform in this range
BLINK_DURATION_S = 0.25  #: length of one blink, s
BLINK_PEAK = 2.0  #: blink ramp scale (the paper's ramp peaks at 0.5; 2 closes the eyes)

#: One line for ``--help`` of both commands: the two paths give the same curves.
SAME_CHAIN_NOTE = ("live and wav2csv run the same post-processing chain with the same defaults "
                   "(blinks: on in live, off in wav2csv), so 'live --input-wav F --record take.csv' "
                   "matches 'wav2csv F' ('wav2csv F --blinks' for the same blinks too)")


def add_post_arguments(parser: argparse.ArgumentParser, *, offline: bool) -> None:
    """Register the post-processing options (one group) on ``parser``.

    ``offline`` (``wav2csv``): blinks default off; live: on. Everything else is the same.
    """
    post = parser.add_argument_group(
        "post-processing", f"Per frame: gains -> closure-preserving smoothing -> silence gate -> "
        f"clip to [0, 1] -> blinks. {SAME_CHAIN_NOTE}.")
    post.add_argument("--raw", action="store_true",
                      help="the model's output as it is (only clipped to [0, 1]): no gains, "
                           "smoothing, gate or blinks")
    post.add_argument("--gain", action="append", metavar="GROUP=FACTOR", default=[],
                      help="scale a shape group: all, jaw, lips, smile, frown, cheek, tongue, "
                           "brow, eyes, nose (repeatable)")
    post.add_argument("--no-gate", action="store_true", help="disable the silence gate")
    post.add_argument("--level-norm", action=argparse.BooleanOptionalAction, default=LEVEL_NORM,
                      help="boost quiet speech towards the training level before the model (the gate "
                           f"still reads the raw level; default {'on' if LEVEL_NORM else 'off'})")
    post.add_argument("--gate-open-db", type=float, default=GATE_OPEN_DB,
                      help=f"silence gate opens at this input level, dBFS (default {GATE_OPEN_DB:g})")
    post.add_argument("--gate-close-db", type=float, default=GATE_CLOSE_DB,
                      help=f"...and closes below this level (default {GATE_CLOSE_DB:g})")
    post.add_argument("--gate-hold", type=float, default=GATE_HOLD_S,
                      help=f"seconds below the close level before closing (default {GATE_HOLD_S:g})")
    post.add_argument("--smoothing", type=float, default=SMOOTHING_MS, metavar="MS",
                      help="smoothing time constant in ms, closures never delayed "
                           f"(0 = off; default {SMOOTHING_MS:g})")
    post.add_argument("--blinks", action=argparse.BooleanOptionalAction, default=None,
                      help="random blinks (default: " + ("off for files" if offline else "on") + ")")
    post.add_argument("--blink-interval", type=float, nargs=2, default=BLINK_INTERVAL_S,
                      metavar=("MIN", "MAX"),
                      help="seconds between blinks (default {:g} {:g})".format(*BLINK_INTERVAL_S))
    post.add_argument("--blink-duration", type=float, default=BLINK_DURATION_S,
                      help=f"blink length, s (default {BLINK_DURATION_S:g})")
    post.add_argument("--blink-peak", type=float, default=BLINK_PEAK,
                      help=f"blink ramp scale: the paper's ramp peaks at 0.5, 2 closes fully "
                           f"(default {BLINK_PEAK:g})")
    post.add_argument("--seed", type=int, default=0, help="random seed for blinks")
    parser.set_defaults(blinks_default=not offline)
