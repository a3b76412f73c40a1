"""Live audio sources: the common interface and base class.

The sources: :class:`~anytalk_rt.runtime.mic_source.MicSource` (microphone, PortAudio via
sounddevice), :class:`~anytalk_rt.runtime.wav_source.WavSource` (an audio file paced in
real time) and :class:`~anytalk_rt.runtime.stdin_source.StdinSource` (raw PCM on stdin).

Every source fills a :class:`~anytalk_rt.runtime.ringbuffer.RingBuffer` from its own
thread (the PortAudio callback for the microphone) and does nothing else there: mono
mixdown, resampling and inference happen on the consumer's thread. Audio time is the
count of samples delivered, so frames are stamped with the audio clock, not the wall
clock.

Common interface (duck-typed, see :class:`Source`): ``sample_rate``, ``channels``,
``ring``, ``block`` (samples per delivered block), ``set_block_ms()`` (before
``start()``), ``start()``, ``stop()``, ``finished`` (no more audio will come: end of file
or stdin closed; the source then wakes the ring's reader), ``check()`` (raises
:class:`DeviceLost` if the input went away) and ``reconnect()``.

Block length: 10 ms by default; the live planner (:func:`anytalk_rt.runtime.live_plan.plan_live`)
shortens it to 5 ms when a low-latency model's budget needs it (a sample waits at most
one block before the consumer can see it).
"""
from __future__ import annotations

from anytalk_rt.errors import AudioError
from anytalk_rt.runtime.ringbuffer import RingBuffer

#: Audio the ring can hold before the oldest is overwritten (and counted as overrun).
RING_SECONDS = 4.0
#: Default audio block, ms.
BLOCK_MS = 10.0


def block_samples(sample_rate: int, block_ms: float) -> int:
    """Samples per block of ``block_ms`` ms (at least 1); bad values -> :class:`AudioError`."""
    if not (block_ms > 0 and block_ms <= 1000):
        raise AudioError(f"block length must be in (0, 1000] ms, got {block_ms}")
    return max(1, int(round(sample_rate * block_ms / 1000.0)))


class DeviceLost(AudioError):
    """The input device stopped delivering audio (unplugged, server gone)."""


class Source:
    """Base class: a started source writes float32 audio into :attr:`ring`."""

    name = "source"
    sample_rate: int
    channels: int
    ring: RingBuffer
    #: Latency the device reports between capture and delivery (s), 0 if unknown.
    input_latency_s: float = 0.0
    #: Whether :meth:`reconnect` can bring the source back after :class:`DeviceLost`.
    can_reconnect = False

    #: Samples per block delivered into the ring.
    block: int = 0
    #: With a phase, every block ends where the ring's total sample count is
    #: ``block_phase`` modulo :attr:`block` (the live planner puts block ends where graph
    #: calls become possible, so a block adds no wait); ``None`` = blocks from the start.
    block_phase: int | None = None
    #: Whether the source can deliver its blocks on such a grid (a file pacer and a
    #: PortAudio stream can; a pipe delivers what the producer wrote).
    can_align = False
    #: Longest block the live planner may choose for this source, ms. Files and pipes
    #: are cut as we like (a long block is one wake-up of the live loop per block);
    #: :class:`~anytalk_rt.runtime.mic_source.MicSource` lowers it.
    max_block_ms: float = 40.0

    def set_block_ms(self, block_ms: float, phase: int | None = None) -> None:
        """Deliver blocks of ``block_ms`` ms (call before :meth:`start`), ending where
        the ring's total is ``phase`` modulo the block when a phase is given."""
        self.block = block_samples(self.sample_rate, block_ms)
        if phase is not None and not self.can_align:
            raise AudioError(f"{self.name} cannot deliver blocks on a fixed grid")
        self.block_phase = None if phase is None else int(phase) % self.block

    def _samples_to_grid(self, total: int) -> int:
        """Samples from ring total ``total`` to the next block end of the grid (1..block)."""
        return self.block - (total - (self.block_phase or 0)) % self.block

    def start(self) -> None:
        """Begin delivering audio."""
        raise NotImplementedError

    def stop(self) -> None:
        """Stop delivering audio and release the device/thread (idempotent)."""

    @property
    def finished(self) -> bool:
        """True once no more audio will ever arrive (end of file, stdin closed)."""
        return False

    def check(self) -> None:
        """Raise :class:`DeviceLost` (or another :class:`AudioError`) if the input failed."""

    def reconnect(self) -> None:
        """Try to reopen the input after :class:`DeviceLost`; raises on failure."""
        raise DeviceLost(f"{self.name} cannot be reopened")

    def __enter__(self) -> "Source":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

