"""``anytalk-rt devices``: list audio input devices (for ``live --device``)."""
from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``devices`` options."""
    parser.add_argument("--json", action="store_true", help="print the list as JSON")


def run(args: argparse.Namespace) -> int:
    """Print one line per input device; ``*`` marks the default."""
    from anytalk_rt.runtime.mic_source import list_input_devices

    devices = list_input_devices()
    if args.json:
        print(json.dumps([d.__dict__ for d in devices]))
        return 0
    if not devices:
        print("no audio input devices found (PortAudio sees none); use --input-wav or "
              "--stdin-rate, or start an audio server", file=sys.stderr)
        return 0
    for d in devices:
        mark = "*" if d.is_default else " "
        print(f"{mark} {d.index:3d}  {d.name}  ({d.hostapi}, {d.channels} in, "
              f"{d.default_samplerate:g} Hz)")
    print("use: anytalk-rt live --device INDEX or --device NAME-SUBSTRING", file=sys.stderr)
    return 0
