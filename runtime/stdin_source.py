"""Raw interleaved PCM from a byte stream (default: stdin): :class:`StdinSource` (see
:mod:`anytalk_rt.runtime.sources` for the common source interface).
"""
from __future__ import annotations

import sys
import threading
from typing import BinaryIO

import numpy as np

from anytalk_rt.errors import AudioError
from anytalk_rt.runtime.ringbuffer import RingBuffer
from anytalk_rt.runtime.sources import BLOCK_MS, RING_SECONDS, Source, block_samples

_PCM_FORMATS = {"s16le": ("<i2", 32768.0), "s32le": ("<i4", 2147483648.0), "f32le": ("<f4", 1.0)}


class StdinSource(Source):
    """Raw interleaved PCM from a byte stream (default: stdin), e.g. piped from TTS.

    Not paced: the producer sets the pace. When the ring is full the reader waits
    instead of dropping audio, so piping faster than real time is lossless.
    """

    def __init__(self, sample_rate: int, channels: int = 1, fmt: str = "s16le",
                 stream: BinaryIO | None = None, block_ms: float = BLOCK_MS,
                 ring_seconds: float = RING_SECONDS):
        if sample_rate <= 0:
            raise AudioError(f"--stdin-rate must be a positive sample rate, got {sample_rate}")
        if fmt not in _PCM_FORMATS:
            raise AudioError(f"--stdin-format {fmt!r} is not one of {', '.join(_PCM_FORMATS)}")
        if channels <= 0:
            raise AudioError(f"--stdin-channels must be >= 1, got {channels}")
        self.sample_rate = int(sample_rate)
        self.channels = int(channels)
        self.dtype, self.scale = _PCM_FORMATS[fmt]
        self.frame_bytes = np.dtype(self.dtype).itemsize * self.channels
        self.stream = stream if stream is not None else sys.stdin.buffer
        self.name = "stdin"
        self.block = block_samples(self.sample_rate, block_ms)
        self.ring = RingBuffer(int(self.sample_rate * ring_seconds), self.channels)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._done = False
        self.error: Exception | None = None

    def _run(self) -> None:
        pending = b""
        want = self.block * self.frame_bytes
        read = getattr(self.stream, "read1", self.stream.read)
        try:
            while not self._stop.is_set():
                chunk = read(want)
                if not chunk:
                    break
                pending += chunk
                usable = len(pending) - len(pending) % self.frame_bytes
                if usable == 0:
                    continue
                raw, pending = pending[:usable], pending[usable:]
                x = np.frombuffer(raw, dtype=self.dtype).reshape(-1, self.channels)
                x = x.astype(np.float32) / self.scale
                while not self.ring.wait_space(len(x), 0.1) and not self._stop.is_set():
                    pass
                self.ring.write(x)
        except (OSError, ValueError) as exc:
            self.error = exc
        self._done = True
        self.ring.wake()

    def start(self) -> None:
        """Start the reader thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="stdin-source", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Ask the reader to stop (a blocked read ends when the pipe closes)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=0.2)

    @property
    def finished(self) -> bool:
        """True once stdin reached end of file."""
        return self._done
