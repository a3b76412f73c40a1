"""The live pipeline: source -> ring buffer -> inference thread -> post-processing -> sinks.

Clock: every frame is stamped with *audio* time (samples delivered / rate), never
wall time. The engine produces frames at its own rate (100 Hz); :class:`FrameResampler`
turns them into frames at ``fps`` on audio time, either by linear interpolation
(emitting frame ``j``, time ``j / fps``, as soon as an engine frame at or after that
time exists) or by holding the latest engine frame at or before it (emitted with that
engine frame, showing the pose of up to one engine hop earlier). No
frame index is ever skipped; audio lost to ring-buffer overruns is counted and reported
as dropped frames, frames sent later than the algorithmic latency plus a margin are
counted as late.

Latency bookkeeping: each block read from the ring carries the monotonic time its last
sample arrived; the capture time of a sample at audio time ``t`` is estimated from that
(``arrival - (block_end - t)``). The measured latency of a frame is its send time minus
the capture time of the sample whose pose the frame shows (its own time when
interpolated, the held engine frame's when held), so it includes the model's
lookahead, block buffering, resampling and compute. :attr:`LiveStats.algorithmic_ms` is
the part fixed by design (:func:`algorithmic_latency_ms`: lookahead + one block (none on
the call grid) + resampler delay, + one engine frame for interpolated frames, + batching
beyond one hop).

Frame layout: an ARKit model's frames carry the 52 ARKit shapes in Apple's order
(model columns matched by name); any other model's (e.g. retargeted to a VRM's
expressions) carry its own shapes in its own order. Each sink is told which by
:meth:`~anytalk_rt.runtime.sinks.base.Sink.bind` and may refuse (Live Link: ARKit only).

Cost is kept small (the live budget is a few % of one core): the consumer sleeps on the
ring until the samples the engine's next graph call needs have arrived
(:meth:`~anytalk_rt.runtime.engine.StreamingEngine.samples_needed`), so it wakes at most
once per audio block; the audio thread copies raw bytes into the ring
(:meth:`~anytalk_rt.runtime.ringbuffer.RingBuffer.write_frames`); the level meter is a
dot product per 10 ms hop, the post-processing works in place and the sinks patch
floats into precomputed datagrams.

Device loss: the source raises :class:`~anytalk_rt.runtime.sources.DeviceLost`; with
``reconnect`` the pipeline warns once and retries every second (up to
``reconnect_timeout`` seconds, ``None`` = forever), otherwise it ends with that error.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52, reorder_to
from anytalk_rt.errors import AnyTalkError, ModelError
from anytalk_rt.runtime.frame_clock import CaptureClock, FrameResampler
from anytalk_rt.runtime.latency_probe import LatencyProbe
from anytalk_rt.runtime.level_norm import LevelNormaliser
from anytalk_rt.runtime.live_parts import CAPTURE, INFERENCE, OTHER, POST, RESAMPLE, SINKS, PartTimer
from anytalk_rt.runtime.live_plan import algorithmic_latency_ms, resampler_delay_ms
from anytalk_rt.runtime.live_stats import LiveStats
from anytalk_rt.runtime.postprocess import PostChain, PostConfig
from anytalk_rt.runtime.sinks.base import Frame, Sink, Warn, stderr_warn
from anytalk_rt.runtime.sources import DeviceLost, Source


# ---------------------------------------------------------------- engine adapter
def _engine_frames(result) -> tuple[np.ndarray, np.ndarray]:
    """(times, weights) from an engine ``push``/``flush`` result."""
    if result is None:
        return np.zeros(0), np.zeros((0, 0), dtype=np.float32)
    if hasattr(result, "times"):
        return np.asarray(result.times, dtype=np.float64), np.asarray(result.weights, dtype=np.float32)
    times, weights = result[0], result[1]
    return np.asarray(times, dtype=np.float64), np.asarray(weights, dtype=np.float32)


def arkit_index(shape_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(target positions in ARKIT_52, source columns) for the model's ARKit shapes."""
    idx = reorder_to(shape_names, ARKIT_52)
    dst = np.array([k for k, i in enumerate(idx) if i is not None], dtype=np.int64)
    src = np.array([i for i in idx if i is not None], dtype=np.int64)
    if len(dst) == 0:
        raise ModelError("the model's shapes are not ARKit blendshapes")
    return dst, src


def frame_layout(shape_names: Sequence[str]) -> tuple[list[str], np.ndarray | None]:
    """(names of the live frames' columns, model column per frame column or None = as is).

    ARKit models (every name an ARKit shape in any spelling) -> :data:`ARKIT_52` and
    the column of each (-1 where the model lacks it); other models -> their own names."""
    from anytalk_rt.runtime.writers import is_arkit_model

    names = list(shape_names)
    if not is_arkit_model(names):
        return names, None
    idx = reorder_to(names, ARKIT_52)
    if idx == list(range(len(ARKIT_52))):
        return list(ARKIT_52), None
    return list(ARKIT_52), np.array([-1 if i is None else i for i in idx], dtype=np.int64)


# ---------------------------------------------------------------- pipeline
class LivePipeline:
    """Runs the inference loop on its own thread; see the module docstring."""

    def __init__(self, source: Source, engine, sinks: Sequence[Sink], fps: float = 60.0,
                 post: PostConfig | None = None, reconnect: bool = False,
                 reconnect_timeout: float | None = 30.0, late_margin_ms: float = 50.0,
                 warn: Warn = stderr_warn,
                 on_frame: Callable[[Frame, float], None] | None = None,
                 sampling: str = "linear", parts: PartTimer | None = None):
        self.source = source
        self.engine = engine
        self.sinks = list(sinks)
        self.fps = float(fps)
        card = engine.card
        self.resampler = FrameResampler(fps, sampling, step=card.hop / card.sample_rate)
        self.model_names = list(engine.card.shape_names)
        self.names, self._cols = frame_layout(self.model_names)
        for sink in self.sinks:  # may refuse the layout (AnyTalkError) before anything starts
            sink.bind(self.names)
        self._missing = None if self._cols is None else (self._cols < 0)
        # The one post-processing chain (wav2csv runs the same on the same audio).
        self.chain = PostChain(self.names, source.sample_rate,
                               float(getattr(card, "lookahead_ms", 0.0)) / 1000.0, post or PostConfig())
        self.post, self.meter = self.chain.processor, self.chain.meter
        cfg = post or PostConfig()
        self.level_norm = LevelNormaliser(source.sample_rate) if cfg.level_norm else None
        self.clock = CaptureClock(source.sample_rate)
        self.reconnect = reconnect
        self.reconnect_timeout = reconnect_timeout
        self.warn = warn
        self.on_frame = on_frame
        self.stats = LiveStats(fps=self.fps, algorithmic_ms=algorithmic_latency_ms(engine, source, sampling),
                               late_margin_ms=late_margin_ms, sample_rate=source.sample_rate)
        self.stats.pending_s = self._pending_s()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._thread_cpu0: float | None = None  # inference thread CPU time at the first audio
        self.parts = parts  # CPU per part of the loop (bench live), None = not timed

    def _pending_s(self) -> float:
        """Audio at the end of the input that frames wait for (lookahead + resampler)."""
        card = self.engine.card
        pend = float(getattr(card, "lookahead_ms", 0.0)) / 1000.0
        return pend + resampler_delay_ms(card, self.source.sample_rate,
                                    getattr(self.engine, "resampler", "standard")) / 1000.0

    # -- frames
    def _emit(self, result, end: float | None = None) -> None:
        times, weights = _engine_frames(result)
        if len(times) == 0:
            return
        if self._cols is not None:  # ARKit model in another column order
            weights = weights[:, np.maximum(self._cols, 0)]
            weights[:, self._missing] = 0.0
        stats, sinks, chain, parts = self.stats, self.sinks, self.chain, self.parts
        late_ms = stats.algorithmic_ms + stats.late_margin_ms
        for j, t, w, pose_t in self.resampler.feed(times, weights, end):
            w = chain.frame(t, w)
            frame = Frame(j, t, w, pose_t)
            if parts is not None:
                parts.mark(POST)
            for sink in sinks:
                sink.send(frame)
            sent = time.monotonic()
            if parts is not None:
                parts.mark(SINKS)
            stats.frames += 1
            captured = self.clock.wall_of(pose_t)  # from the sample whose pose is shown
            if captured is not None:
                lat = 1000.0 * (sent - captured)
                stats.latencies_ms.append(lat)
                if lat > late_ms:
                    stats.late += 1
            if self.on_frame is not None:
                self.on_frame(frame, sent)
            if parts is not None:
                parts.mark(OTHER)
        if self.post.gate is not None:
            self.stats.gate_open = self.post.gate.is_open

    def _handle_loss(self, exc: DeviceLost) -> bool:
        """Reconnect per the flag; returns False when the run must end."""
        if not (self.reconnect and self.source.can_reconnect):
            self.stats.error = str(exc)
            self.stats.finished_reason = "device lost"
            return False
        self.warn(f"{exc}; reconnecting every 1 s"
                  + (f" for up to {self.reconnect_timeout:g} s" if self.reconnect_timeout else ""))
        t0 = time.monotonic()
        while not self._stop.is_set():
            try:
                self.source.reconnect()
            except AnyTalkError as again:
                if self.reconnect_timeout is not None and time.monotonic() - t0 > self.reconnect_timeout:
                    self.stats.error = f"{exc}; gave up reconnecting after {self.reconnect_timeout:g} s ({again})"
                    self.stats.finished_reason = "device lost"
                    return False
                self._stop.wait(1.0)
                continue
            self.stats.reconnects += 1
            self.warn(f"reconnected to {self.source.name}")
            return True
        return False

    def _loop(self) -> None:
        src = self.source
        sr = src.sample_rate
        engine, parts = self.engine, self.parts
        needed = getattr(engine, "samples_needed", None)
        split = hasattr(engine, "to_model_rate") and hasattr(engine, "push_model_rate")
        while not self._stop.is_set():
            ring = src.ring
            # Sleep until the engine's next graph call can run (one wake-up per call).
            if not src.finished:
                want = needed(sr) if needed is not None else 1
                if ring.available < want and not ring.wait(0.1, want):
                    if parts is not None:
                        parts.idle += 1
                    if self._stop.is_set():
                        break
                    if not src.finished:
                        try:  # no (or not enough) audio for 100 ms: is the input alive?
                            src.check()
                        except DeviceLost as exc:
                            if not self._handle_loss(exc):
                                break
                        continue
            if parts is not None:
                parts.begin()
            blk = ring.read(reuse=True)  # everything below copies what it keeps
            if blk is None:
                if parts is not None:
                    parts.mark(OTHER)
                    parts.end()
                if src.finished and ring.available == 0:
                    self._emit(engine.flush(), end=self.stats.audio_seconds)
                    self.stats.flushed = True
                    self.stats.finished_reason = "end of input"
                    break
                continue
            self.clock.add(blk.start, blk.end, blk.wall_end)
            if self.stats.first_block is None:
                self.stats.first_block = (blk.end, blk.wall_end)
                # Rates (fps, CPU) count from the first audio, not device start-up.
                self.stats.started_wall = time.monotonic()
                self.stats.started_cpu = time.process_time()
                self._thread_cpu0 = time.thread_time()
            self.stats.last_block = (blk.end, blk.wall_end)
            x = blk.samples
            mono = x[:, 0] if x.shape[1] == 1 else x.mean(axis=1, dtype=np.float32)
            self.meter.push(mono)  # the gate reads the raw level; the model the normalised one
            if self.level_norm is not None:
                mono = self.level_norm.process(mono)
            self.stats.input_db = self.meter.latest
            self.stats.audio_seconds = blk.end / sr
            self.stats.overrun_samples = ring.overrun_samples
            if parts is None:
                self._emit(engine.push(mono, sr))
                continue
            parts.mark(CAPTURE)
            if split:
                x = engine.to_model_rate(mono, sr)
                parts.mark(RESAMPLE)
                result = engine.push_model_rate(x)
            else:
                result = engine.push(mono, sr)
            parts.mark(INFERENCE)
            self._emit(result)
            parts.end()

    def _run(self) -> None:
        try:
            self._loop()
        except AnyTalkError as exc:
            self.stats.error = str(exc)
            self.stats.finished_reason = "error"
        except Exception as exc:  # a bug: report it in one line, never a traceback loop
            self.stats.error = f"internal error: {type(exc).__name__}: {exc}"
            self.stats.finished_reason = "error"
        finally:
            self.stats.ended_wall = time.monotonic()
            self.stats.ended_cpu = time.process_time()
            if self._thread_cpu0 is not None:  # this is the inference thread: its own CPU time
                self.stats.inference_cpu_s = time.thread_time() - self._thread_cpu0
            self.stats.pending_s = self._pending_s() + float(getattr(self.engine, "buffered_s", 0.0))

    # -- control
    def start(self) -> None:
        """Start the source and the inference thread."""
        self.stats.started_wall = time.monotonic()
        self.stats.started_cpu = time.process_time()
        self.source.start()
        self._thread = threading.Thread(target=self._run, name="anytalk-live", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        """True while the inference thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        """Stop the thread, the source and the sinks; fill in the final counters."""
        self._stop.set()
        self.source.ring.wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self.stats.finished_reason == "running":
            self.stats.finished_reason = "stopped"
        self.source.stop()
        close_errors = []
        for sink in self.sinks:
            try:
                sink.close()
            except AnyTalkError as exc:
                close_errors.append(str(exc))
        if close_errors and not self.stats.error:
            self.stats.error = "; ".join(close_errors)
        self.stats.sink_stats = [s.stats() for s in self.sinks]
        if self.stats.ended_wall is None:
            self.stats.ended_wall = time.monotonic()
            self.stats.ended_cpu = time.process_time()

    def run(self, duration: float | None = None, status: Callable[[LiveStats], None] | None = None,
            status_interval: float = 0.25) -> LiveStats:
        """Run until the input ends, ``duration`` seconds pass, an error, or Ctrl-C.

        ``KeyboardInterrupt`` ends the run cleanly (it is not re-raised)."""
        self.start()
        t_end = None if duration is None else time.monotonic() + duration
        try:
            while self.running:
                if t_end is not None and time.monotonic() >= t_end:
                    break
                self._thread.join(timeout=status_interval)
                if status is not None and self.running:
                    status(self.stats)
        except KeyboardInterrupt:
            self.stats.finished_reason = "interrupted"
        finally:
            self.stop()
        return self.stats


# ---------------------------------------------------------------- latency measurement
def measure_latency(source: Source, engine, fps: float = 60.0, duration: float | None = None,
                    post: PostConfig | None = None, extra_sinks: Sequence[Sink] = (),
                    sampling: str = "linear", breakdown: bool = True) -> dict:
    """Run ``source`` through the pipeline into a loopback Live Link receiver.

    Returns the run summary plus ``p50_ms``/``p95_ms``/``p99_ms`` of capture-to-arrival
    latency measured at the receiving socket, ``send_p50_ms``... of capture-to-send,
    ``algorithmic_ms``, ``cpu_percent`` (this process, % of one core: the receiver runs
    in a child process, as a receiving app would, and its own CPU is
    ``cpu_percent_probe``), ``drift_frames`` and, with ``breakdown``, ``cpu_parts``: the
    inference thread's CPU per part of its loop (:mod:`anytalk_rt.runtime.live_parts`).
    """
    from anytalk_rt.runtime.sinks.livelink import LiveLinkSink

    probe = LatencyProbe()
    parts = PartTimer() if breakdown else None
    try:
        sink = LiveLinkSink("127.0.0.1", probe.port, fps=fps, subject="latency-probe")
        pipe = LivePipeline(source, engine, [sink, *extra_sinks], fps=fps, post=post,
                            on_frame=probe.on_frame, sampling=sampling, parts=parts)
        probe.attach(pipe)
        stats = pipe.run(duration=duration)
        time.sleep(0.05)  # let the last datagrams land
        arrived = probe.latencies_ms()
    finally:
        probe.close()
    out = stats.summary()
    send = {f"send_p{q}_ms": out.pop(f"p{q}_ms") for q in (50, 95, 99)}
    out.update(send)
    for q in (50, 95, 99):
        out[f"p{q}_ms"] = round(float(np.percentile(arrived, q)), 2) if arrived else None
    out["measured_frames"] = len(arrived)
    wall = out["wall_seconds"]
    out["cpu_percent_probe"] = round(100.0 * probe.cpu_s / wall, 2) if wall > 0 else 0.0
    out["cpu_percent_runtime"] = out["cpu_percent"]  # the receiver is not in this process
    # audio thread (file pacer or PortAudio callback), audio-server client, status display
    rest = out["cpu_percent_runtime"] - out["cpu_percent_inference"]
    out["cpu_percent_audio_other"] = round(max(0.0, rest), 2)
    if parts is not None:
        out["cpu_parts"] = parts.percent(stats.inference_cpu_s, wall)
        out["wakeups_per_s"] = round(parts.bursts / wall, 1) if wall > 0 else 0.0
        out["idle_wakeups_per_s"] = round(parts.idle / wall, 1) if wall > 0 else 0.0
    out["input_latency_ms"] = round(1000.0 * float(getattr(source, "input_latency_s", 0.0)), 2)
    return out
