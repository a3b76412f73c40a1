"""``anytalk-rt live``: microphone / WAV / stdin -> blendshapes over VMC, OSC, Live Link,
iFacialMocap or VTube Studio's API.

Targets are ``--osc HOST:PORT --protocol vmc|osc|livelink|ifacialmocap|vtubestudio`` pairs
(both repeatable; one ``--protocol`` applies to every ``--osc``; ``--protocol`` alone uses
that protocol's default target; nothing at all sends VMC to 127.0.0.1:39539). A one-line status shows
input level, fps, latency and late/dropped frames; Ctrl-C (or SIGTERM) stops cleanly
with a summary and exit code 0. A lost input device ends with ``error: ...`` (exit 2)
unless ``--reconnect`` is given.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.runtime.post_options import add_post_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``live`` options."""
    src = parser.add_argument_group("input (default: the system's default microphone)")
    src.add_argument("--device", metavar="INDEX|NAME", default=None,
                     help="input device index or name substring (see 'anytalk-rt devices')")
    src.add_argument("--samplerate", type=int, default=None,
                     help="capture rate (default: the device's native rate)")
    src.add_argument("--input-wav", metavar="FILE", default=None,
                     help="play an audio file as the live input, paced in real time")
    src.add_argument("--loop", action="store_true", help="with --input-wav: loop the file")
    src.add_argument("--speed", type=float, default=1.0,
                     help="with --input-wav: pace at this many times real time (0 = as fast "
                          "as possible, for simulations)")
    src.add_argument("--stdin-rate", type=int, metavar="HZ", default=None,
                     help="read raw PCM from stdin at this sample rate (e.g. piped from TTS)")
    src.add_argument("--stdin-format", choices=("s16le", "s32le", "f32le"), default="s16le",
                     help="stdin sample format (default s16le)")
    src.add_argument("--stdin-channels", type=int, default=1, help="stdin channels (default 1)")

    model = parser.add_argument_group("model")
    model.add_argument("--model", metavar="PATH", default=None,
                       help="student ONNX model, a model folder (e.g. a retargeted one with its "
                            "rig's own shape names) or a built-in name, default / lowlatency "
                            "(default: the built-in default model)")
    model.add_argument("--lookahead", choices=("default", "low"), default=None,
                       help="built-in variant: 'default' or 'low' (the low-latency model: shorter "
                            "lookahead, a little less accurate)")
    model.add_argument("--fps", type=float, default=60.0, help="output frames per second (default 60)")

    lat = parser.add_argument_group(
        "latency plan", "By default chosen from the model card: the cheapest settings whose "
        "algorithmic latency fits min(100 ms, 2 x lookahead); printed at start-up.")
    lat.add_argument("--frames-per-call", type=int, default=None, metavar="K",
                     help="least model frames per inference call, a multiple of the model's body step "
                          "(3 for the default model; default: planned, e.g. 3); adds (K - step) x 10 ms, "
                          "saves calls with short blocks")
    lat.add_argument("--block-ms", type=float, default=None, metavar="MS",
                     help="audio block length in ms (default: planned, e.g. 10 ms from a microphone, "
                          "25 ms from a file; whole 10 ms hops go on the model's call grid and "
                          "add no latency; other lengths add theirs)")
    lat.add_argument("--resampler", choices=("auto", "standard", "low-delay"), default="auto",
                     help="input resampler when the input rate is not the model's: standard "
                          "(passband to 90%% of Nyquist) or low-delay (75%%, ~2.5x less delay)")
    lat.add_argument("--frame-sampling", choices=("auto", "linear", "hold"), default="auto",
                     help="output frames from the 100 Hz model frames: linear (interpolated, waits "
                          "10 ms for the next model frame) or hold (the latest model frame, up to "
                          "10 ms old, sent at once); auto: hold where it allows longer blocks")

    out = parser.add_argument_group("outputs")
    out.add_argument("--osc", action="append", metavar="HOST:PORT", default=[],
                     help="send to this target (repeatable; pairs with --protocol)")
    out.add_argument("--protocol", action="append", default=[],
                     choices=("vmc", "osc", "livelink", "ifacialmocap", "vtubestudio"),
                     help="protocol of the matching --osc (repeatable; default vmc): vmc (VSeeFace, "
                          "Warudo, VNyan; port 39539), osc (plain OSC; 9000), livelink (Unreal Live "
                          "Link Face; 11111), ifacialmocap (iFacialMocap receivers: VSeeFace, VNyan, "
                          "Warudo; 49983), vtubestudio (VTube Studio plugin API, websocket; 8001)")
    out.add_argument("--no-bundle", action="store_true",
                     help="VMC: one datagram per message instead of one OSC bundle per frame")
    out.add_argument("--vmc-shapes", choices=("both", "vrm", "arkit"), default="both",
                     help="VMC: VRM0 presets, perfect-sync ARKit names, or both (default)")
    out.add_argument("--osc-mode", choices=("per-shape", "single"), default="per-shape",
                     help="plain OSC: one address per shape or one message with all 52 weights")
    out.add_argument("--osc-address", default=None,
                     help="plain OSC address (per-shape: must contain {name}; "
                          "default /anytalk/{name} or /anytalk/weights)")
    out.add_argument("--livelink-subject", default="AnyTalk", help="Live Link subject name")
    out.add_argument("--livelink-device", default=None, metavar="UUID",
                     help="Live Link device UUID (default: random per run)")
    out.add_argument("--vts-map", metavar="FILE.json", default=None,
                     help="VTube Studio: parameter mapping table replacing the built-in one "
                          "(MouthOpen, MouthSmile, MouthX, CheekPuff, TongueOut; README)")
    out.add_argument("--vts-weight", type=float, default=1.0, metavar="W",
                     help="VTube Studio: blend weight 0..1 against its own face tracking (default 1)")
    out.add_argument("--vts-face-found", action="store_true",
                     help="VTube Studio: report the face as found (audio-only setups: no "
                          "'tracking lost' animation)")
    out.add_argument("--merge-vmc", metavar="[HOST:]PORT", default=None,
                     help="mouth-only merge: receive a face tracker's VMC stream on this port "
                          "(host default 127.0.0.1) and forward it to the --protocol vmc target "
                          "with only the mouth and jaw blendshapes replaced by ours (README "
                          "'Merge with a face tracker')")
    out.add_argument("--record", metavar="OUT.csv", default=None,
                     help="also record the stream as Live Link Face CSV (wav2csv layout; a take of "
                          "--input-wav F matches 'wav2csv F')")

    add_post_arguments(parser, offline=False)

    run = parser.add_argument_group("run")
    run.add_argument("--reconnect", action="store_true",
                     help="when the input device disappears, keep retrying instead of exiting")
    run.add_argument("--reconnect-timeout", type=float, default=None, metavar="S",
                     help="with --reconnect: give up after S seconds (default: never)")
    run.add_argument("--duration", type=float, default=None, metavar="S",
                     help="stop after S seconds of wall time")
    run.add_argument("--status", choices=("auto", "always", "never"), default="auto",
                     help="one-line status display on stderr (auto: only on a terminal)")
    run.add_argument("--measure-latency", action="store_true",
                     help="also send Live Link to a loopback probe and report capture-to-arrival latency")
    run.add_argument("--json", action="store_true", help="print the final summary as JSON on stdout")


def _targets(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(protocol, target) pairs from the repeatable --osc / --protocol options, each
    checked (:func:`~anytalk_rt.runtime.sinks.base.parse_target`) before anything starts."""
    from anytalk_rt.runtime.sinks.base import parse_target

    pairs = _target_pairs(args)
    for protocol, target in pairs:
        parse_target(target, protocol)
    return pairs


def _target_pairs(args: argparse.Namespace) -> list[tuple[str, str]]:
    from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS

    osc, proto = list(args.osc), list(args.protocol)
    if not osc and not proto:
        return [("vmc", f"127.0.0.1:{DEFAULT_PORTS['vmc']}")]
    if not osc:
        return [(p, f"127.0.0.1:{DEFAULT_PORTS[p]}") for p in proto]
    if not proto:
        proto = ["vmc"]
    if len(proto) == 1:
        proto = proto * len(osc)
    if len(proto) != len(osc):
        raise AnyTalkError(f"{len(osc)} --osc targets but {len(proto)} --protocol values: give one "
                           "--protocol for all targets or one per --osc, in the same order")
    return list(zip(proto, osc))


def _model_path(args: argparse.Namespace):
    """The ONNX model: ``--model`` (a file, a folder holding one, or a built-in name, as in
    ``wav2csv``) or the built-in variant picked by ``--lookahead``."""
    from anytalk_rt.runtime.models import builtin_model_path, resolve_model

    if args.model is not None:
        if args.lookahead is not None:
            raise AnyTalkError("--lookahead picks a built-in model; leave it out when giving --model")
        return resolve_model(args.model)
    return builtin_model_path("lowlatency" if args.lookahead == "low" else "default")


def _source(args: argparse.Namespace):
    from anytalk_rt.runtime.mic_source import MicSource
    from anytalk_rt.runtime.stdin_source import StdinSource
    from anytalk_rt.runtime.wav_source import WavSource

    chosen = [n for n, v in (("--input-wav", args.input_wav), ("--stdin-rate", args.stdin_rate),
                             ("--device", args.device)) if v is not None]
    if len(chosen) > 1:
        raise AnyTalkError(f"{' and '.join(chosen)} are alternatives: give only one input")
    if args.loop and args.input_wav is None:
        raise AnyTalkError("--loop only applies to --input-wav")
    if args.input_wav is not None:
        return WavSource(args.input_wav, loop=args.loop, speed=args.speed)
    if args.stdin_rate is not None:
        return StdinSource(args.stdin_rate, args.stdin_channels, args.stdin_format)
    return MicSource(args.device, sample_rate=args.samplerate)


def _sigterm(signum, frame):  # turn SIGTERM into the same clean stop as Ctrl-C
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    """Run the live pipeline until the input ends, --duration, Ctrl-C or an error."""
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.latency_probe import LatencyProbe
    from anytalk_rt.runtime.live import LivePipeline
    from anytalk_rt.runtime.live_plan import plan_live
    from anytalk_rt.runtime.sinks.csv import CsvRecorder
    from anytalk_rt.runtime.sinks.livelink import LiveLinkSink
    from anytalk_rt.runtime.sinks.network import make_network_sink

    if not (0 < args.fps <= 1000):
        raise AnyTalkError(f"--fps must be in (0, 1000], got {args.fps:g}")
    if args.samplerate is not None and args.samplerate <= 0:
        raise AnyTalkError(f"--samplerate must be a positive rate in Hz (e.g. 48000), got {args.samplerate}")
    if args.duration is not None and args.duration <= 0:
        raise AnyTalkError(f"--duration must be > 0 seconds, got {args.duration:g}")
    from anytalk_rt.runtime.postprocess import post_config_from_args

    post = post_config_from_args(args)
    targets = _targets(args)
    if args.frames_per_call is not None and args.frames_per_call < 1:
        raise AnyTalkError(f"--frames-per-call must be >= 1, got {args.frames_per_call}")
    if args.block_ms is not None and not (0 < args.block_ms <= 100):
        raise AnyTalkError(f"--block-ms must be in (0, 100], got {args.block_ms:g}")
    engine = StreamingEngine(_model_path(args))
    from anytalk_rt.runtime.writers import is_arkit_model

    if args.measure_latency and not is_arkit_model(engine.card.shape_names):
        raise AnyTalkError("--measure-latency listens with a Live Link probe, which needs an "
                           "ARKit model; leave it out for this model")
    sinks = [make_network_sink(p, t, args.fps, bundle=not args.no_bundle, vmc_shapes=args.vmc_shapes,
                               osc_mode=args.osc_mode, osc_address=args.osc_address,
                               livelink_subject=args.livelink_subject,
                               livelink_device=args.livelink_device, vts_map=args.vts_map,
                               vts_weight=args.vts_weight, vts_face_found=args.vts_face_found)
             for p, t in targets]
    if args.merge_vmc is not None:  # the VMC target gets the tracker's stream with our mouth
        from anytalk_rt.runtime.vmc_relay import merge_relay_sinks

        sinks = merge_relay_sinks(args.merge_vmc, targets, sinks, vmc_shapes=args.vmc_shapes,
                                  bundle=not args.no_bundle)
    probe = None
    if args.measure_latency:
        probe = LatencyProbe()
        sinks.append(LiveLinkSink("127.0.0.1", probe.port, fps=args.fps, subject="latency-probe"))
    if args.record:
        sinks.append(CsvRecorder(args.record, args.fps))
    try:
        source = _source(args)
        plan = plan_live(engine.card, source.sample_rate, args.frames_per_call, args.block_ms,
                         None if args.resampler == "auto" else args.resampler,
                         sampling=None if args.frame_sampling == "auto" else args.frame_sampling,
                         max_block_ms=source.max_block_ms, can_align=source.can_align)
        plan.apply(engine, source)
    except BaseException:
        for s in sinks:
            s.close()
        raise
    try:  # a sink may refuse the model's shapes (Live Link needs ARKit names)
        pipe = LivePipeline(source, engine, sinks, fps=args.fps, post=post, reconnect=args.reconnect,
                            reconnect_timeout=args.reconnect_timeout,
                            on_frame=probe.on_frame if probe else None, sampling=plan.sampling)
    except BaseException:
        for s in sinks:
            s.close()
        if probe:
            probe.close()
        raise
    if probe:
        probe.attach(pipe)
    show = args.status == "always" or (args.status == "auto" and sys.stderr.isatty())
    status = (lambda st: print("\r" + st.status_line(), end="", file=sys.stderr, flush=True)) if show else None
    old = signal.signal(signal.SIGTERM, _sigterm) if _main_thread() else None
    # A shell starts background jobs (`anytalk-rt live ... &` in a script) with SIGINT ignored,
    # and Python then never raises KeyboardInterrupt: Ctrl-C / kill -INT must still stop us.
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler) if _main_thread() else None
    print(f"live: {source.name} ({source.sample_rate} Hz, {source.channels} ch) -> "
          + ", ".join(s.label for s in sinks) + f" at {args.fps:g} fps; Ctrl-C to stop",
          file=sys.stderr, flush=True)
    print(f"live: {plan.describe()}", file=sys.stderr, flush=True)
    if not plan.fits:
        print(f"warning: these settings exceed the {plan.budget_ms:.0f} ms latency budget",
              file=sys.stderr, flush=True)
    try:
        stats = pipe.run(duration=args.duration, status=status)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
        if old_int is not None:
            signal.signal(signal.SIGINT, old_int)
    if show:
        print(file=sys.stderr)
    summary = stats.summary()
    if probe:
        import time

        time.sleep(0.05)
        arrived = probe.latencies_ms()
        probe.close()
        import numpy as np

        summary["measured"] = {f"p{q}_ms": round(float(np.percentile(arrived, q)), 2) if arrived else None
                               for q in (50, 95, 99)}
        summary["measured"]["frames"] = len(arrived)
    print(stats.summary_text(), file=sys.stderr)
    if probe and summary["measured"]["frames"]:
        m = summary["measured"]
        print(f"  measured capture->arrival at a loopback socket: p50 {m['p50_ms']:.1f} / "
              f"p95 {m['p95_ms']:.1f} / p99 {m['p99_ms']:.1f} ms", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    if stats.error:
        print(f"error: {stats.error}", file=sys.stderr)
        return 2
    return 0


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
