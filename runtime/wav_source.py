"""An audio file played into a source's ring in real time: :class:`WavSource` (see
:mod:`anytalk_rt.runtime.sources` for the common source interface).
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from anytalk_rt.errors import AudioError
from anytalk_rt.runtime.ringbuffer import RingBuffer
from anytalk_rt.runtime.sources import BLOCK_MS, RING_SECONDS, Source, block_samples


def read_audio_file(path: str | Path) -> tuple[np.ndarray, int]:
    """Read any supported audio file as float32 (n, channels) and its rate
    (:func:`anytalk_rt.runtime.audio_io.read_audio`: clear errors for bad files)."""
    from anytalk_rt.runtime.audio_io import read_audio

    return read_audio(path)


class WavSource(Source):
    """An audio file played into the ring in real time (``speed`` x real time).

    Blocks are released on an absolute schedule (start + samples / rate) so the pace
    does not drift; they end on the block grid (:attr:`Source.block_phase`), so the
    first one may be shorter, and so may the one that ends at a loop's wrap. ``loop``
    restarts the file without a gap; audio time keeps counting. ``speed=0`` releases as
    fast as the consumer reads (no overruns) — for simulations and benchmarks.
    ``clock`` / ``sleep`` (default :func:`time.monotonic` / :func:`time.sleep`) pace the
    blocks and stamp their arrival; tests inject a simulated clock to check the schedule.
    """

    can_align = True

    def __init__(self, path: str | Path, loop: bool = False, speed: float = 1.0,
                 block_ms: float = BLOCK_MS, ring_seconds: float = RING_SECONDS,
                 max_seconds: float | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.path = Path(path)
        self.data, self.sample_rate = read_audio_file(self.path)
        self.data = np.ascontiguousarray(self.data, dtype=np.float32)
        self.channels = self.data.shape[1]
        self._raw = memoryview(self.data).cast("B")  # blocks are byte slices of this
        self.name = f"file {self.path.name}"
        self.loop = bool(loop)
        if speed < 0:
            raise AudioError(f"speed must be >= 0, got {speed}")
        self.speed = float(speed)
        self.block = block_samples(self.sample_rate, block_ms)
        self.max_samples = None if max_seconds is None else int(max_seconds * self.sample_rate)
        self.ring = RingBuffer(int(self.sample_rate * ring_seconds), self.channels)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._done = False
        self.started_at = 0.0
        self._clock, self._sleep = clock, sleep

    def _run(self) -> None:
        n_total = self.data.shape[0]
        fb = 4 * self.channels  # bytes per frame of self._raw
        pos = 0  # position in the file
        sent = 0  # samples delivered (audio clock)
        clock, sleep = self._clock, self._sleep
        t0 = clock()
        self.started_at = t0
        while not self._stop.is_set():
            if pos >= n_total:
                if not self.loop:
                    break
                pos = 0
            n = min(self._samples_to_grid(sent), n_total - pos)
            if self.max_samples is not None:
                n = min(n, self.max_samples - sent)
                if n <= 0:
                    break
            if self.speed > 0:
                # time.sleep, not Event.wait: a bare nanosleep per block, no Condition
                # and lock allocated each time; stop() is noticed within 50 ms.
                due = t0 + (sent + n) / self.sample_rate / self.speed
                while (delay := due - clock()) > 0 and not self._stop.is_set():
                    sleep(min(delay, 0.05))
                if self._stop.is_set():
                    break
            else:  # as fast as possible, but never overrun the reader (blocking wait)
                while not self.ring.wait_space(n, 0.1) and not self._stop.is_set():
                    pass
            self.ring.write_frames(self._raw[pos * fb:(pos + n) * fb], clock())
            pos += n
            sent += n
        self._done = not self._stop.is_set()  # end of input, not a stop request
        self.ring.wake()

    def start(self) -> None:
        """Start the pacing thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="wav-source", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the pacing thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    @property
    def finished(self) -> bool:
        """True when the (non-looping) file has been delivered completely."""
        return self._done
