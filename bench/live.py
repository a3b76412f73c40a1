"""``anytalk-rt bench live``: capture-to-packet latency, CPU and frame-clock drift of ``live``.

Two runs of the real pipeline (:class:`anytalk_rt.runtime.live.LivePipeline`):

1. **Real time** (``--seconds``): a WAV file paced in real time (or ``--device``, e.g.
   ``pulse`` with a PulseAudio null sink) streams through the engine into a Live Link
   sink aimed at a loopback receiving socket in a child process
   (:class:`anytalk_rt.runtime.latency_probe.LatencyProbe`: the receiving app is never
   part of the live process). Per frame, latency = arrival of the packet at the socket
   minus the capture time of the audio sample at the frame's time (p50/p95/p99; both
   processes stamp with the machine's monotonic clock). ``cpu_percent`` is the live
   process's CPU time over the run's wall time (% of one core), split into
   ``cpu_percent_inference`` (the inference thread: engine, post-processing, sinks) and
   ``cpu_percent_audio_other`` (the audio thread, an audio server's client thread, the
   main thread); ``cpu_percent_probe`` is the receiver's, reported apart
   (``cpu_percent_runtime`` equals ``cpu_percent`` and is kept for older readers).
2. **Simulated** (``--simulate-minutes``): the file looped as fast as possible for that
   much audio; ``drift_frames`` = frames sent minus ``duration x fps`` frames on the
   audio clock.

``algorithmic_ms`` is the latency fixed by design (model lookahead + batching + one
block + resampler delay, + one engine frame for interpolated output frames), reported
apart from the measured values. With held output frames
(:class:`anytalk_rt.runtime.frame_clock.FrameResampler`) latency is measured from the sample
whose pose a frame shows, not from the frame's nominal time.
The paced WAV stands in for a microphone: it is planned with a microphone's block
limit (:attr:`anytalk_rt.runtime.mic_source.MicSource.max_block_ms`, 10 ms), not with the
longer blocks ``live --input-wav`` gets (``--file-blocks`` measures those).
The settings are those ``anytalk-rt live`` would choose
(:func:`anytalk_rt.runtime.live_plan.plan_live`: least frames per call, output frame sampling,
block length and resampler from the model card, blocks on the call grid where they fit)
unless given; they are reported as ``frames_per_call``, ``frame_sampling``, ``block_ms``,
``blocks_on_call_grid``, ``resampler`` and ``budget_ms``. ``targets`` lists the issue's goals
(CPU <= 5% of a core, p99 <= algorithmic + 20 ms, algorithmic within the budget).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``bench live`` options."""
    parser.add_argument("--model", default=None, help="student ONNX (default: built-in)")
    parser.add_argument("--lookahead", choices=("default", "low"), default=None,
                        help="built-in variant (not with --model)")
    parser.add_argument("--input", default=None, metavar="WAV",
                        help="audio to stream (default: a synthetic speech-like signal)")
    parser.add_argument("--device", default=None,
                        help="capture from this input device instead of a paced WAV (e.g. pulse)")
    parser.add_argument("--seconds", type=float, default=10.0, help="real-time run length (default 10)")
    parser.add_argument("--simulate-minutes", type=float, default=10.0,
                        help="minutes of simulated input for the drift check (0 = skip; default 10)")
    parser.add_argument("--fps", type=float, default=60.0, help="output fps (default 60)")
    parser.add_argument("--frames-per-call", type=int, default=None,
                        help="model frames per inference call (default: as live plans it)")
    parser.add_argument("--block-ms", type=float, default=None,
                        help="source block in ms (default: as live plans it)")
    parser.add_argument("--resampler", choices=("auto", "standard", "low-delay"), default="auto",
                        help="input resampler design (default auto: as live plans it)")
    parser.add_argument("--frame-sampling", choices=("auto", "linear", "hold"), default="auto",
                        help="output frame sampling (default auto: as live plans it)")
    parser.add_argument("--file-blocks", action="store_true",
                        help="plan the paced WAV as 'live --input-wav' does (blocks up to 40 ms) "
                             "instead of as the microphone it stands in for (blocks up to 10 ms)")
    parser.add_argument("--vmc", default=None, metavar="HOST:PORT",
                        help="also send VMC (as 'live --protocol vmc' does) to this receiver; "
                             "its cost shows in the 'sinks' part of the CPU breakdown")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _synthetic_wav(folder: Path) -> Path:
    """A 10 s speech-like test signal (voiced bursts and pauses) at 48 kHz."""
    import numpy as np
    import soundfile as sf

    sr = 48000
    t = np.arange(10 * sr) / sr
    rng = np.random.default_rng(0)
    f0 = 120 + 40 * np.sin(2 * np.pi * 0.3 * t)
    phase = 2 * np.pi * np.cumsum(f0) / sr
    voice = sum(np.sin(k * phase) / k for k in range(1, 8))
    env = np.clip(np.sin(2 * np.pi * 2.5 * t) * 2, 0, 1) * (np.sin(2 * np.pi * 0.2 * t) > -0.5)
    x = 0.15 * voice * env + 0.002 * rng.standard_normal(len(t))
    path = folder / "bench_live.wav"
    sf.write(str(path), x.astype(np.float32), sr, subtype="PCM_16")
    return path


def run_bench(model=None, input_wav=None, device=None, seconds: float = 10.0,
              simulate_minutes: float = 10.0, fps: float = 60.0, frames_per_call: int | None = None,
              block_ms: float | None = None, resampler: str | None = None,
              sampling: str | None = None, file_blocks: bool = False, vmc: str | None = None) -> dict:
    """Run both measurements; returns the JSON-able result (see the module docstring)."""
    from anytalk_rt.errors import AnyTalkError
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.live import LivePipeline, measure_latency
    from anytalk_rt.runtime.live_plan import plan_live
    from anytalk_rt.runtime.mic_source import MicSource
    from anytalk_rt.runtime.wav_source import WavSource

    if seconds <= 0 or simulate_minutes < 0:
        raise AnyTalkError("--seconds must be > 0 and --simulate-minutes >= 0")
    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(input_wav) if input_wav else _synthetic_wav(Path(tmp))
        engine = StreamingEngine(model)
        source = MicSource(device) if device else WavSource(wav, loop=True)
        # The paced WAV stands in for a microphone unless told otherwise: same block limit.
        max_block = source.max_block_ms if (device or file_blocks) else MicSource.max_block_ms
        plan = plan_live(engine.card, source.sample_rate, frames_per_call, block_ms, resampler,
                         sampling=sampling, max_block_ms=max_block, can_align=source.can_align)
        plan.apply(engine, source)
        extra = []
        if vmc is not None:
            from anytalk_rt.runtime.sinks.base import parse_target
            from anytalk_rt.runtime.sinks.vmc import VmcSink

            extra.append(VmcSink(*parse_target(vmc, "vmc")))
        live = measure_latency(source, engine, fps=fps, duration=seconds, sampling=plan.sampling,
                               extra_sinks=extra)
        result = {k: live[k] for k in ("p50_ms", "p95_ms", "p99_ms", "algorithmic_ms", "cpu_percent",
                                       "cpu_percent_runtime", "cpu_percent_probe", "cpu_percent_inference",
                                       "cpu_percent_audio_other",
                                       "send_p50_ms", "send_p95_ms", "send_p99_ms", "late", "dropped")}
        result["drift_frames"] = live["drift_frames"]
        for k in ("cpu_parts", "wakeups_per_s", "idle_wakeups_per_s"):
            result[k] = live[k]
        result["realtime_frames"] = live["frames"]
        result["realtime_seconds"] = live["wall_seconds"]
        result["clock_drift_ms"] = live["clock_drift_ms"]
        result["input_latency_ms"] = live["input_latency_ms"]
        result["lookahead_ms"] = float(engine.card.lookahead_ms)
        result.update(frames_per_call=plan.frames_per_call, block_ms=plan.block_ms,
                      blocks_on_call_grid=plan.aligned,
                      resampler=plan.resampler, frame_sampling=plan.sampling, budget_ms=plan.budget_ms,
                      sample_rate=source.sample_rate, max_block_ms=max_block)
        result["targets"] = {"cpu_percent": 5.0, "p99_ms": round(plan.algorithmic_ms + 20.0, 2),
                             "algorithmic_ms": plan.budget_ms}
        result["model"] = str(engine.model_path)
        result["source"] = source.name
        result["sinks"] = [st["sink"] for st in live["sinks"]]
        if simulate_minutes > 0:
            sim_src = WavSource(wav, loop=True, speed=0, max_seconds=simulate_minutes * 60)
            plan.apply(engine, sim_src)  # a new stream, the same blocks (and grid)
            stats = LivePipeline(sim_src, engine, [], fps=fps, warn=lambda m: None,
                                 sampling=plan.sampling).run()
            result["drift_frames"] = stats.drift_frames()
            result["simulated_minutes"] = simulate_minutes
            result["simulated_frames"] = stats.frames
            result["simulated_cpu_s_per_audio_min"] = round(
                stats.cpu_percent() / 100 * stats.wall_seconds() / simulate_minutes, 3)
    return result


def breakdown_line(res: dict) -> str:
    """The CPU breakdown per part (% of one core): the audio thread, then the inference
    thread's parts (:mod:`anytalk_rt.runtime.live_parts`)."""
    p = res["cpu_parts"]
    inner = ", ".join(f"{k} {p[k]:.2f}" for k in ("capture", "resample", "inference", "post", "sinks",
                                                    "other", "wakeups"))
    return (f"CPU by part (% of a core): audio thread {res['cpu_percent_audio_other']:.2f}; "
            f"inference thread: {inner} ({res['wakeups_per_s']:g} wake-ups/s with audio, "
            f"{res['idle_wakeups_per_s']:g}/s without)")


def run(args: argparse.Namespace) -> int:
    """CLI entry: print a table or one JSON object."""
    from anytalk_rt.errors import AnyTalkError

    if args.model is not None and args.lookahead is not None:
        raise AnyTalkError("--lookahead picks a built-in model; leave it out when giving --model")
    model = args.model or ("lowlatency" if args.lookahead == "low" else None)
    if args.frames_per_call is not None and args.frames_per_call < 1:
        raise AnyTalkError(f"--frames-per-call must be >= 1, got {args.frames_per_call}")
    res = run_bench(model, args.input, args.device, args.seconds, args.simulate_minutes, args.fps,
                    args.frames_per_call, args.block_ms, None if args.resampler == "auto" else args.resampler,
                    None if args.frame_sampling == "auto" else args.frame_sampling, args.file_blocks,
                    args.vmc)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"capture->packet latency  p50 {res['p50_ms']:.1f}  p95 {res['p95_ms']:.1f}  "
          f"p99 {res['p99_ms']:.1f} ms   (algorithmic {res['algorithmic_ms']:.1f} ms of a "
          f"{res['budget_ms']:.0f} ms budget, lookahead {res['lookahead_ms']:.0f} ms)")
    print(f"settings: at least {res['frames_per_call']} frame(s) per call, "
          f"{res['block_ms']:g} ms blocks{' on the call grid' if res['blocks_on_call_grid'] else ''}, "
          f"{res['resampler']} resampler, {res['frame_sampling']} output frames, "
          f"input {res['sample_rate']} Hz")
    print(f"CPU {res['cpu_percent']:.1f}% of one core (inference thread {res['cpu_percent_inference']:.1f}%, "
          f"audio thread and the rest {res['cpu_percent_audio_other']:.1f}%; the loopback receiver, "
          f"a separate process, {res['cpu_percent_probe']:.1f}%); late {res['late']}, dropped {res['dropped']}; "
          f"drift {res['drift_frames']} frames"
          + (f" over {res['simulated_minutes']:g} simulated minutes" if "simulated_minutes" in res else ""))
    print(breakdown_line(res))
    print(f"source: {res['source']}; sinks: {', '.join(res['sinks'])}; model: {res['model']}", file=sys.stderr)
    return 0
