"""Training batches made ahead in child processes, on the cores the trainer leaves idle.

Batch ``s`` of a run is a pure function of the step (its random stream is ``(seed, s)``),
so a child can make batches ``s + 1, s + 2 ...`` while the parent trains on batch ``s``
and the run stays bit-identical to one that makes each batch in-process. Cropping and
augmentation (numpy, reverb, resampling) were ~27% of a step on one thread.

Children are forked, so they share the clips in memory with the parent (copy-on-write)
and start in milliseconds. They only run numpy; torch stays in the parent. Each one
exits when the parent closes its queue, dies, or asks it to stop.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from typing import Any, Callable

#: Batches each child may have made ahead (each holds a few tens of MB).
DEPTH = 2
#: How often (s) an idle child looks whether its parent is still there.
PARENT_POLL_S = 1.0


def prefetch_supported() -> bool:
    """Whether child processes can be forked here (Linux, macOS; not Windows)."""
    return "fork" in mp.get_all_start_methods()


def _child(make: Callable[[int], Any], first: int, stride: int, out: Any, stop: Any, parent: int) -> None:
    step = first
    while not stop.is_set():
        try:
            item = ("ok", step, make(step))
        except BaseException as exc:  # report in the parent, with what went wrong
            item = ("error", step, f"{type(exc).__name__}: {exc}")
        while not stop.is_set():
            if os.getppid() != parent:
                out.cancel_join_thread()
                return  # orphaned: the trainer is gone
            try:
                out.put(item, timeout=PARENT_POLL_S)
                break
            except queue.Full:
                continue
        if item[0] == "error":
            out.close()
            out.join_thread()  # the report must reach the parent before this process ends
            return
        step += stride
    out.cancel_join_thread()  # stopped: do not wait for the parent to read what is left


class BatchPrefetcher:
    """``get(s)`` returns ``make(s)`` for consecutive steps from ``start``, made ahead by
    ``workers`` forked children (child ``i`` makes the steps ``start + i + k * workers``).

    ``make`` must depend on the step alone (not on state the parent changes later).
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, make: Callable[[int], Any], start: int, workers: int = 1, depth: int = DEPTH):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        ctx = mp.get_context("fork")
        self._start, self._workers, self._next = int(start), int(workers), int(start)
        self._stop = ctx.Event()
        self._queues = [ctx.Queue(maxsize=depth) for _ in range(workers)]
        self._procs = [ctx.Process(target=_child, name=f"anytalk-batches-{i}", daemon=True,
                                   args=(make, self._start + i, workers, q, self._stop, os.getpid()))
                       for i, q in enumerate(self._queues)]
        for p in self._procs:
            p.start()

    def get(self, step: int) -> Any:
        """The batch of ``step`` (the next consecutive one); re-raises a child's error as RuntimeError."""
        if step != self._next:
            raise ValueError(f"batches are made in order: expected step {self._next}, got {step}")
        i = (step - self._start) % self._workers
        while True:
            try:
                kind, got, payload = self._queues[i].get(timeout=PARENT_POLL_S)
                break
            except queue.Empty:
                if not self._procs[i].is_alive():
                    raise RuntimeError(f"batch worker {i} died (exit code {self._procs[i].exitcode}) "
                                       f"before step {step}") from None
        if kind == "error":
            raise RuntimeError(f"making batch {got} failed: {payload}")
        if got != step:  # cannot happen with one queue per child; a guard for the order
            raise RuntimeError(f"batch worker {i} returned step {got} for step {step}")
        self._next += 1
        return payload

    def close(self) -> None:
        """Stop the children and wait for them (idempotent)."""
        self._stop.set()
        for p, q in zip(self._procs, self._queues):
            deadline = time.monotonic() + 5.0
            while p.is_alive() and time.monotonic() < deadline:
                try:  # drain, so a child blocked in put() sees the stop flag
                    q.get(timeout=0.05)
                except (queue.Empty, OSError, ValueError, EOFError):
                    pass
            if p.is_alive():
                p.terminate()
            p.join(timeout=5.0)
        for q in self._queues:
            q.close()
        self._procs, self._queues = [], []

    def __enter__(self) -> "BatchPrefetcher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
