"""``anytalk-rt soft-targets``: the mean output of several trained students on a teacher set.

Examples::

    anytalk-rt soft-targets --data teacher/ --model runs/s0/model.onnx --model runs/s1/model.onnx \\
        --out runs/soft.npz
    anytalk-rt train --data teacher/ --out runs/student --soft-targets runs/soft.npz --soft-mix 0.5

See :mod:`anytalk_rt.train_distill.student.soft_targets` for why and for the file's layout.
"""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``anytalk-rt soft-targets``."""
    parser.add_argument("--data", metavar="SET", required=True,
                        help="teacher set directory ('anytalk-rt teacher build')")
    parser.add_argument("--model", metavar="M", action="append", required=True,
                        help="an exported student (.onnx, a folder holding one, or a built-in name); "
                             "repeat for each seed to average")
    parser.add_argument("--out", metavar="FILE.npz", required=True, help="soft-target file to write")
    parser.add_argument("--split", default="train", choices=("train", "val", "all"),
                        help="clips to run (default train: training only ever reads those)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Write the file and say what is in it; returns the exit code."""
    from anytalk_rt.train_distill.student.soft_targets import SoftTargetError, make_soft_targets

    if args.threads < 1:
        raise SoftTargetError(f"--threads must be >= 1, got {args.threads}")
    if not str(args.out).endswith(".npz"):
        raise SoftTargetError(f"{args.out}: the soft-target file must end in .npz")
    meta = make_soft_targets(args.model, args.data, args.out, split=args.split, threads=args.threads,
                             progress=not args.quiet)
    print(f"wrote {args.out}: the mean of {len(meta['models'])} model(s) on {meta['n_clips']} "
          f"{args.split} clips")
    return 0
