"""Where the live inference thread spends its CPU: a per-part breakdown for ``bench live``.

Each wake-up of the inference loop is one burst of work: read the ring (``capture``),
resample to the model's rate (``resample``), the graph call (``inference``), then per
output frame the frame resampler, level gate and post-processing (``post``), the sinks
(``sinks``) and the bookkeeping (latency stamps, counters, the ``on_frame`` hook:
``other``). A burst's CPU time is read from the thread's CPU clock at its start and end
(``time.thread_time_ns``: a system call, ~3 µs on a VM, so only twice per burst) and
split between its parts in proportion to their wall time (``perf_counter_ns``, ~0.2 µs):
on a loaded machine a part's wall time also holds time the thread was preempted, which a
CPU clock read per part would not, but those reads would cost more than the parts.
What the thread spends outside the bursts (waiting on the ring, wake-ups that found too
little audio, the end-of-input flush) is ``wakeups`` = the thread's CPU minus the parts.
"""
from __future__ import annotations

import time

#: Parts of a burst, in the order :meth:`PartTimer.mark` is called with their index.
PARTS = ("capture", "resample", "inference", "post", "sinks", "other")
CAPTURE, RESAMPLE, INFERENCE, POST, SINKS, OTHER = range(len(PARTS))


class PartTimer:
    """Accumulates the inference thread's CPU time per part (see the module docstring)."""

    def __init__(self) -> None:
        self.cpu_ns = [0] * len(PARTS)  #: CPU time per part, ns
        self.bursts = 0  #: wake-ups that found audio to process
        self.idle = 0  #: wake-ups that found too little audio (ring wait timed out or woke early)
        self._wall = [0] * len(PARTS)
        self._cpu0 = 0
        self._t = 0

    def begin(self) -> None:
        """Start a burst (the loop just woke up with audio to read)."""
        self._cpu0 = time.thread_time_ns()
        self._t = time.perf_counter_ns()

    def mark(self, part: int) -> None:
        """Charge the wall time since the last mark (or :meth:`begin`) to ``part``."""
        t = time.perf_counter_ns()
        self._wall[part] += t - self._t
        self._t = t

    def end(self) -> None:
        """End the burst: split its CPU time between the parts marked in it."""
        cpu = time.thread_time_ns() - self._cpu0
        wall = self._wall
        total = sum(wall)
        if total > 0:
            for k, w in enumerate(wall):
                if w:
                    self.cpu_ns[k] += cpu * w // total
                    wall[k] = 0
        self.bursts += 1

    def percent(self, thread_cpu_s: float, wall_s: float) -> dict[str, float]:
        """% of one core per part over ``wall_s`` seconds, plus ``wakeups`` (the rest of
        ``thread_cpu_s``, the thread's CPU time over the same span)."""
        if wall_s <= 0:
            return {}
        out = {name: round(100.0 * ns / 1e9 / wall_s, 3) for name, ns in zip(PARTS, self.cpu_ns)}
        rest = thread_cpu_s - sum(self.cpu_ns) / 1e9
        out["wakeups"] = round(max(0.0, 100.0 * rest / wall_s), 3)
        return out
