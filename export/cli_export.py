"""``anytalk-rt export RUN -o model.onnx [--int8 --data SET]``: trained run -> verified ONNX + card."""
from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the export options."""
    parser.add_argument("run", help="training run directory (holds checkpoint.pt) or a checkpoint file")
    parser.add_argument("-o", "--output", required=True, help="output .onnx path (the .json card goes next to it)")
    parser.add_argument("--int8", action="store_true",
                        help="also write <name>.int8.onnx, kept only if its phonetic metrics stay within 1%% of fp32")
    parser.add_argument("--data", default=None, help="teacher set whose validation clips verify the --int8 model")


def run(args: argparse.Namespace) -> int:
    """Export, verify and report; errors are ModelError (one line, exit 2)."""
    from anytalk_rt.export.onnx_export import export_run

    res = export_run(args.run, args.output, int8=args.int8, data_dir=args.data)
    c = res.card
    print(f"wrote {res.onnx_path} ({res.size_bytes / 1e6:.2f} MB, {c.n_parameters:,} parameters, "
          f"lookahead {c.lookahead_ms:g} ms, receptive field {c.receptive_field_ms:.0f} ms, "
          f"{c.n_shapes} shapes for rig '{c.rig_id}') and {res.card_path.name}")
    print(f"parity vs PyTorch (streaming, random chunks): max abs error feat {res.parity_max_abs['feat']:.1e}, "
          f"weights {res.parity_max_abs['weights']:.1e}")
    if args.int8:
        rep = res.int8_report
        verdict = f"kept as {res.int8_path.name}" if res.int8_path else "dropped (metrics moved more than 1%)"
        print(f"int8: worst change {100 * rep['worst_relative_change']:.2f}% -> {verdict}", file=sys.stderr)
    return 0
