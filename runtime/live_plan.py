"""The live latency plan: source block, hops per graph call, output frame sampling and
input resampler, chosen from the model card (:func:`plan_live`).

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
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.runtime.frame_clock import SAMPLINGS, check_sampling
from anytalk_rt.runtime.sources import Source, block_samples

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


def resampler_delay_ms(card, sample_rate: int, resampler: str) -> float:
    """Look-ahead of the input resampler from ``sample_rate`` to the card's rate, ms (0 if none)."""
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
    b = block_samples(int(sample_rate), block_ms)  # the source's own rounding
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
                       resampler_delay_ms(card, sample_rate, resampler), sampling)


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
        check_sampling(sampling)
    most = max(int(card.frames_per_call), PLAN_MAX_FRAMES_PER_CALL)
    ks = [int(frames_per_call)] if frames_per_call is not None else list(range(stride, most + 1, stride))
    top = max(1, int(min(max_block_ms, PLAN_MAX_BLOCK_MS)))
    blocks = [float(block_ms)] if block_ms is not None else [float(b) for b in range(top, 0, -1)]
    samplings = [sampling] if sampling is not None else list(SAMPLINGS)
    if int(sample_rate) == card.sample_rate:
        res_options = ["standard" if resampler is None else resampler]
    else:
        res_options = [resampler] if resampler is not None else list(PLAN_RESAMPLERS)
    res_ms = {r: resampler_delay_ms(card, sample_rate, r) for r in res_options}  # one resampler each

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
