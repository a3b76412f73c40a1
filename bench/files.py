"""``anytalk-rt bench files``: peak memory and speed of ``wav2csv`` against the audio's length.

Writes two synthetic speech-like WAVs (16 kHz mono 16-bit; ``--short-minutes`` and
``--minutes`` long, generated block by block) and converts each in its own child
process (``anytalk-rt wav2csv``, built-in model). Per file: ``peak_rss_mb`` (the child's
VmHWM, its own address space; ``ru_maxrss`` where /proc is missing), ``wall_s`` and the
real-time factor. ``growth_mb`` = long minus short peak; the issue's target is memory
flat in the length: one hour within ``--budget-mb`` (50) of one minute.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from anytalk_rt.timebase import SAMPLE_RATE

#: Samples generated and written per block (bounds the bench's own memory).
_BLOCK = 1 << 18

_CHILD = """\
import resource, sys
from anytalk_rt.cli import main
rc = main(sys.argv[1:])
try:
    with open('/proc/self/status') as fh:
        kb = int([ln for ln in fh if ln.startswith('VmHWM:')][0].split()[1])
except (OSError, IndexError, ValueError):
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print('PEAK_KB', kb)
sys.exit(rc)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``bench files`` options."""
    parser.add_argument("--minutes", type=float, default=60.0, help="long file, minutes (default 60)")
    parser.add_argument("--short-minutes", type=float, default=1.0, help="short file, minutes (default 1)")
    parser.add_argument("--format", choices=("llf", "plain", "json"), default="llf",
                        help="wav2csv output format (default llf; json keeps its frames to the end)")
    parser.add_argument("--budget-mb", type=float, default=50.0,
                        help="allowed peak growth from the short to the long file (default 50)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def write_speech_like(path: Path, seconds: float, seed: int = 0) -> Path:
    """A modulated 180 Hz tone with noise, written block by block (flat memory)."""
    import soundfile as sf

    rng = np.random.default_rng(seed)
    total = int(round(seconds * SAMPLE_RATE))
    with sf.SoundFile(str(path), "w", SAMPLE_RATE, 1, subtype="PCM_16") as fh:
        for start in range(0, total, _BLOCK):
            t = np.arange(start, min(total, start + _BLOCK)) / SAMPLE_RATE
            x = 0.3 * np.sin(2 * np.pi * 180 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 2.5 * t))
            fh.write((x + 0.05 * rng.standard_normal(len(t))).astype(np.float32))
    return path


def measure(wav: Path, out: Path, fmt: str) -> dict:
    """Convert ``wav`` in a child process: peak RSS (MB) and wall time."""
    cmd = [sys.executable, "-c", _CHILD, "wav2csv", str(wav), "-o", str(out), "--format", fmt,
           "--no-progress", "--quiet"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if res.returncode != 0 or "PEAK_KB" not in res.stdout:
        from anytalk_rt.errors import AnyTalkError

        why = (res.stderr.strip().splitlines() or [f"exit code {res.returncode}"])[-1]
        raise AnyTalkError(f"bench files: wav2csv failed on {wav.name} ({why})")
    peak_kb = int(res.stdout.split("PEAK_KB")[-1].split()[0])
    return {"peak_rss_mb": round(peak_kb / 1024, 1), "wall_s": round(wall, 2)}


def run(args: argparse.Namespace) -> int:
    """Run the bench; prints a table or JSON; 0 when the memory target is met, 1 otherwise."""
    from anytalk_rt.errors import AnyTalkError

    if not (0 < args.short_minutes <= args.minutes):
        raise AnyTalkError("--short-minutes must be > 0 and at most --minutes")
    result: dict = {"format": args.format, "budget_mb": args.budget_mb}
    with tempfile.TemporaryDirectory(prefix="anytalk-bench-files-") as tmp:
        for key, minutes in (("short", args.short_minutes), ("long", args.minutes)):
            wav = write_speech_like(Path(tmp) / f"{key}.wav", minutes * 60.0)
            row = measure(wav, Path(tmp) / f"{key}.out", args.format)
            row["minutes"] = minutes
            row["realtime_factor"] = round(minutes * 60.0 / max(row["wall_s"], 1e-9), 1)
            result[key] = row
            wav.unlink()
    result["growth_mb"] = round(result["long"]["peak_rss_mb"] - result["short"]["peak_rss_mb"], 1)
    result["target_met"] = result["growth_mb"] <= args.budget_mb
    if args.json:
        print(json.dumps(result))
    else:
        for key in ("short", "long"):
            r = result[key]
            print(f"{key:5s} {r['minutes']:g} min: peak {r['peak_rss_mb']:.1f} MB, {r['wall_s']:.1f} s "
                  f"({r['realtime_factor']:g}x real time)")
        print(f"growth {result['growth_mb']:.1f} MB (target <= {args.budget_mb:g} MB): "
              f"{'met' if result['target_met'] else 'NOT met'}")
    return 0 if result["target_met"] else 1
