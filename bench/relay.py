"""``anytalk-rt bench relay``: latency the ``live --merge-vmc`` relay adds to a tracker's packets.

The relay (:class:`anytalk_rt.runtime.vmc_relay.VmcMergeRelay`) runs in this process as a
sink of the real live pipeline (the built-in model on a paced, looping speech-like WAV,
planned as ``live`` plans it), so it competes with inference as it does in use. A child
process (:mod:`anytalk_rt.bench.relay_peer`) plays the face tracker and the app: it sends
VSeeFace-sized VMC bundles (55 bones, 57 blendshapes) at ``--rate`` for ``--seconds``,
first straight to its own receiver (``direct``: the loopback path alone), then through
the relay (``relay``), and timestamps each arrival. Printed: p50/p95/p99 of both, the
``added`` latency (each relay percentile minus the direct p50, so the relay path's second
loopback hop counts as added too; the issue's target is p99 <= 5 ms),
packets lost, mouth messages replaced per packet and the relay thread's CPU (% of one core).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``bench relay`` options."""
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="seconds of tracker packets per path (default 10)")
    parser.add_argument("--rate", type=float, default=60.0, help="tracker packets per second (default 60)")
    parser.add_argument("--model", default=None, help="student ONNX feeding our mouth (default: built-in)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _pct(values: list[float]) -> dict:
    import numpy as np

    if not values:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None}
    return {f"p{q}_ms": round(float(np.percentile(values, q)), 3) for q in (50, 95, 99)}


def run_bench(seconds: float = 10.0, rate: float = 60.0, model=None) -> dict:
    """Measure the relay (see the module docstring); returns the JSON-able result."""
    from anytalk_rt.bench.live import _synthetic_wav
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.live import LivePipeline
    from anytalk_rt.runtime.live_plan import plan_live
    from anytalk_rt.runtime.mic_source import MicSource
    from anytalk_rt.runtime.vmc_relay import VmcMergeRelay
    from anytalk_rt.runtime.wav_source import WavSource

    from anytalk_rt.errors import AnyTalkError

    if seconds <= 0 or not 0 < rate <= 1000:
        raise AnyTalkError("--seconds must be > 0 and --rate in (0, 1000]")
    peer = subprocess.Popen([sys.executable, "-m", "anytalk_rt.bench.relay_peer", str(rate), str(seconds)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        line = peer.stdout.readline().split()
        if len(line) != 2 or line[0] != "PORT":
            raise AnyTalkError("bench relay: the tracker/app process did not start")
        with tempfile.TemporaryDirectory() as tmp:
            engine = StreamingEngine(model)
            source = WavSource(_synthetic_wav(Path(tmp)), loop=True)
            plan = plan_live(engine.card, source.sample_rate, max_block_ms=MicSource.max_block_ms,
                             can_align=source.can_align)
            plan.apply(engine, source)
            relay = VmcMergeRelay("127.0.0.1", 0, "127.0.0.1", int(line[1]))
            pipe = LivePipeline(source, engine, [relay], fps=60.0, warn=lambda m: None,
                                sampling=plan.sampling)
            pipe.start()
            t0 = time.monotonic()
            time.sleep(0.5)  # our frames are flowing before the tracker starts
            peer.stdin.write(f"{relay.listen_port}\n")
            peer.stdin.flush()
            out = peer.stdout.readline()
            wall = time.monotonic() - t0
            pipe.stop()  # closes the relay
        res = json.loads(out)
    finally:
        peer.kill()
        peer.wait()
    direct, via = _pct(res["direct_ms"]), _pct(res["relay_ms"])
    stats = relay.stats()
    # Conservative: all of the relay path beyond one typical loopback hop (its own second
    # hop included), not a difference of percentiles (which may come out negative).
    base = direct["p50_ms"]
    added = {k: (round(via[k] - base, 3) if via[k] is not None and base is not None else None)
             for k in via}
    return {"relay": via, "direct": direct, "added": added, "sent": res["sent"],
            "lost": res["sent"] - len(res["relay_ms"]), "rate": rate, "seconds": seconds,
            "mouth_replaced_per_packet": round(stats["mouth_replaced"] / max(1, stats["relayed"]), 2),
            "relayed_with_tracker_mouth": stats["relayed_with_tracker_mouth"],
            "relay_cpu_percent": round(100.0 * relay.cpu_s / wall, 2), "target_added_p99_ms": 5.0,
            "our_frames": pipe.stats.frames}


def run(args: argparse.Namespace) -> int:
    """CLI entry: print a table or one JSON object."""
    res = run_bench(args.seconds, args.rate, args.model)
    if args.json:
        print(json.dumps(res))
        return 0

    def row(label: str, d: dict) -> str:
        return f"{label:<28} p50 {d['p50_ms']:7.3f}  p95 {d['p95_ms']:7.3f}  p99 {d['p99_ms']:7.3f} ms"

    print(row("tracker -> relay -> app", res["relay"]))
    print(row("tracker -> app (loopback)", res["direct"]))
    print(row("added by the relay", res["added"])
          + f"   (target p99 <= {res['target_added_p99_ms']:g} ms)")
    print(f"{res['sent']} packets at {res['rate']:g}/s, lost {res['lost']}; "
          f"{res['mouth_replaced_per_packet']:g} mouth values replaced per packet; "
          f"relay thread CPU {res['relay_cpu_percent']:.2f}% of one core; "
          f"{res['our_frames']} frames of ours from the live pipeline")
    return 0
