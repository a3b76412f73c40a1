"""``anytalk-rt bench``: benchmarks: ``solver``, ``student``, ``live``, ``files``, ``relay``, ``noise``,
``retarget``, ``quality``.

``solver`` lives in :mod:`anytalk_rt.bench.solver`; the others are dispatched to
``anytalk_rt.bench.<name>`` (:data:`_PLUGINS`; their own
``add_arguments``/``run``). Modules are imported only as far as needed to build their
options; heavy work happens in ``run``.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

from anytalk_rt.errors import AnyTalkError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``solver``, ``student``, ``live`` and ``files`` benchmarks."""
    sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    p = sub.add_parser("solver", help="synthetic round trip: homography + fast vs Adam solver",
                       description="Synthetic clips on a rig: random speech weights -> landmarks "
                                   "+ head motion + noise -> homography + solver; fast vs Adam.")
    p.add_argument("--rig", default="builtin", help="rig to test (default: builtin)")
    p.add_argument("--clips", type=int, default=8, help="number of clips (default 8)")
    p.add_argument("--frames", type=int, default=1000, help="frames per clip (default 1000)")
    p.add_argument("--noise-px", type=float, default=0.5,
                   help="Gaussian landmark noise per coordinate in pixels (default 0.5)")
    p.add_argument("--motion", type=float, default=1.0, help="head-motion strength (default 1)")
    p.add_argument("--sigma", type=float, default=None,
                   help="solver Gaussian filter in frames (default: the solver's default)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--kernel", choices=("auto", "numba", "numpy"), default="auto",
                   help="fast solver implementation (default auto: numba when installed)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(_bench_run=_run_solver)

    for name, (help_, desc) in _PLUGINS.items():
        _add_plugin(sub, name, help_, desc)
    parser.set_defaults(_bench_parser=parser)


#: Benchmarks that live in their own module ``anytalk_rt.bench.<name>`` (each exposes
#: ``add_arguments(parser)`` and ``run(args)``): name -> (help, description).
_PLUGINS = {
    "student": ("student speed: onnxruntime vs PyTorch",
                "Student speed: onnxruntime vs PyTorch (anytalk_rt.bench.student)."),
    "live": ("live pipeline latency, CPU and frame-clock drift",
             "Capture-to-packet latency, CPU and drift of `anytalk-rt live` (anytalk_rt.bench.live)."),
    "files": ("wav2csv peak memory and speed, 1 minute vs 1 hour of audio",
              "Peak memory and speed of `anytalk-rt wav2csv` against the audio's length "
              "(anytalk_rt.bench.files)."),
    "relay": ("latency the live --merge-vmc relay adds to a face tracker's packets",
              ("Added latency (p50/p99) and CPU of the mouth-only VMC merge relay "
               "(anytalk_rt.bench.relay).")),
    "noise": ("does noise move the mouth; does speech under noise still move it",
              "Mouth stillness on keyboard, mouse, fan, breathing, music, game and babble noise, and "
              "closure/opening of speech with music or babble under it (anytalk_rt.bench.noise)."),
    "retarget": ("retarget the rig zoo end to end: landmark error, closure/opening/stillness, time",
                 "Retarget transformed and renamed copies of the built-in head (and --rig files) "
                 "end to end, one line per rig (anytalk_rt.bench.retarget)."),
    "video-teacher": ("video teacher round trip: rendered speech with head motion and H.264, lifted back",
                      "Inner-lip gap, peak gap, feature correlation and closure of `teacher build --source video` "
                      "against the animation that drove the render (anytalk_rt.bench.video_teacher)."),
    "quality": ("lips on real recorded speech: models beside a loudness jaw and pylipsync",
                ("Closure, opening, stillness, rounding, jerk and lip-gap correlation on real speech "
                 "(anytalk_rt.bench.quality; clips in docs/SOURCES.md).")),
}


def _add_plugin(sub, name: str, help_: str, desc: str) -> None:
    """Register ``bench NAME`` from its module, or a stub that explains it is missing."""
    module = f"anytalk_rt.bench.{name.replace('-', '_')}"
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:  # a broken dependency inside the module: show it
            raise
        mod = None
    p = sub.add_parser(name, help=help_, description=desc)
    if mod is None:
        p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

        def missing(args: argparse.Namespace) -> int:
            raise AnyTalkError(f"the {name} bench is not installed (module {module} is missing)")

        p.set_defaults(_bench_run=missing)
    else:
        mod.add_arguments(p)
        p.set_defaults(_bench_run=mod.run)


def _run_solver(args: argparse.Namespace) -> int:
    from anytalk_rt.bench.solver import format_table, run_bench

    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.solver_config import SolverConfig

    if args.clips < 1 or args.frames < 2:
        raise AnyTalkError("--clips must be >= 1 and --frames >= 2")
    if not args.noise_px >= 0:
        raise AnyTalkError("--noise-px must be >= 0")
    rig = load_rig(args.rig)
    rig.require_mouth_opening()
    cfg = SolverConfig(kernel=args.kernel)
    if args.sigma is not None:
        cfg.sigma = args.sigma
    cfg.validate()
    res = run_bench(rig, clips=args.clips, frames=args.frames, noise_px=args.noise_px,
                    seed=args.seed, motion=args.motion, config=cfg)
    if args.json:
        print(json.dumps(res))
    else:
        print(format_table(res))
    return 0


def run(args: argparse.Namespace) -> int:
    """Run the chosen benchmark."""
    fn = getattr(args, "_bench_run", None)
    if fn is None:
        args._bench_parser.print_help(sys.stderr)
        return 1
    return int(fn(args) or 0)
