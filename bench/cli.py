"""``anytalk-rt bench``: benchmarks with sub-commands ``solver`` and ``student``.

``solver`` lives in :mod:`anytalk_rt.bench.solver`; ``student`` is dispatched to
:mod:`anytalk_rt.bench.student` (its own ``add_arguments``/``run``). Both are imported
only as far as needed to build their options; heavy work happens in ``run``.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

from anytalk_rt.errors import AnyTalkError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``solver`` and ``student`` benchmarks."""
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
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(_bench_run=_run_solver)

    try:
        student = importlib.import_module("anytalk_rt.bench.student")
    except ModuleNotFoundError as exc:
        if exc.name not in ("anytalk_rt.bench.student",):
            raise
        student = None
    ps = sub.add_parser("student", help="student speed: onnxruntime vs PyTorch",
                        description="Student speed: onnxruntime vs PyTorch (anytalk_rt.bench.student).")
    if student is None:
        ps.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        ps.set_defaults(_bench_run=_missing_student)
    else:
        student.add_arguments(ps)
        ps.set_defaults(_bench_run=student.run)
    parser.set_defaults(_bench_parser=parser)


def _missing_student(args: argparse.Namespace) -> int:
    raise AnyTalkError("the student bench is not installed (module anytalk_rt.bench.student is missing)")


def _run_solver(args: argparse.Namespace) -> int:
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.solver import SolverConfig

    from .solver import format_table, run_bench

    if args.clips < 1 or args.frames < 2:
        raise AnyTalkError("--clips must be >= 1 and --frames >= 2")
    if not args.noise_px >= 0:
        raise AnyTalkError("--noise-px must be >= 0")
    rig = load_rig(args.rig)
    rig.require_mouth_opening()
    cfg = SolverConfig() if args.sigma is None else SolverConfig(sigma=args.sigma)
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
