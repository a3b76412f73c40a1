"""``anytalk-rt eval``: measure an exported student model on a teacher set, through the runtime.

Examples::

    anytalk-rt eval --model default --data teacher/              # held-out voices (val)
    anytalk-rt eval --model runs/x/model.onnx --data my_set --split all --json
    anytalk-rt eval --model lowlatency --data teacher/ --max-clips 20 --out report.json
    anytalk-rt eval --model models/avatar --data teacher/ --model-rig avatar.glb   # retargeted model

The model runs on onnxruntime exactly as ``wav2csv``/``live`` run it (no torch). See
:mod:`anytalk_rt.train_distill.student.evaluate` for the figures.
"""
from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``anytalk-rt eval``."""
    parser.add_argument("--model", metavar="M", default="default",
                        help="exported .onnx, a folder holding one, or a built-in name "
                             "('default', 'lowlatency'; default: default)")
    parser.add_argument("--data", metavar="SET", required=True,
                        help="teacher set directory ('anytalk-rt teacher build')")
    parser.add_argument("--split", default="val", metavar="{val,train,all}",
                        help="clips to evaluate: val (held-out voices, default), train or all")
    parser.add_argument("--max-clips", type=int, metavar="N", default=None,
                        help="only the first N clips of the split")
    parser.add_argument("--rig", metavar="RIG", default=None,
                        help="rig of the set, the teacher is measured on (default: the built-in head "
                             "for 'facecap' sets); the student too unless --model-rig is given")
    parser.add_argument("--model-rig", metavar="CHAR", default=None,
                        help="the rig the model's weights are for (a retargeted model's character: "
                             ".vrm, .glb/.gltf, OBJ folder, .npz or 'builtin'): the student's phonetic "
                             "checks are measured on it, the teacher's on the set's rig")
    parser.add_argument("--landmark-vertices", metavar="IDS.json", default=None,
                        help="68 iBUG landmark vertex ids of --model-rig (JSON list), as given to "
                             "'anytalk-rt retarget'")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.add_argument("--out", metavar="REPORT.json", default=None,
                        help="also write the JSON report to this file (atomically)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Evaluate, print the table (or JSON), write ``--out``; returns the exit code."""
    from anytalk_rt.atomic import atomic_write_text
    from anytalk_rt.train_distill.student.eval_report import report_lines
    from anytalk_rt.train_distill.student.evaluate import EvalError, evaluate_model, path_for_report

    if args.threads < 1:
        raise EvalError(f"--threads must be >= 1, got {args.threads}")
    out = path_for_report(args.out) if args.out else None
    report = evaluate_model(args.model, args.data, split=args.split, max_clips=args.max_clips,
                            rig=args.rig, threads=args.threads, progress=not args.quiet,
                            model_rig=args.model_rig, landmark_vertices=args.landmark_vertices)
    text = json.dumps(report, indent=1, default=float)
    if out is not None:
        atomic_write_text(out, text + "\n")
    if args.json:
        print(text)
    else:
        print("\n".join(report_lines(report)))
        if out is not None:
            print(f"wrote {out}")
    sys.stdout.flush()
    return 0
