"""Where live frames go: VMC (OSC/UDP), plain OSC, Live Link Face UDP, CSV.

All network sinks send UDP datagrams from a non-blocking socket *connected* to the
target, so an unreachable receiver shows up as an error on a later send (Linux
reports ICMP port-unreachable as ``ECONNREFUSED``). Errors are counted and logged
once per outage ("... unreachable, continuing" / "... reachable again"); they never
stop the stream.

OSC messages are encoded here (a few cached byte prefixes per shape and one
``struct.pack`` per value) because python-osc's builder costs several percent of a core
at 60 fps x 60 shapes; the tests decode every packet with python-osc's parser.

**VMC** (``/VMC/Ext/Blend/Val ,sf name value`` per shape, then
``/VMC/Ext/Blend/Apply``; default 127.0.0.1:39539). Shapes sent (``vmc_shapes``):
``vrm`` = the VRM0 presets, ``arkit`` = the 52 ARKit names in PascalCase
(perfect sync), ``both`` (default). With bundling on (default) one frame is one OSC
bundle (time tag "immediately") holding all Val messages then Apply; with bundling off
each message is its own datagram, in the same order.

VRM0 presets from ARKit weights (:func:`vrm0_presets`), with
``open = clip((jawOpen - mouthClose) / 0.6)`` (the lips' real opening: on ARKit rigs
mouthClose cancels the jaw; 0.6 jawOpen counts as a fully open "A"),
``round = max(mouthFunnel, mouthPucker)`` and
``wide = max(mean(mouthStretchL/R), mean(mouthSmileL/R))``::

    A = open * (1 - round) * (1 - wide)     E = open * (1 - round) * wide
    I = (1 - open) * (1 - round) * wide     O = open * round
    U = (1 - open) * round                  Blink_L = eyeBlinkLeft, Blink_R = eyeBlinkRight
    Joy = Angry = Sorrow = Fun = 0

The five vowels sum to at most 1 and are all 0 for a neutral face.

**Plain OSC**: ``osc_mode="per-shape"`` sends ``<address with {name}> ,f value`` per
ARKit shape (camelCase name, default ``/anytalk/{name}``); ``"single"`` sends one
message ``/anytalk/weights`` with 52 floats in Apple's ARKit order.

**Live Link Face** (Unreal, default 127.0.0.1:11111), DESIGN section 4:
``<I`` version 6, ``$`` + 36-character UUID, ``!i`` subject-name length + name,
``!II`` frame number + subframe, ``!II`` fps + denominator, ``!B`` 61, then 61 ``!f``
(52 ARKit shapes in Apple's order + 9 head/eye rotations, sent as 0). Frame numbers
are the output frame indices and always increase.
"""
from __future__ import annotations

import errno
import socket
import struct
import sys
import time
import uuid as _uuid
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ..arkit import ARKIT_52, LLF_VALUE_COUNT, pascal, reorder_to
from ..errors import AnyTalkError

DEFAULT_PORTS = {"vmc": 39539, "osc": 9000, "livelink": 11111}
PROTOCOLS = tuple(DEFAULT_PORTS)
VRM0_VOWELS = ("A", "I", "U", "E", "O")
VRM0_PRESETS = VRM0_VOWELS + ("Blink_L", "Blink_R", "Joy", "Angry", "Sorrow", "Fun")
#: jawOpen (minus mouthClose) that counts as a fully open "A".
VRM_OPEN_FULL = 0.6
LLF_VERSION = 6

Warn = Callable[[str], None]


def _stderr_warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Frame:
    """One output frame: ``index`` at audio time ``time`` (s), ``weights`` (52,) float32
    in Apple's ARKit order (:data:`anytalk_rt.arkit.ARKIT_52`)."""

    index: int
    time: float
    weights: np.ndarray


def arkit_vector(names: Sequence[str], weights: np.ndarray) -> np.ndarray:
    """Reorder ``weights`` over ``names`` into the 52 ARKit shapes (missing ones = 0)."""
    idx = reorder_to(names, ARKIT_52)
    w = np.asarray(weights, dtype=np.float32)
    out = np.zeros(len(ARKIT_52), dtype=np.float32)
    for k, i in enumerate(idx):
        if i is not None:
            out[k] = w[i]
    return out


# ---------------------------------------------------------------- OSC encoding
def osc_string(s: str) -> bytes:
    """OSC string: UTF-8, NUL-terminated, padded to a multiple of 4 bytes."""
    b = s.encode("utf-8") + b"\0"
    return b + b"\0" * (-len(b) % 4)


def osc_message(address: str, *args: float | str) -> bytes:
    """Encode one OSC message with float (``f``) and string (``s``) arguments."""
    tags = ","
    payload = b""
    for a in args:
        if isinstance(a, str):
            tags += "s"
            payload += osc_string(a)
        else:
            tags += "f"
            payload += struct.pack(">f", float(a))
    return osc_string(address) + osc_string(tags) + payload


def osc_bundle(messages: Sequence[bytes]) -> bytes:
    """An OSC bundle with time tag 1 ("immediately") holding ``messages`` in order."""
    parts = [b"#bundle\0", struct.pack(">Q", 1)]
    for m in messages:
        parts.append(struct.pack(">i", len(m)))
        parts.append(m)
    return b"".join(parts)


def vrm0_presets(arkit_w: np.ndarray) -> np.ndarray:
    """The 11 VRM0 preset weights (:data:`VRM0_PRESETS` order) from 52 ARKit weights."""
    g = dict(zip(ARKIT_52, np.asarray(arkit_w, dtype=np.float64)))
    opening = float(np.clip((g["jawOpen"] - g["mouthClose"]) / VRM_OPEN_FULL, 0.0, 1.0))
    rnd = float(np.clip(max(g["mouthFunnel"], g["mouthPucker"]), 0.0, 1.0))
    wide = float(np.clip(max((g["mouthStretchLeft"] + g["mouthStretchRight"]) / 2,
                             (g["mouthSmileLeft"] + g["mouthSmileRight"]) / 2), 0.0, 1.0))
    a = opening * (1 - rnd) * (1 - wide)
    e = opening * (1 - rnd) * wide
    i = (1 - opening) * (1 - rnd) * wide
    o = opening * rnd
    u = (1 - opening) * rnd
    out = [a, i, u, e, o, g["eyeBlinkLeft"], g["eyeBlinkRight"], 0.0, 0.0, 0.0, 0.0]
    return np.clip(np.asarray(out, dtype=np.float32), 0.0, 1.0)


# ---------------------------------------------------------------- transport
def parse_target(text: str, protocol: str) -> tuple[str, int]:
    """``HOST:PORT``, ``HOST`` or ``:PORT`` -> (host, port) with the protocol's default."""
    if protocol not in DEFAULT_PORTS:
        raise AnyTalkError(f"--protocol {protocol!r}: choose one of {', '.join(PROTOCOLS)}")
    t = text.strip()
    host, port = t, DEFAULT_PORTS[protocol]
    if t.startswith("["):  # [ipv6]:port
        end = t.find("]")
        host = t[1:end]
        rest = t[end + 1:]
        if rest.startswith(":"):
            port = rest[1:]
    elif t.count(":") == 1:
        host, port = t.split(":")
    host = host or "127.0.0.1"
    try:
        port = int(port)
    except ValueError:
        raise AnyTalkError(f"--osc {text!r}: port {port!r} is not a number (write HOST:PORT)") from None
    if not 0 < port < 65536:
        raise AnyTalkError(f"--osc {text!r}: port must be 1-65535")
    return host, port


class UdpTarget:
    """A non-blocking UDP socket connected to one receiver; send errors are counted."""

    def __init__(self, host: str, port: int, label: str, warn: Warn = _stderr_warn,
                 recover_after: float = 1.0):
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise AnyTalkError(f"{label}: cannot resolve host {host!r} ({exc.strerror}); "
                               "check --osc HOST:PORT") from None
        family, _, _, _, addr = infos[0]
        self.addr = addr
        self.label = label
        self.warn = warn
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.packets = 0
        self.errors = 0
        self._down = False
        self._last_error = 0.0
        # A send "succeeds" even to a closed port (the ICMP error arrives later), so
        # only an error-free stretch this long counts as reachable again.
        self.recover_after = float(recover_after)
        try:
            self.sock.connect(addr)
        except OSError as exc:  # e.g. network unreachable at start: keep trying on send
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self._last_error = time.monotonic()
        if not self._down:
            self._down = True
            reason = errno.errorcode.get(exc.errno or 0, str(exc))
            self.warn(f"{self.label} unreachable ({reason}); continuing, will keep sending")

    def send(self, data: bytes) -> bool:
        """Send one datagram; returns False (and counts) on any socket error."""
        try:
            self.sock.send(data)
        except BlockingIOError:
            self.errors += 1  # socket buffer full: drop this datagram, never block
            return False
        except OSError as exc:
            self.errors += 1
            if exc.errno == errno.EDESTADDRREQ or exc.errno == errno.ENOTCONN:
                try:
                    self.sock.connect(self.addr)
                except OSError:
                    pass
            self._fail(exc)
            return False
        self.packets += 1
        if self._down and time.monotonic() - self._last_error >= self.recover_after:
            self._down = False
            self.warn(f"{self.label} reachable again")
        return True

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


# ---------------------------------------------------------------- sinks
class Sink:
    """Base class: ``send(frame)`` for every frame, ``close()`` once."""

    label = "sink"
    frames = 0

    def send(self, frame: Frame) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release resources."""

    def stats(self) -> dict:
        """Counters for the summary."""
        return {"sink": self.label, "frames": self.frames}


class _UdpSink(Sink):
    def __init__(self, host: str, port: int, protocol: str, warn: Warn):
        self.label = f"{protocol} {host}:{port}"
        self.target = UdpTarget(host, port, self.label, warn)
        self.frames = 0

    def close(self) -> None:
        self.target.close()

    def stats(self) -> dict:
        return {"sink": self.label, "frames": self.frames, "packets": self.target.packets,
                "send_errors": self.target.errors}


class VmcSink(_UdpSink):
    """VMC blendshapes: Val per shape, then Apply (see module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["vmc"],
                 bundle: bool = True, shapes: str = "both", warn: Warn = _stderr_warn):
        super().__init__(host, port, "vmc", warn)
        if shapes not in ("both", "vrm", "arkit"):
            raise AnyTalkError(f"--vmc-shapes {shapes!r}: choose both, vrm or arkit")
        self.bundle = bool(bundle)
        self.use_vrm = shapes in ("both", "vrm")
        self.use_arkit = shapes in ("both", "arkit")
        names = (list(VRM0_PRESETS) if self.use_vrm else []) + \
                ([pascal(n) for n in ARKIT_52] if self.use_arkit else [])
        self.names = names
        # Everything but the float is constant per shape: cache it.
        self._prefix = [osc_string("/VMC/Ext/Blend/Val") + osc_string(",sf") + osc_string(n)
                        for n in names]
        self._apply = osc_message("/VMC/Ext/Blend/Apply")

    def values(self, frame: Frame) -> np.ndarray:
        """The weights sent for ``frame``, aligned with :attr:`names`."""
        parts = []
        if self.use_vrm:
            parts.append(vrm0_presets(frame.weights))
        if self.use_arkit:
            parts.append(np.clip(frame.weights, 0.0, 1.0).astype(np.float32))
        return np.concatenate(parts)

    def messages(self, frame: Frame) -> list[bytes]:
        """The encoded OSC messages for one frame (Val..., Apply)."""
        vals = self.values(frame)
        msgs = [p + struct.pack(">f", float(v)) for p, v in zip(self._prefix, vals)]
        msgs.append(self._apply)
        return msgs

    def send(self, frame: Frame) -> None:
        msgs = self.messages(frame)
        if self.bundle:
            self.target.send(osc_bundle(msgs))
        else:
            for m in msgs:
                self.target.send(m)
        self.frames += 1


class OscSink(_UdpSink):
    """Plain OSC: one address per shape (``{name}`` template) or one message with all."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["osc"],
                 mode: str = "per-shape", address: str | None = None,
                 bundle: bool = False, warn: Warn = _stderr_warn):
        super().__init__(host, port, "osc", warn)
        if mode not in ("per-shape", "single"):
            raise AnyTalkError(f"--osc-mode {mode!r}: choose per-shape or single")
        self.mode = mode
        self.bundle = bool(bundle)
        if mode == "per-shape":
            address = address or "/anytalk/{name}"
            if "{name}" not in address:
                raise AnyTalkError(f"--osc-address {address!r}: per-shape mode needs a "
                                   "'{name}' placeholder, e.g. /anytalk/{name}")
            self._prefix = [osc_string(address.replace("{name}", n)) + osc_string(",f")
                            for n in ARKIT_52]
        else:
            address = address or "/anytalk/weights"
            self._single = osc_string(address) + osc_string("," + "f" * len(ARKIT_52))
        self.address = address

    def messages(self, frame: Frame) -> list[bytes]:
        """The encoded OSC messages for one frame."""
        w = np.clip(frame.weights, 0.0, 1.0).astype(">f4")
        if self.mode == "single":
            return [self._single + w.tobytes()]
        raw = w.tobytes()  # big-endian; slice per value (numpy scalars would be native order)
        return [p + raw[4 * k:4 * k + 4] for k, p in enumerate(self._prefix)]

    def send(self, frame: Frame) -> None:
        msgs = self.messages(frame)
        if self.bundle and len(msgs) > 1:
            self.target.send(osc_bundle(msgs))
        else:
            for m in msgs:
                self.target.send(m)
        self.frames += 1


def livelink_device_id(text: str | None = None) -> str:
    """``$`` + a 36-character UUID (random when ``text`` is None)."""
    if text is None:
        return "$" + str(_uuid.uuid4())
    t = text[1:] if text.startswith("$") else text
    try:
        t = str(_uuid.UUID(t))
    except ValueError:
        raise AnyTalkError(f"--livelink-device {text!r}: must be a UUID such as "
                           "123e4567-e89b-12d3-a456-426614174000") from None
    return "$" + t


def livelink_packet(device_id: str, subject: str, frame_number: int, fps: float,
                    values61: np.ndarray, subframe: int = 0) -> bytes:
    """One Live Link Face UDP packet (layout in the module docstring)."""
    if len(device_id) != 37 or not device_id.startswith("$"):
        raise AnyTalkError("Live Link device id must be '$' + a 36-character UUID")
    name = subject.encode("utf-8")
    if float(fps).is_integer():
        num, den = int(fps), 1
    else:
        num, den = int(round(fps * 1000)), 1000
    vals = np.asarray(values61, dtype=">f4")
    if vals.shape != (LLF_VALUE_COUNT,):
        raise AnyTalkError(f"Live Link packet needs {LLF_VALUE_COUNT} values, got {vals.shape}")
    return b"".join([
        struct.pack("<I", LLF_VERSION), device_id.encode("ascii"),
        struct.pack("!i", len(name)), name,
        struct.pack("!II", int(frame_number) & 0xFFFFFFFF, int(subframe)),
        struct.pack("!II", num, den),
        struct.pack("!B", LLF_VALUE_COUNT), vals.tobytes(),
    ])


class LiveLinkSink(_UdpSink):
    """Live Link Face UDP packets for Unreal, one per frame."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["livelink"],
                 fps: float = 60.0, subject: str = "AnyTalk", device_id: str | None = None,
                 warn: Warn = _stderr_warn):
        super().__init__(host, port, "livelink", warn)
        self.fps = float(fps)
        self.subject = subject
        self.device_id = livelink_device_id(device_id)
        self._values = np.zeros(LLF_VALUE_COUNT, dtype=np.float32)
        self._last_number = -1

    def packet(self, frame: Frame) -> bytes:
        """The encoded packet for ``frame`` (numbers forced to increase)."""
        self._values[:52] = np.clip(frame.weights, 0.0, 1.0)
        number = max(int(frame.index), self._last_number + 1)
        self._last_number = number
        return livelink_packet(self.device_id, self.subject, number, self.fps, self._values)

    def send(self, frame: Frame) -> None:
        self.target.send(self.packet(frame))
        self.frames += 1


def make_network_sink(protocol: str, target: str, fps: float, *, bundle: bool = True,
                      vmc_shapes: str = "both", osc_mode: str = "per-shape",
                      osc_address: str | None = None, livelink_subject: str = "AnyTalk",
                      livelink_device: str | None = None, warn: Warn = _stderr_warn) -> Sink:
    """Build the sink for one ``--osc TARGET --protocol P`` pair."""
    host, port = parse_target(target, protocol)
    if protocol == "vmc":
        return VmcSink(host, port, bundle=bundle, shapes=vmc_shapes, warn=warn)
    if protocol == "osc":
        return OscSink(host, port, mode=osc_mode, address=osc_address, bundle=False, warn=warn)
    return LiveLinkSink(host, port, fps=fps, subject=livelink_subject,
                        device_id=livelink_device, warn=warn)


class CsvRecorder(Sink):
    """Records the live stream as Live Link Face CSV, the ``wav2csv`` layout
    (:mod:`anytalk_rt.runtime.writers`: same header, timecodes and decimals).

    Rows are appended to a temporary file next to ``path`` as frames arrive and the
    file is moved into place by :meth:`close`, so ``path`` never holds a partial
    recording; a stream that produced no frame leaves no file.
    """

    def __init__(self, path: str, fps: float):
        import os
        import tempfile
        from pathlib import Path

        from ..arkit import LLF_CSV_COLUMNS, LLF_SHAPE_ORDER
        from .writers import DECIMALS, OutputError, llf_timecode

        self.path = Path(path)
        self.label = f"record {self.path}"
        self.fps = float(fps)
        self._timecode = llf_timecode
        self._order = np.array([ARKIT_52.index(n) for n in LLF_SHAPE_ORDER])
        self._fmt = ",".join([f"%.{DECIMALS}f"] * LLF_VALUE_COUNT)
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if not parent.is_dir():
            raise OutputError(f"{self.path}: output folder '{parent}' does not exist; create it first")
        if self.path.is_dir():
            raise OutputError(f"{self.path}: is a folder; give a file name for --record")
        try:
            fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=parent)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot write to '{parent}' ({exc.strerror or exc})") from exc
        self._fh = os.fdopen(fd, "w", encoding="utf-8", newline="")
        self._fh.write(",".join(LLF_CSV_COLUMNS) + "\n")
        self._values = np.zeros(LLF_VALUE_COUNT, dtype=np.float64)
        self.frames = 0
        self._closed = False

    def send(self, frame: Frame) -> None:
        self._values[:52] = np.clip(np.nan_to_num(frame.weights[self._order]), 0.0, 1.0)
        row = f"{self._timecode(max(0.0, frame.time), self.fps)},{LLF_VALUE_COUNT},"
        self._fh.write(row + self._fmt % tuple(self._values) + "\n")
        self.frames += 1

    def close(self) -> None:
        """Finalise: move the recording into place (or discard it if empty)."""
        import os

        if self._closed:
            return
        self._closed = True
        try:
            self._fh.close()
            if self.frames:
                os.replace(self._tmp, self.path)
        finally:
            if os.path.exists(self._tmp):
                os.unlink(self._tmp)

    def stats(self) -> dict:
        return {"sink": self.label, "frames": self.frames}
