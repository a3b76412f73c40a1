"""Single-producer / single-consumer audio ring buffer.

The producer is an audio callback (PortAudio thread) or a file/stdin reader thread;
it must never block or allocate much, so :meth:`RingBuffer.write_frames` only copies
bytes into a preallocated array and advances a counter. The consumer (the inference
thread) reads whatever is available. The two sides never write the same attribute: the
writer owns ``_written`` and the block stamps, the reader owns ``_read`` — under the GIL
that is enough for a lock-free SPSC queue of Python ints.

When the consumer falls behind by more than ``capacity`` samples the oldest audio is
overwritten; the reader notices, skips ahead and counts the lost samples in
:attr:`RingBuffer.overrun_samples` (they are reported, never silently dropped).

Waking: each side blocks on a bare lock used as a binary semaphore ("locked" = nothing
new), released by the other side after it wrote / read. That is a single C-level
futex wait, much cheaper per 10 ms block than :class:`threading.Event` (a Python
``Condition`` that allocates a lock per wait), and nobody polls. The reader may ask to
be woken only once ``n`` samples are waiting (:meth:`RingBuffer.wait` with
``min_samples``): the writer then skips the wake-up for blocks that do not reach that
mark, so a consumer that needs two blocks per unit of work wakes once per unit, not
once per block (the wake-up of a sleeping thread is a large part of the live cost).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Block:
    """Audio read from the ring: ``samples`` (n, channels) float32 starting at
    absolute sample index ``start``; ``wall_end`` is the monotonic time at which the
    block's last sample entered the buffer (for latency measurement)."""

    samples: np.ndarray
    start: int
    wall_end: float

    @property
    def end(self) -> int:
        """Absolute index one past the last sample."""
        return self.start + len(self.samples)


class RingBuffer:
    """Fixed-capacity float32 ring of ``channels`` interleaved audio channels."""

    def __init__(self, capacity: int, channels: int = 1, stamp_slots: int = 4096):
        if capacity <= 0 or channels <= 0:
            raise ValueError("capacity and channels must be positive")
        self.capacity = int(capacity)
        self.channels = int(channels)
        self._data = np.zeros((self.capacity, self.channels), dtype=np.float32)
        self._bytes = memoryview(self._data).cast("B")  # the same memory, for byte copies
        self._bytes_len = len(self._bytes)
        self._frame_bytes = 4 * self.channels
        self._out = np.empty((0, self.channels), dtype=np.float32)  # reader-owned, see read()
        self._written = 0  # writer-owned: total samples ever written
        self._read = 0  # reader-owned: total samples consumed or skipped
        # Writer-owned ring of (end index, monotonic time) stamps, one per write (Python
        # lists: item access is several times cheaper than numpy scalars).
        self._stamp_end = [0] * int(stamp_slots)
        self._stamp_wall = [0.0] * int(stamp_slots)
        self._stamps = 0
        self._wake_at = 0  # reader-owned: wake the reader once _written reaches this
        self.overrun_samples = 0  # reader-owned
        self._data_ready = threading.Lock()  # released by the writer: new samples
        self._data_ready.acquire()
        self._space_ready = threading.Lock()  # released by the reader: room freed
        self._space_ready.acquire()

    @staticmethod
    def _signal(lock: threading.Lock) -> None:
        try:
            lock.release()
        except RuntimeError:  # already signalled and not consumed yet
            pass

    # ---- producer side -------------------------------------------------
    def write(self, block: np.ndarray, wall: float | None = None) -> None:
        """Copy ``block`` ((n,) or (n, channels), any real dtype) in; never blocks.
        ``wall`` is the monotonic time the block's last sample arrived (default: now).
        A mono block written to a multichannel ring goes to every channel."""
        a = np.asarray(block, dtype=np.float32)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[1] not in (1, self.channels):
            raise ValueError(f"expected (n, {self.channels}) samples, got shape {a.shape}")
        if a.shape[1] != self.channels:
            a = np.repeat(a, self.channels, axis=1)
        self.write_frames(np.ascontiguousarray(a), wall)

    def write_frames(self, buf, wall: float | None = None) -> None:
        """Copy interleaved float32 frames from any C-contiguous buffer (a cffi buffer
        from a PortAudio callback, a memoryview of a file's samples, a float32 array);
        never blocks. The copy is a plain byte copy between memoryviews: no numpy call,
        because on a thread that just woke up the first numpy call costs tens of µs."""
        if wall is None:
            wall = time.monotonic()
        mv = memoryview(buf)
        if mv.format != "B" or mv.ndim != 1:
            mv = mv.cast("B")
        fb = self._frame_bytes
        n, partial = divmod(mv.nbytes, fb)
        if partial:
            raise ValueError(f"{mv.nbytes} bytes is not a whole number of {self.channels}-channel "
                             "float32 frames")
        if n == 0:
            return
        skipped = 0
        if n > self.capacity:  # keep only what fits; the reader will count the rest as overrun
            skipped = n - self.capacity
            mv = mv[skipped * fb:]
        start = ((self._written + skipped) % self.capacity) * fb
        m = len(mv)
        first = min(m, self._bytes_len - start)
        self._bytes[start:start + first] = mv[:first]
        if first < m:
            self._bytes[: m - first] = mv[first:]
        k = self._stamps % len(self._stamp_end)
        self._stamp_end[k] = self._written + n
        self._stamp_wall[k] = float(wall)
        self._stamps += 1
        self._written += n  # publish last: the reader only looks below this index
        if self._written >= self._wake_at:
            self._signal(self._data_ready)

    def wake(self) -> None:
        """Wake a waiting reader now (end of input, stop request), whatever it waits for."""
        self._signal(self._data_ready)

    @property
    def free(self) -> int:
        """Samples the writer can add before it would overwrite unread audio."""
        return self.capacity - (self._written - self._read)

    def wait_space(self, n: int, timeout: float) -> bool:
        """Writer side: block until at least ``n`` samples are free (or ``timeout``)."""
        if self.free >= n:
            return True
        end = time.monotonic() + timeout
        while self.free < n:
            left = end - time.monotonic()
            if left <= 0 or not self._space_ready.acquire(timeout=left):
                return self.free >= n
        return True

    # ---- consumer side -------------------------------------------------
    @property
    def available(self) -> int:
        """Samples waiting to be read (capped at capacity)."""
        return min(self._written - self._read, self.capacity)

    @property
    def total_written(self) -> int:
        """Samples ever written (the producer's clock in samples)."""
        return self._written

    def wait(self, timeout: float, min_samples: int = 1) -> bool:
        """Block until ``min_samples`` are waiting (True), or until ``timeout`` seconds
        passed or :meth:`wake` was called (False; rarely also early after a write that
        was signalled before this call: callers loop and re-check their conditions).

        Writes that leave fewer than ``min_samples`` waiting do not wake the reader."""
        want = self._read + min(self.capacity, max(1, int(min_samples)))
        # Publish the mark before looking: a write after this line sees it and signals,
        # a write before it is seen by the check below.
        self._wake_at = want
        if self._written >= want:
            return True
        self._data_ready.acquire(timeout=max(0.0, timeout))
        return self._written >= want

    def read(self, max_samples: int | None = None, reuse: bool = False) -> Block | None:
        """Take up to ``max_samples`` (default: all) available samples, or ``None``.

        ``reuse``: the samples go into one buffer kept by the ring (no allocation per
        read), so the block is only valid until the next ``reuse`` read: for a consumer
        that copies what it keeps, such as the live loop."""
        # Consume the wake-up first, and stop writes from signalling until the next
        # wait() says how much it needs: a following wait() neither misses a write nor
        # wakes for data already taken.
        self._wake_at = 1 << 62
        self._data_ready.acquire(blocking=False)
        written = self._written
        if written - self._read > self.capacity:  # overwritten before we got to it
            lost = written - self._read - self.capacity
            self.overrun_samples += lost
            self._read += lost
        n = written - self._read
        if n <= 0:
            return None
        if max_samples is not None:
            n = min(n, int(max_samples))
        start = self._read % self.capacity
        first = min(n, self.capacity - start)
        if reuse:
            if len(self._out) < n:
                self._out = np.empty((max(n, 2 * len(self._out)), self.channels), dtype=np.float32)
            out = self._out[:n]
        else:
            out = np.empty((n, self.channels), dtype=np.float32)
        out[:first] = self._data[start:start + first]
        if first < n:
            out[first:] = self._data[: n - first]
        # The writer may have lapped us while copying: re-check and drop what was torn.
        torn = self._written - self.capacity - self._read
        if torn > 0:
            torn = min(torn, n)
            out = out[torn:]
            self.overrun_samples += torn
            self._read += torn
            n -= torn
            if n <= 0:
                return None
        begin = self._read
        self._read += n
        if self._space_ready.locked():  # a writer may wait for room (wait_space)
            # Only this reader releases it, so a locked lock cannot be released under us;
            # releasing an unlocked one would raise (and an exception per 30 ms read costs
            # several µs on a thread that just woke up).
            self._signal(self._space_ready)
        return Block(out, begin, self._wall_of(begin + n))

    def _wall_of(self, end_index: int) -> float:
        """Monotonic arrival time of the sample just before ``end_index``.

        Finds the first write whose end covers the index; samples of one write arrive
        together, so this is that write's stamp."""
        count = min(self._stamps, len(self._stamp_end))
        if count == 0:
            return time.monotonic()
        ends = self._stamp_end
        walls = self._stamp_wall
        newest = self._stamps - 1
        best = walls[newest % len(ends)]
        # Walk back from the newest stamp (reads are usually near the head).
        for back in range(count):
            k = (newest - back) % len(ends)
            if ends[k] >= end_index:
                best = walls[k]
            else:
                break
        return float(best)
