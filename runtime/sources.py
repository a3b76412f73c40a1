"""Live audio sources: microphone (PortAudio via sounddevice), WAV file paced in real
time, and raw PCM on stdin.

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

import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from anytalk_rt.errors import AudioError, MissingDependency
from anytalk_rt.runtime.ringbuffer import RingBuffer

#: Audio the ring can hold before the oldest is overwritten (and counted as overrun).
RING_SECONDS = 4.0
#: A running microphone that delivers nothing for this long is considered lost.
STALL_SECONDS = 2.0
#: How long stopping a PortAudio stream may take before it is left behind: on a dead audio
#: server abort/close can block, and a lost device must end in a message, not a hang.
CLOSE_TIMEOUT_S = 2.0
#: Default audio block, ms.
BLOCK_MS = 10.0


def _block_samples(sample_rate: int, block_ms: float) -> int:
    """Samples per block of ``block_ms`` ms (at least 1); bad values -> :class:`AudioError`."""
    if not (block_ms > 0 and block_ms <= 1000):
        raise AudioError(f"block length must be in (0, 1000] ms, got {block_ms}")
    return max(1, int(round(sample_rate * block_ms / 1000.0)))


class DeviceLost(AudioError):
    """The input device stopped delivering audio (unplugged, server gone)."""


def _sounddevice():
    """Import sounddevice lazily with a one-line install hint when PortAudio is missing."""
    try:
        import sounddevice as sd
    except OSError as exc:  # the wheel imports but libportaudio is absent
        raise MissingDependency(
            f"the PortAudio library could not be loaded ({exc}): install it, e.g. "
            "'apt install libportaudio2', or use --input-wav / --stdin-rate") from exc
    except ImportError as exc:
        raise MissingDependency(
            "microphone input needs the 'sounddevice' package: pip install sounddevice") from exc
    return sd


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
    #: :class:`MicSource` lowers it.
    max_block_ms: float = 40.0

    def set_block_ms(self, block_ms: float, phase: int | None = None) -> None:
        """Deliver blocks of ``block_ms`` ms (call before :meth:`start`), ending where
        the ring's total is ``phase`` modulo the block when a phase is given."""
        self.block = _block_samples(self.sample_rate, block_ms)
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


# ---------------------------------------------------------------- devices
@dataclass(frozen=True)
class InputDevice:
    """One PortAudio input device."""

    index: int
    name: str
    hostapi: str
    channels: int
    default_samplerate: float
    is_default: bool


def list_input_devices(rescan: bool = False) -> list[InputDevice]:
    """All PortAudio devices with at least one input channel."""
    sd = _sounddevice()
    if rescan:  # PortAudio enumerates devices once per initialisation
        sd._terminate()
        sd._initialize()
    try:
        default_in = sd.default.device[0]
        default_in = int(default_in) if default_in is not None else -1
    except Exception:
        default_in = -1
    apis = sd.query_hostapis()
    out = []
    for info in sd.query_devices():
        if int(info["max_input_channels"]) <= 0:
            continue
        out.append(InputDevice(
            index=int(info["index"]), name=str(info["name"]),
            hostapi=str(apis[info["hostapi"]]["name"]),
            channels=int(info["max_input_channels"]),
            default_samplerate=float(info["default_samplerate"]),
            is_default=int(info["index"]) == default_in))
    return out


def resolve_input_device(spec: str | int | None, rescan: bool = False) -> InputDevice:
    """Pick an input device by index, exact name or case-insensitive name substring.

    ``None`` means the system default input. Raises :class:`AudioError` naming the
    spec and pointing at ``anytalk-rt devices`` when nothing (or nothing unique) matches.
    """
    devices = list_input_devices(rescan=rescan)
    if not devices:
        raise AudioError("no audio input device found: connect a microphone, or use "
                         "--input-wav FILE / --stdin-rate RATE")
    if spec is None or str(spec).strip() == "":
        for d in devices:
            if d.is_default:
                return d
        return devices[0]
    text = str(spec).strip()
    if text.lstrip("-").isdigit():
        idx = int(text)
        for d in devices:
            if d.index == idx:
                return d
        raise AudioError(f"--device {idx}: no input device has that index; "
                         "run 'anytalk-rt devices' to list them")
    exact = [d for d in devices if d.name.lower() == text.lower()]
    if exact:
        return exact[0]
    matches = [d for d in devices if text.lower() in d.name.lower()]
    if not matches:
        raise AudioError(f"--device {text!r}: no input device name contains it; "
                         "run 'anytalk-rt devices' to list them")
    if len(matches) > 1:
        names = ", ".join(f"{d.index}: {d.name}" for d in matches[:5])
        raise AudioError(f"--device {text!r} matches several inputs ({names}); "
                         "give the index or a longer name")
    return matches[0]


# ---------------------------------------------------------------- microphone
class MicSource(Source):
    """PortAudio capture at the device's native rate and channel count.

    The callback only copies into the ring and bumps counters. A stream that stops
    (device error) or stays silent of callbacks for :data:`STALL_SECONDS` raises
    :class:`DeviceLost` from :meth:`check`.
    """

    can_reconnect = True
    can_align = True
    #: PortAudio gives a capture stream a host buffer of two blocks and delivers blocks
    #: as the host fills them, so longer blocks mean later and more irregular callbacks:
    #: through PulseAudio, 38 ms blocks measured p99 137 ms against 99 ms algorithmic
    #: (8 ms blocks: 103 ms).
    max_block_ms = 10.0

    def __init__(self, device: str | int | None = None, sample_rate: int | None = None,
                 channels: int | None = None, block_ms: float = BLOCK_MS,
                 ring_seconds: float = RING_SECONDS):
        self.spec = device
        self.device = resolve_input_device(device)
        self.name = f"device {self.device.index} '{self.device.name}'"
        self.sample_rate = int(sample_rate or round(self.device.default_samplerate) or 48000)
        # Mono mixdown is done by the consumer; cap channels to keep the callback cheap.
        self.channels = int(channels or min(self.device.channels, 2))
        self.block = _block_samples(self.sample_rate, block_ms)
        self.ring = RingBuffer(int(self.sample_rate * ring_seconds), self.channels)
        self._stream = None
        self._closing = False
        self._stopped_by_error = False
        self._last_callback = 0.0
        self._drop = 0  # samples of the next callback to discard (block grid, see _open)
        self.status_flags = 0  # count of callbacks that reported over/underflow

    def _callback(self, indata, frames, time_info, status) -> None:
        # Runs on the PortAudio thread: copy the raw float32 frames and return. A raw
        # stream hands over a cffi buffer, so no numpy array is made per block.
        now = time.monotonic()
        if self._drop:  # the first block after (re)opening: cut so blocks end on the grid
            mv = memoryview(indata).cast("B")
            cut = min(self._drop, frames)
            self._drop -= cut
            indata = mv[cut * 4 * self.channels:]
        self.ring.write_frames(indata, now)
        self._last_callback = now
        if status:
            self.status_flags += 1

    def _finished(self) -> None:
        self._stopped_by_error = self._stream is not None and not self._closing

    def _open(self) -> None:
        sd = _sounddevice()
        self._closing = False
        self._stopped_by_error = False
        # PortAudio's callbacks bring exactly `block` frames: dropping the first few once
        # (< one block, ~ms of the stream's start) puts every later block end on the grid.
        self._drop = 0 if self.block_phase is None else self.block - self._samples_to_grid(self.ring.total_written)
        try:
            stream = sd.RawInputStream(
                device=self.device.index, samplerate=self.sample_rate, channels=self.channels,
                dtype="float32", blocksize=self.block, latency="low",
                callback=self._callback, finished_callback=self._finished)
            stream.start()
        except Exception as exc:  # PortAudioError, ValueError from bad settings
            raise DeviceLost(f"cannot open {self.name} at {self.sample_rate} Hz, "
                             f"{self.channels} ch: {exc}") from exc
        self._stream = stream
        self._last_callback = time.monotonic()
        try:
            self.input_latency_s = float(stream.latency)
        except Exception:
            self.input_latency_s = 0.0

    def start(self) -> None:
        """Open and start the PortAudio stream."""
        if self._stream is None:
            self._open()

    def stop(self) -> None:
        """Stop and close the stream; errors while closing a dead device are ignored."""
        stream, self._stream = self._stream, None
        self._closing = True
        if stream is None:
            return
        done = threading.Event()

        def close() -> None:
            try:
                stream.abort(ignore_errors=True)
                stream.close(ignore_errors=True)
            except Exception:
                pass
            finally:
                done.set()

        threading.Thread(target=close, name="portaudio-close", daemon=True).start()
        if not done.wait(CLOSE_TIMEOUT_S):
            # PortAudio is stuck on the dead server: leave the stream behind, and keep
            # sounddevice's exit handler (Pa_Terminate) from waiting on it at exit.
            import atexit

            import sounddevice as sd

            atexit.unregister(getattr(sd, "_exit_handler", lambda: None))

    def check(self) -> None:
        """Raise :class:`DeviceLost` when the stream died or stalled."""
        if self._stream is None:
            raise DeviceLost(f"{self.name} is not open")
        stalled = time.monotonic() - self._last_callback > STALL_SECONDS
        # No PortAudio call here (it can block on a dead server): the finished callback
        # and the callback clock tell a stopped or stalled stream.
        if self._stopped_by_error or stalled:
            why = "stopped delivering audio" if stalled else "stopped"
            raise DeviceLost(f"input {self.name} {why} (unplugged or audio server gone)")

    def reconnect(self) -> None:
        """Close, rescan PortAudio's device list and reopen the same device spec."""
        self.stop()
        dev = resolve_input_device(self.spec, rescan=True)
        self.device = dev
        self.name = f"device {dev.index} '{dev.name}'"
        self._open()


# ---------------------------------------------------------------- file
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
    """

    can_align = True

    def __init__(self, path: str | Path, loop: bool = False, speed: float = 1.0,
                 block_ms: float = BLOCK_MS, ring_seconds: float = RING_SECONDS,
                 max_seconds: float | None = None):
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
        self.block = _block_samples(self.sample_rate, block_ms)
        self.max_samples = None if max_seconds is None else int(max_seconds * self.sample_rate)
        self.ring = RingBuffer(int(self.sample_rate * ring_seconds), self.channels)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._done = False
        self.started_at = 0.0

    def _run(self) -> None:
        n_total = self.data.shape[0]
        fb = 4 * self.channels  # bytes per frame of self._raw
        pos = 0  # position in the file
        sent = 0  # samples delivered (audio clock)
        t0 = time.monotonic()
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
                while (delay := due - time.monotonic()) > 0 and not self._stop.is_set():
                    time.sleep(min(delay, 0.05))
                if self._stop.is_set():
                    break
            else:  # as fast as possible, but never overrun the reader (blocking wait)
                while not self.ring.wait_space(n, 0.1) and not self._stop.is_set():
                    pass
            self.ring.write_frames(self._raw[pos * fb:(pos + n) * fb])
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


# ---------------------------------------------------------------- stdin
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
        self.block = _block_samples(self.sample_rate, block_ms)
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
