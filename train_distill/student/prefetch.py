"""Training batches made ahead in child processes, on the cores the trainer leaves idle.

Batch ``s`` of a run is a pure function of the step (its random stream is ``(seed, s)``),
so a child can make batches ``s + 1, s + 2 ...`` while the parent trains on batch ``s``
and the run stays bit-identical to one that makes each batch in-process. Cropping and
augmentation (numpy, reverb, resampling) were ~27% of a step on one thread.

Children are forked, so they share the clips in memory with the parent (copy-on-write)
and start in milliseconds. They only run numpy; torch stays in the parent. Each one
sends its batches down its own pipe, one ahead of the parent (it makes the next batch,
then waits in ``send`` until the parent takes it); it ends when the parent closes the
prefetcher or dies (its pipe breaks). A child that dies mid-batch is reported at once:
the parent holds no write end of the pipe, so its read ends in EOF instead of waiting.
"""
from __future__ import annotations

import multiprocessing as mp
from typing import Any, Callable

#: How often (s) the parent, waiting for a batch, looks whether its child is still alive.
POLL_S = 1.0


class BatchWorkerError(RuntimeError):
    """A child failed to make a batch, or died before handing it over."""


def prefetch_supported() -> bool:
    """Whether child processes can be forked here (Linux, macOS; not Windows)."""
    return "fork" in mp.get_all_start_methods()


def _child(make: Callable[[int], Any], first: int, stride: int, conn: Any) -> None:
    step = first
    try:
        while True:
            try:
                item = ("ok", step, make(step))
            except Exception as exc:  # reported in the parent, with what went wrong
                conn.send(("error", step, f"{type(exc).__name__}: {exc}"))
                return
            conn.send(item)
            step += stride
    except (BrokenPipeError, ConnectionResetError, EOFError):
        return  # the parent closed the prefetcher or is gone
    finally:
        conn.close()


class BatchPrefetcher:
    """``get(s)`` returns ``make(s)`` for consecutive steps from ``start``, made ahead by
    ``workers`` forked children (child ``i`` makes the steps ``start + i + k * workers``).

    ``make`` must depend on the step alone (not on state the parent changes later).
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, make: Callable[[int], Any], start: int, workers: int = 1):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        ctx = mp.get_context("fork")
        self._start, self._workers, self._next = int(start), int(workers), int(start)
        self._conns, self._procs = [], []
        for i in range(workers):
            recv, send = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_child, name=f"anytalk-batches-{i}", daemon=True,
                            args=(make, self._start + i, workers, send))
            p.start()
            send.close()  # only the child writes: its death ends the parent's reads (EOF)
            self._conns.append(recv)
            self._procs.append(p)

    def get(self, step: int) -> Any:
        """The batch of ``step`` (the next consecutive one); a child's error or death is
        raised as :class:`BatchWorkerError`."""
        if step != self._next:
            raise ValueError(f"batches are made in order: expected step {self._next}, got {step}")
        i = (step - self._start) % self._workers
        conn, proc = self._conns[i], self._procs[i]
        try:
            while not conn.poll(POLL_S):
                if not proc.is_alive():
                    raise EOFError
            kind, got, payload = conn.recv()
        except (EOFError, OSError):
            proc.join(timeout=1.0)
            raise BatchWorkerError(f"batch worker {i} died (exit code {proc.exitcode}) before step {step}") from None
        if kind == "error":
            raise BatchWorkerError(f"making batch {got} failed: {payload}")
        if got != step:  # cannot happen with one pipe per child; a guard for the order
            raise BatchWorkerError(f"batch worker {i} returned step {got} for step {step}")
        self._next += 1
        return payload

    def close(self) -> None:
        """Stop the children and wait for them (idempotent). A child holds nothing worth
        keeping (a batch it may be making or sending), so it is terminated."""
        for p in self._procs:
            if p.is_alive():
                p.terminate()
        for p in self._procs:
            p.join(timeout=5.0)
        for c in self._conns:
            c.close()
        self._procs, self._conns = [], []

    def __enter__(self) -> "BatchPrefetcher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
