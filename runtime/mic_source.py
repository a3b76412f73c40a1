"""Microphone input: PortAudio devices (listing, choosing one by name or index) and
:class:`MicSource`, which fills its ring from the PortAudio callback and notices a lost
device (see :mod:`anytalk_rt.runtime.sources` for the common source interface).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from anytalk_rt.errors import AudioError, MissingDependency
from anytalk_rt.runtime.ringbuffer import RingBuffer
from anytalk_rt.runtime.sources import BLOCK_MS, RING_SECONDS, DeviceLost, Source, block_samples

#: A running microphone that delivers nothing for this long is considered lost.
STALL_SECONDS = 2.0
#: How long stopping a PortAudio stream may take before it is left behind: on a dead audio
#: server abort/close can block, and a lost device must end in a message, not a hang.
CLOSE_TIMEOUT_S = 2.0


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
        self.block = block_samples(self.sample_rate, block_ms)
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
