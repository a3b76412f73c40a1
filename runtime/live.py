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

Latency plan (:func:`plan_live`, used by ``anytalk-rt live`` and ``bench live``): the
source block, the least hops per graph call (``frames_per_call``), the output frame
sampling and the input resampler are chosen from the model card, never per model file.
The budget is ``min(100 ms, 2 x lookahead)`` (the runtime's own buffering may add at
most the model's lookahead again, and nothing goes past the 100 ms lip-sync tolerance).
Live CPU is set by wake-ups, not by arithmetic: after a sleep, a graph call with its
frames costs ~1.7 ms of CPU with cold caches and an audio block ~0.25 ms, whatever
their length. The engine runs all the whole hops a block completes in one call, so
one call per block is the floor, and the planner picks the settings that fit with the
least :func:`plan_cost` (calls and blocks per second, weighted), then interpolated
before held frames, then the standard resampler before the low-delay one, with blocks up
to the source's :attr:`~anytalk_rt.runtime.sources.Source.max_block_ms`. A file or a pipe
may have long blocks: with 48 kHz input a 60 ms model gets 38 ms blocks, held frames and
the low-delay resampler (99.3 ms; 26 calls and 26 blocks a second where 4-hop calls on
8 ms blocks make 25 and 125: ~15% less live CPU measured side by side), the 50 ms default
model 3 hops per call on 25 ms blocks (98.2 ms). A microphone keeps blocks of 10 ms at
most (PortAudio's capture buffer is two blocks: long ones arrive late and unevenly), so
there the planner batches hops instead.

Blocks on the call grid (:func:`blocks_align`): a block of whole hops of input can end
exactly where a graph call's audio is complete, so the sample a call waits for is the
last of a block and the block adds no wait. :meth:`LivePlan.apply` sets the source's
grid from the engine's first call; a file pacer starts with a shorter block, a
microphone drops the head of its first PortAudio block (under one block). So a 48 kHz
microphone runs the 50 ms default model at 5 hops per call on 10 ms blocks with the
standard resampler: 93.2 ms, 20 calls and 100 blocks a second (off the grid: 8 ms
blocks and the low-delay resampler, 99.3 ms and 125 blocks); the 20 ms model 2 hops per
call (33.2 ms). Held frames save the engine hop an interpolated frame waits for, which
buys one more hop per call or a 10 ms longer block.

Frame layout: an ARKit model's frames carry the 52 ARKit shapes in Apple's order
(model columns matched by name); any other model's (e.g. retargeted to a VRM's
expressions) carry its own shapes in its own order. Each sink is told which by
:meth:`~anytalk_rt.runtime.sinks.Sink.bind` and may refuse (Live Link: ARKit only).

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

import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52, reorder_to
from anytalk_rt.errors import AnyTalkError, ModelError
from anytalk_rt.runtime.latency_probe import LatencyProbe
from anytalk_rt.runtime.postprocess import LevelMeter, PostConfig, PostProcessor
from anytalk_rt.runtime.sinks import Frame, Sink
from anytalk_rt.runtime.sources import DeviceLost, Source, _block_samples

Warn = Callable[[str], None]


def _stderr_warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- frame clock
SAMPLINGS = ("linear", "hold")
"""How output frames are taken from the 100 Hz engine frames (see :class:`FrameResampler`)."""


def _check_sampling(sampling: str) -> None:
    if sampling not in SAMPLINGS:
        raise AnyTalkError(f"frame sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")


class FrameResampler:
    """Engine frames (increasing audio times) -> frames at ``fps`` on the audio clock.

    ``sampling="linear"`` interpolates between the engine frames either side of an output
    frame's time, so a frame waits for the engine frame after it (one engine hop of
    latency). ``"hold"`` gives an output frame the latest engine frame at or before its
    time (``step`` = engine frame spacing, s): it goes out as soon as that frame exists,
    one hop sooner, showing the pose of up to one hop earlier (at 60 fps from 100 Hz:
    0, 6.7 or 3.3 ms). Each output is ``(index, time, weights, pose_time)``, where
    ``pose_time`` is the audio time of the pose the weights show (``time`` when
    interpolated); latency is measured from it.
    """

    def __init__(self, fps: float, sampling: str = "linear", step: float | None = None):
        if not fps > 0 or not math.isfinite(fps):
            raise AnyTalkError(f"--fps must be a positive number, got {fps}")
        _check_sampling(sampling)
        if sampling == "hold" and not (step is not None and step > 0):
            raise AnyTalkError("held frames need the engine frame spacing (step > 0 s)")
        self.fps = float(fps)
        self.sampling = sampling
        self.step = None if step is None else float(step)
        self.next_index = 0
        self._prev_t: float | None = None
        self._prev_w: np.ndarray | None = None

    def feed(self, times: np.ndarray, weights: np.ndarray,
             end: float | None = None) -> list[tuple[int, float, np.ndarray, float]]:
        """Add engine frames; returns the output frames ``(index, time, weights, pose_time)`` now due.

        ``end`` (s): the end of the audio, when these are the stream's last frames. Held
        frames stop before it (``ceil(duration x fps)`` frames in all, as interpolated
        frames and ``wav2csv``); the last engine frame would otherwise cover a hop past it.
        """
        out = []
        ts = np.asarray(times, dtype=np.float64).tolist()
        ws = np.asarray(weights, dtype=np.float32)
        if self.sampling == "hold":
            step = self.step
            # Frames before t + step take this engine frame's weights as they are (shared,
            # not copied: post-processing writes into a copy of its own).
            for t, w in zip(ts, ws):
                stop = t + step - 1e-9
                if end is not None:
                    stop = min(stop, end - 1e-9)
                while self.next_index / self.fps < stop:
                    out.append((self.next_index, self.next_index / self.fps, w, t))
                    self.next_index += 1
            return out
        for t, w in zip(ts, ws):
            while self.next_index / self.fps <= t + 1e-9:
                tj = self.next_index / self.fps
                if self._prev_t is None or tj <= self._prev_t or t <= self._prev_t:
                    wj = w.copy() if self._prev_w is None or tj >= t else self._prev_w.copy()
                else:
                    a = (tj - self._prev_t) / (t - self._prev_t)
                    wj = self._prev_w + (w - self._prev_w) * np.float32(a)
                out.append((self.next_index, tj, wj, tj))
                self.next_index += 1
            self._prev_t, self._prev_w = float(t), w
        return out


class CaptureClock:
    """Capture (monotonic) time of audio samples, from the ring's block stamps."""

    def __init__(self, sample_rate: int, keep: int = 2048):
        self.sample_rate = sample_rate
        self._blocks: deque[tuple[int, int, float]] = deque(maxlen=keep)

    def add(self, start: int, end: int, wall_end: float) -> None:
        """Record a block of samples [start, end) whose last sample arrived at ``wall_end``."""
        self._blocks.append((start, end, wall_end))

    def wall_of(self, t: float) -> float | None:
        """Estimated capture time of the sample at audio time ``t`` (None if unknown)."""
        s = t * self.sample_rate
        for start, end, wall in reversed(self._blocks):
            if start <= s < end or (s < start and start == self._blocks[0][0]):
                return wall - (end - s) / self.sample_rate
            if s >= end:  # after the newest block we know of
                return wall + (s - end) / self.sample_rate
        return None


# ---------------------------------------------------------------- statistics
@dataclass
class LiveStats:
    """Counters and latency samples of a live run (see :meth:`summary`)."""

    fps: float
    algorithmic_ms: float
    late_margin_ms: float = 50.0
    frames: int = 0
    late: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    audio_seconds: float = 0.0
    overrun_samples: int = 0
    sample_rate: int = 16000
    reconnects: int = 0
    started_wall: float = field(default_factory=time.monotonic)
    started_cpu: float = field(default_factory=time.process_time)
    ended_wall: float | None = None
    ended_cpu: float | None = None
    input_db: float = -120.0
    gate_open: bool = False
    error: str | None = None
    sink_stats: list[dict] = field(default_factory=list)
    finished_reason: str = "running"
    flushed: bool = False
    pending_s: float = 0.0
    first_block: tuple[int, float] | None = None
    last_block: tuple[int, float] | None = None
    inference_cpu_s: float = 0.0
    """CPU time of the inference thread (engine, post-processing, sinks) from the first audio."""

    @property
    def dropped(self) -> int:
        """Frames' worth of audio lost to ring-buffer overruns."""
        return int(round(self.overrun_samples / self.sample_rate * self.fps))

    def percentile(self, q: float, last: int | None = None) -> float | None:
        """Latency percentile in ms over all (or the ``last`` n) frames."""
        data = self.latencies_ms[-last:] if last else self.latencies_ms
        return float(np.percentile(data, q)) if data else None

    def wall_seconds(self) -> float:
        return (self.ended_wall or time.monotonic()) - self.started_wall

    def cpu_percent(self) -> float:
        """Process CPU time over wall time, % of one core."""
        wall = self.wall_seconds()
        cpu = (self.ended_cpu or time.process_time()) - self.started_cpu
        return 100.0 * cpu / wall if wall > 0 else 0.0

    def inference_cpu_percent(self) -> float:
        """The inference thread's share of :meth:`cpu_percent` (the rest is the audio
        thread, the status display and anything else in the process)."""
        wall = self.wall_seconds()
        return 100.0 * self.inference_cpu_s / wall if wall > 0 else 0.0

    def drift_frames(self) -> int:
        """Frames sent minus frames the processed audio spans on the audio clock.

        A flushed run (input ended) spans all audio; a stopped one lacks the last
        ``pending_s`` (lookahead + resampler delay + audio the engine still buffered for its
        next graph call) that frames were still waiting for.
        """
        if not self.frames:
            return 0
        span = self.audio_seconds - (0.0 if self.flushed else self.pending_s)
        expected = int(math.floor(max(span, 0.0) * self.fps - 1e-9)) + 1
        return self.frames - expected

    def clock_drift_ms(self) -> float | None:
        """Audio clock minus wall clock between the first and last block (real-time
        sources: device clock drift), ms."""
        if self.first_block is None or self.last_block is None:
            return None
        (s0, w0), (s1, w1) = self.first_block, self.last_block
        if w1 - w0 < 1.0:
            return None
        return 1000.0 * ((s1 - s0) / self.sample_rate - (w1 - w0))

    def status_line(self) -> str:
        """The one-line status display."""
        wall = self.wall_seconds()
        fps = self.frames / wall if wall > 0 else 0.0
        lat = self.percentile(50, last=120)
        lat_txt = f"{lat:5.0f} ms" if lat is not None else "   -- ms"
        gate = "talk" if self.gate_open else "quiet"
        return (f"in {self.input_db:6.1f} dBFS {gate:5s} | {fps:5.1f} fps | latency {lat_txt} "
                f"| late {self.late} | dropped {self.dropped} | frames {self.frames}")

    def summary(self) -> dict:
        """Everything worth reporting at exit, JSON-able."""
        p = {f"p{q}_ms": (round(v, 2) if (v := self.percentile(q)) is not None else None)
             for q in (50, 95, 99)}
        return {"frames": self.frames, "audio_seconds": round(self.audio_seconds, 3),
                "wall_seconds": round(self.wall_seconds(), 3), "fps": self.fps,
                "algorithmic_ms": round(self.algorithmic_ms, 2), **p,
                "late": self.late, "dropped": self.dropped, "reconnects": self.reconnects,
                "cpu_percent": round(self.cpu_percent(), 2),
                "cpu_percent_inference": round(self.inference_cpu_percent(), 2),
                "drift_frames": self.drift_frames(),
                "clock_drift_ms": (round(d, 2) if (d := self.clock_drift_ms()) is not None else None),
                "sinks": self.sink_stats, "finished": self.finished_reason, "error": self.error}

    def summary_text(self) -> str:
        """Human summary printed on exit."""
        s = self.summary()
        lat = ("latency p50/p95/p99 " + "/".join(f"{s[k]:.0f}" for k in ("p50_ms", "p95_ms", "p99_ms"))
               + f" ms (algorithmic {s['algorithmic_ms']:.0f} ms)") if s["p50_ms"] is not None \
            else "no frames"
        lines = [f"{s['frames']} frames for {s['audio_seconds']:.2f} s of audio in "
                 f"{s['wall_seconds']:.2f} s; {lat}; late {s['late']}, dropped {s['dropped']}, "
                 f"reconnects {s['reconnects']}, CPU {s['cpu_percent']:.1f}% of a core"]
        for st in s["sinks"]:
            extra = "".join(f", {k.replace('_', ' ')} {v}" for k, v in st.items()
                            if k not in ("sink", "frames"))
            lines.append(f"  {st['sink']}: {st['frames']} frames{extra}")
        return "\n".join(lines)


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


#: Algorithmic latency the live planner never exceeds by choice, ms (lip-sync tolerance).
LATENCY_BUDGET_MS = 100.0
#: Source blocks the planner tries, whole ms, up to this (a 40 ms PortAudio period is routine).
PLAN_MAX_BLOCK_MS = 40
#: Most hops per graph call the planner tries (the graph takes any count; the card's
#: ``frames_per_call`` is only the export's default). A model with less lookahead than
#: 60 ms can then spend the spare budget on batching: 5 hops per call for 50 ms.
PLAN_MAX_FRAMES_PER_CALL = 8
#: Input resampler designs the planner tries, best audio first.
PLAN_RESAMPLERS = ("standard", "low-delay")
#: Relative CPU cost of one wake-up of the inference thread (a graph call with the
#: frames it completes) and of the audio thread (one block), measured on a 2-core VM
#: with bench live: ~1.7 ms and ~0.25 ms of CPU after a sleep. Only their ratio matters.
CALL_COST, BLOCK_COST = 7.0, 1.0


def plan_cost(card, frames_per_call: int, block_ms: float) -> float:
    """Relative live CPU of a plan: wake-ups per second, graph calls weighted by
    :data:`CALL_COST`, audio blocks by :data:`BLOCK_COST`. The inference thread wakes
    when a block brings its pending audio to ``frames_per_call`` hops and then runs
    every whole hop in one call (keeping the part-hop rest), so it never wakes more
    often than blocks arrive; the call rate is counted over 100 blocks."""
    hop = card.hop
    step = hop * card.body_stride
    block = float(block_ms) * card.sample_rate / 1000.0  # model-rate samples per block
    pending, calls, n = 0.0, 0, 100
    for _ in range(n):
        pending += block
        if pending >= int(frames_per_call) * hop - 1e-6:
            calls += 1
            pending -= math.floor(pending / step + 1e-9) * step  # whole body steps run
    blocks_per_s = 1000.0 / float(block_ms)
    return CALL_COST * blocks_per_s * calls / n + BLOCK_COST * blocks_per_s


def latency_budget_ms(card) -> float:
    """The live planner's budget for a model: ``min(100 ms, 2 x lookahead)``."""
    return min(LATENCY_BUDGET_MS, 2.0 * float(card.lookahead_ms))


def _resampler_ms(card, sample_rate: int, resampler: str) -> float:
    if int(sample_rate) == card.sample_rate:
        return 0.0
    from anytalk_rt.runtime.resample import StreamResampler

    return 1000.0 * StreamResampler(int(sample_rate), card.sample_rate, resampler).latency_s


def hop_input_samples(card, sample_rate: int) -> int | None:
    """Input samples per model hop at ``sample_rate`` Hz, or ``None`` when not a whole number
    (22.05 kHz: 220.5 per 10 ms)."""
    n = card.hop * int(sample_rate)
    return n // card.sample_rate if n % card.sample_rate == 0 else None


def blocks_align(card, sample_rate: int, frames_per_call: int, block_ms: float) -> bool:
    """Whether source blocks of ``block_ms`` can end exactly where graph calls become
    possible: a block of ``m`` whole hops of input, ``m`` dividing ``frames_per_call``.
    Put on that grid (:meth:`LivePlan.apply`), a block adds no wait: the sample that
    completes a call's audio is the last one of a block. Then pending audio is always
    whole blocks, so the grid holds even when a late call runs more hops."""
    h = hop_input_samples(card, sample_rate)
    if h is None:
        return False
    b = _block_samples(int(sample_rate), block_ms)  # the source's own rounding
    return b % h == 0 and int(frames_per_call) % (b // h) == 0


def latency_ms_for(card, sample_rate: int, frames_per_call: int, block_ms: float,
                   resampler: str = "standard", sampling: str = "linear", aligned: bool = False) -> float:
    """Algorithmic latency, ms, of a model card with these live settings: lookahead +
    ``(frames_per_call - body_stride)`` hops of batching (a call's first body step is
    complete when its last hop arrives) + one source block (none for blocks on
    the call grid, ``aligned``: see :func:`blocks_align`) + the input resampler's
    look-ahead at ``sample_rate`` + one engine hop with ``linear`` frame sampling (an
    output frame waits for the engine frame after its time; ``hold`` frames do not
    wait, see :class:`FrameResampler`)."""
    return _latency_ms(card, frames_per_call, 0.0 if aligned else block_ms,
                       _resampler_ms(card, sample_rate, resampler), sampling)


def _latency_ms(card, frames_per_call: int, block_ms: float, resampler_ms: float, sampling: str) -> float:
    """:func:`latency_ms_for` with the resampler's delay given (the planner computes it once)."""
    hop_ms = 1000.0 * card.hop / card.sample_rate
    wait_ms = hop_ms if sampling == "linear" else 0.0
    batch_ms = (int(frames_per_call) - card.body_stride) * hop_ms
    return float(card.lookahead_ms) + batch_ms + float(block_ms) + wait_ms + resampler_ms


def source_aligned(engine, source: Source) -> bool:
    """Whether ``source`` delivers blocks on ``engine``'s call grid (see :func:`blocks_align`)."""
    if getattr(source, "block_phase", None) is None or not getattr(source, "block", 0):
        return False
    block_ms = 1000.0 * source.block / source.sample_rate
    return blocks_align(engine.card, source.sample_rate, int(getattr(engine, "frames_per_call", 1)), block_ms)


def algorithmic_latency_ms(engine, source: Source, sampling: str = "linear") -> float:
    """Latency fixed by design, ms, of ``engine`` fed by ``source`` (see :func:`latency_ms_for`)."""
    block_ms = 1000.0 * getattr(source, "block", 0) / source.sample_rate
    return latency_ms_for(engine.card, source.sample_rate, int(getattr(engine, "frames_per_call", 1)),
                          block_ms, getattr(engine, "resampler", "standard"), sampling,
                          aligned=source_aligned(engine, source))


@dataclass(frozen=True)
class LivePlan:
    """Live settings chosen by :func:`plan_live` for a model card and input rate."""

    frames_per_call: int
    """Least hops per graph call (a call runs every whole hop pending by then)."""
    block_ms: float
    """Source block length, ms."""
    resampler: str
    """Input resampler design (``standard`` / ``low-delay``)."""
    algorithmic_ms: float
    """Resulting algorithmic latency, ms."""
    budget_ms: float
    """The budget it was planned for, ms."""
    sampling: str = "linear"
    """Output frame sampling (``linear`` / ``hold``, see :class:`FrameResampler`)."""
    aligned: bool = False
    """Blocks end where graph calls become possible (:func:`blocks_align`): no block wait."""

    @property
    def fits(self) -> bool:
        """Whether the plan meets its budget."""
        return self.algorithmic_ms <= self.budget_ms + 1e-9

    def apply(self, engine, source: Source) -> None:
        """Configure ``engine`` (batching, resampler) and ``source`` (block and, for an
        aligned plan, the grid: blocks end where the ring holds the audio of the first
        graph call plus whole blocks) before starting."""
        engine.configure(frames_per_call=self.frames_per_call, resampler=self.resampler)
        phase = None
        if self.aligned:
            phase = engine.samples_needed(source.sample_rate)  # input of the first call
        source.set_block_ms(self.block_ms, phase=phase)

    def describe(self) -> str:
        """One line for the start-up message."""
        frames = "held" if self.sampling == "hold" else "interpolated"
        grid = " on the call grid" if self.aligned else ""
        return (f"at least {self.frames_per_call} frame(s) per call, {self.block_ms:g} ms blocks{grid}, "
                f"{self.resampler} resampler, {frames} output frames: "
                f"algorithmic latency {self.algorithmic_ms:.1f} ms "
                f"(budget {self.budget_ms:.0f} ms)")


def plan_live(card, sample_rate: int, frames_per_call: int | None = None, block_ms: float | None = None,
              resampler: str | None = None, budget_ms: float | None = None,
              sampling: str | None = None, max_block_ms: float = PLAN_MAX_BLOCK_MS,
              can_align: bool = False) -> LivePlan:
    """Choose live settings for a model card and input rate (see the module docstring).

    Blocks are whole ms up to ``max_block_ms`` (pass the source's
    :attr:`~anytalk_rt.runtime.sources.Source.max_block_ms`: 10 ms for a microphone);
    with ``can_align`` (the source's :attr:`~anytalk_rt.runtime.sources.Source.can_align`)
    blocks that fit the call grid (:func:`blocks_align`) are planned on it and add no wait.
    Given values are kept as they are; the others are chosen to fit ``budget_ms``
    (default :func:`latency_budget_ms`) at the least :func:`plan_cost`, ties going to
    interpolated frames, then the standard resampler. When nothing fits, the
    lowest-latency choice is returned (its :attr:`LivePlan.fits` is False).
    """
    budget = latency_budget_ms(card) if budget_ms is None else float(budget_ms)
    stride = card.body_stride
    if frames_per_call is not None and (int(frames_per_call) < 1 or int(frames_per_call) % stride):
        raise AnyTalkError(f"frames per call must be a positive multiple of {stride} for this model, "
                           f"got {frames_per_call}")
    if sampling is not None:
        _check_sampling(sampling)
    most = max(int(card.frames_per_call), PLAN_MAX_FRAMES_PER_CALL)
    ks = [int(frames_per_call)] if frames_per_call is not None else list(range(stride, most + 1, stride))
    top = max(1, int(min(max_block_ms, PLAN_MAX_BLOCK_MS)))
    blocks = [float(block_ms)] if block_ms is not None else [float(b) for b in range(top, 0, -1)]
    samplings = [sampling] if sampling is not None else list(SAMPLINGS)
    if int(sample_rate) == card.sample_rate:
        res_options = ["standard" if resampler is None else resampler]
    else:
        res_options = [resampler] if resampler is not None else list(PLAN_RESAMPLERS)
    res_ms = {r: _resampler_ms(card, sample_rate, r) for r in res_options}  # one resampler each

    def plan(k: int, b: float, r: str, m: str) -> LivePlan:
        aligned = bool(can_align) and blocks_align(card, sample_rate, k, b)
        return LivePlan(k, b, r, _latency_ms(card, k, 0.0 if aligned else b, res_ms[r], m), budget, m, aligned)

    candidates = [plan(k, b, r, m) for k in ks for m in samplings for b in blocks for r in res_options]
    fitting = [p for p in candidates if p.fits]
    if not fitting:
        return min(candidates, key=lambda p: p.algorithmic_ms)
    # Least CPU, then interpolated frames, then the standard resampler, then lower latency.
    return min(fitting, key=lambda p: (round(plan_cost(card, p.frames_per_call, p.block_ms), 6),
                                       p.sampling != "linear", p.resampler != "standard",
                                       p.algorithmic_ms))


# ---------------------------------------------------------------- pipeline
class LivePipeline:
    """Runs the inference loop on its own thread; see the module docstring."""

    def __init__(self, source: Source, engine, sinks: Sequence[Sink], fps: float = 60.0,
                 post: PostConfig | None = None, reconnect: bool = False,
                 reconnect_timeout: float | None = 30.0, late_margin_ms: float = 50.0,
                 warn: Warn = _stderr_warn,
                 on_frame: Callable[[Frame, float], None] | None = None,
                 sampling: str = "linear"):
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
        self.post = PostProcessor(self.names, post or PostConfig())
        self.meter = LevelMeter(source.sample_rate)
        self.clock = CaptureClock(source.sample_rate)
        self.reconnect = reconnect
        self.reconnect_timeout = reconnect_timeout
        self.warn = warn
        self.on_frame = on_frame
        self.stats = LiveStats(fps=self.fps, algorithmic_ms=algorithmic_latency_ms(engine, source, sampling),
                               late_margin_ms=late_margin_ms, sample_rate=source.sample_rate)
        # The gate may look as far ahead as the model does (that audio is already in).
        self.stats.pending_s = self._pending_s()
        self._gate_ahead = min(0.03, float(getattr(engine.card, "lookahead_ms", 0.0)) / 1000.0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._thread_cpu0: float | None = None  # inference thread CPU time at the first audio

    def _pending_s(self) -> float:
        """Audio at the end of the input that frames wait for (lookahead + resampler)."""
        card = self.engine.card
        pend = float(getattr(card, "lookahead_ms", 0.0)) / 1000.0
        return pend + _resampler_ms(card, self.source.sample_rate,
                                    getattr(self.engine, "resampler", "standard")) / 1000.0

    # -- frames
    def _emit(self, result, end: float | None = None) -> None:
        times, weights = _engine_frames(result)
        if len(times) == 0:
            return
        if self._cols is not None:  # ARKit model in another column order
            weights = weights[:, np.maximum(self._cols, 0)]
            weights[:, self._missing] = 0.0
        stats, sinks, post, meter = self.stats, self.sinks, self.post, self.meter
        late_ms = stats.algorithmic_ms + stats.late_margin_ms
        for j, t, w, pose_t in self.resampler.feed(times, weights, end):
            w = post.process(t, w, meter.level(t - 0.01, t + self._gate_ahead))
            frame = Frame(j, t, w, pose_t)
            for sink in sinks:
                sink.send(frame)
            sent = time.monotonic()
            stats.frames += 1
            captured = self.clock.wall_of(pose_t)  # from the sample whose pose is shown
            if captured is not None:
                lat = 1000.0 * (sent - captured)
                stats.latencies_ms.append(lat)
                if lat > late_ms:
                    stats.late += 1
            if self.on_frame is not None:
                self.on_frame(frame, sent)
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
        needed = getattr(self.engine, "samples_needed", None)
        while not self._stop.is_set():
            ring = src.ring
            # Sleep until the engine's next graph call can run (one wake-up per call).
            if not src.finished:
                want = needed(sr) if needed is not None else 1
                if ring.available < want and not ring.wait(0.1, want):
                    if self._stop.is_set():
                        break
                    if not src.finished:
                        try:  # no (or not enough) audio for 100 ms: is the input alive?
                            src.check()
                        except DeviceLost as exc:
                            if not self._handle_loss(exc):
                                break
                        continue
            blk = ring.read(reuse=True)  # everything below copies what it keeps
            if blk is None:
                if src.finished and ring.available == 0:
                    self._emit(self.engine.flush(), end=self.stats.audio_seconds)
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
            self.meter.push(mono)
            self.stats.input_db = self.meter.latest
            self.stats.audio_seconds = blk.end / sr
            self.stats.overrun_samples = ring.overrun_samples
            self._emit(self.engine.push(mono, sr))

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
                    sampling: str = "linear") -> dict:
    """Run ``source`` through the pipeline into a loopback Live Link receiver.

    Returns the run summary plus ``p50_ms``/``p95_ms``/``p99_ms`` of capture-to-arrival
    latency measured at the receiving socket, ``send_p50_ms``... of capture-to-send,
    ``algorithmic_ms``, ``cpu_percent`` (this process, % of one core: the receiver runs
    in a child process, as a receiving app would, and its own CPU is
    ``cpu_percent_probe``) and ``drift_frames``.
    """
    from anytalk_rt.runtime.sinks import LiveLinkSink

    probe = LatencyProbe()
    try:
        sink = LiveLinkSink("127.0.0.1", probe.port, fps=fps, subject="latency-probe")
        pipe = LivePipeline(source, engine, [sink, *extra_sinks], fps=fps, post=post,
                            on_frame=probe.on_frame, sampling=sampling)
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
    out["input_latency_ms"] = round(1000.0 * float(getattr(source, "input_latency_s", 0.0)), 2)
    return out
