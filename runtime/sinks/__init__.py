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

**Models with their own shape names** (retargeted rigs, ``docs/RETARGET.md``): the
pipeline calls :meth:`Sink.bind` with the names of the frame's columns — the 52 ARKit
names for ARKit models, otherwise the model's own names in its own order. VMC then
sends the model's names (VRM preset names such as ``aa``/``blinkLeft`` in their VRM0
spelling ``A``/``Blink_L``; ``--vmc-shapes vrm`` keeps only the presets), plain OSC
sends its own names (``single``: the model's order), the CSV recorder writes the
plain layout (``time`` + the model's names) and Live Link refuses with a one-line
error (it only carries the 52 ARKit shapes).

Speed: every datagram of a frame is a precomputed byte template; per frame only the
big-endian floats are written into it (one numpy scatter) and it is sent with one
``send`` — no per-shape Python work on the hot path.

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

from anytalk_rt.arkit import ARKIT_52, LLF_VALUE_COUNT, pascal, reorder_to
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.filters import clip_unit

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
    """One output frame: ``index`` at audio time ``time`` (s), ``weights`` float32 over
    the names the sinks were bound to (default: the 52 ARKit shapes in Apple's order,
    :data:`anytalk_rt.arkit.ARKIT_52`)."""

    index: int
    time: float
    weights: np.ndarray
    shown_time: float | None = None
    """Audio time of the pose the weights show, when it is not ``time`` (held frames)."""

    @property
    def pose_time(self) -> float:
        """Audio time of the pose the weights show (latency is measured from it)."""
        return self.time if self.shown_time is None else self.shown_time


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


_K = {n: i for i, n in enumerate(ARKIT_52)}
_VRM_IDX = tuple(_K[n] for n in ("jawOpen", "mouthClose", "mouthFunnel", "mouthPucker",
                                 "mouthStretchLeft", "mouthStretchRight", "mouthSmileLeft",
                                 "mouthSmileRight", "eyeBlinkLeft", "eyeBlinkRight"))


def _clip01(v: float) -> float:
    return 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)


def vrm0_presets_list(arkit_w: Sequence[float]) -> list[float]:
    """:func:`vrm0_presets` as Python floats (the per-frame path: no numpy per value)."""
    jaw, close, fun, puck, stl, st_r, sml, smr, bl, br = (float(arkit_w[i]) for i in _VRM_IDX)
    opening = _clip01((jaw - close) / VRM_OPEN_FULL)
    rnd = _clip01(max(fun, puck))
    wide = _clip01(max((stl + st_r) / 2, (sml + smr) / 2))
    out = [opening * (1 - rnd) * (1 - wide), (1 - opening) * (1 - rnd) * wide,
           (1 - opening) * rnd, opening * (1 - rnd) * wide, opening * rnd, bl, br,
           0.0, 0.0, 0.0, 0.0]
    return [_clip01(v) for v in out]


def vrm0_presets(arkit_w: np.ndarray) -> np.ndarray:
    """The 11 VRM0 preset weights (:data:`VRM0_PRESETS` order) from 52 ARKit weights."""
    return np.asarray(vrm0_presets_list(np.asarray(arkit_w, dtype=np.float64).tolist()),
                      dtype=np.float32)


#: VRM 1.0 preset expression names -> VMC's VRM0 preset names (case-insensitive keys).
_VRM1_TO_VRM0 = {"aa": "A", "ih": "I", "ou": "U", "ee": "E", "oh": "O", "blinkleft": "Blink_L",
                 "blinkright": "Blink_R", "blink": "Blink", "happy": "Joy", "angry": "Angry",
                 "sad": "Sorrow", "relaxed": "Fun", "surprised": "Surprised", "neutral": "Neutral"}
_VRM0_ALL = VRM0_PRESETS + ("Blink", "Neutral", "Surprised", "LookUp", "LookDown", "LookLeft",
                            "LookRight")


def vrm_preset_name(name: str) -> str | None:
    """The VRM0 preset spelling VMC receivers use for ``name``, or None if it is not a
    VRM 0.x / 1.0 preset (``aa`` -> ``A``, ``blink_l`` -> ``Blink_L``, ``happy`` -> ``Joy``)."""
    low = name.strip().lower()
    for p in _VRM0_ALL:
        if p.lower() == low:
            return p
    return _VRM1_TO_VRM0.get(low)


def is_arkit_layout(names: Sequence[str]) -> bool:
    """True when ``names`` are exactly :data:`ARKIT_52` (the pipeline's ARKit frames)."""
    return list(names) == list(ARKIT_52)


# ---------------------------------------------------------------- templates
class FloatTemplate:
    """A datagram with float32 slots: constant bytes with big-endian floats patched in.

    ``parts`` alternates constant ``bytes`` and the marker ``None`` (one float slot);
    :meth:`fill` writes the values (in slot order) and returns the datagram's buffer.
    """

    def __init__(self, parts: Sequence[bytes | None]):
        buf, pos = bytearray(), []
        for p in parts:
            if p is None:
                pos.append(len(buf))
                buf += b"\0\0\0\0"
            else:
                buf += p
        self.buf = np.frombuffer(buf, dtype=np.uint8).copy()
        self.n = len(pos)
        self._pos = (np.asarray(pos, dtype=np.int64)[:, None] + np.arange(4)).reshape(-1)
        self._be = np.zeros(self.n, dtype=">f4")

    def fill(self, values: np.ndarray) -> memoryview:
        """Patch ``values`` (n,) in; returns a view of the datagram (valid until the next fill)."""
        self._be[:] = values
        self.buf[self._pos] = self._be.view(np.uint8)
        return memoryview(self.buf)


def _bundle_parts(messages: Sequence[Sequence[bytes | None]]) -> list[bytes | None]:
    """Template parts of an OSC bundle (time tag 1) of messages given as template parts."""
    parts: list[bytes | None] = [b"#bundle\0", struct.pack(">Q", 1)]
    for m in messages:
        size = sum(4 if p is None else len(p) for p in m)
        parts.append(struct.pack(">i", size))
        parts.extend(m)
    return parts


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
    #: Names of the frames' weight columns (set by :meth:`bind`).
    names_in: list[str] = list(ARKIT_52)

    def bind(self, shape_names: Sequence[str]) -> None:
        """Declare the frames' columns: :data:`ARKIT_52` or a model's own names.

        Called by the pipeline before the first frame; raises :class:`AnyTalkError`
        when the sink cannot carry those shapes."""
        self.names_in = list(shape_names)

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
        self.shapes = shapes
        self._apply = osc_message("/VMC/Ext/Blend/Apply")
        self.bind(ARKIT_52)

    def bind(self, shape_names: Sequence[str]) -> None:
        """ARKit frames: VRM0 presets and/or PascalCase ARKit; else the model's own names."""
        super().bind(shape_names)
        self.arkit = is_arkit_layout(shape_names)
        if self.arkit:
            self.use_vrm = self.shapes in ("both", "vrm")
            self.use_arkit = self.shapes in ("both", "arkit")
            self._cols = np.arange(len(ARKIT_52)) if self.use_arkit else np.zeros(0, np.int64)
            names = (list(VRM0_PRESETS) if self.use_vrm else []) + \
                    ([pascal(n) for n in ARKIT_52] if self.use_arkit else [])
        else:
            self.use_vrm = self.use_arkit = False
            own = [vrm_preset_name(n) or n for n in shape_names]
            cols = [i for i, n in enumerate(shape_names)
                    if self.shapes != "vrm" or vrm_preset_name(n) is not None]
            if not cols:
                raise AnyTalkError("--vmc-shapes vrm: the model has no VRM preset shapes "
                                   f"({', '.join(shape_names[:6])}...); use --vmc-shapes both")
            self._cols = np.asarray(cols, dtype=np.int64)
            names = [own[i] for i in cols]
        self.names = names
        # Everything but the float is constant per shape: one template per datagram.
        self._prefix = [osc_string("/VMC/Ext/Blend/Val") + osc_string(",sf") + osc_string(n)
                        for n in names]
        msgs = [[p, None] for p in self._prefix] + [[self._apply]]
        self._bundle_tmpl = FloatTemplate(_bundle_parts(msgs))
        self._values = np.zeros(len(names), dtype=np.float32)

    def values(self, frame: Frame) -> np.ndarray:
        """The weights sent for ``frame``, aligned with :attr:`names`."""
        w = frame.weights
        v = self._values
        k = 0
        if self.use_vrm:
            v[:len(VRM0_PRESETS)] = vrm0_presets_list(w.tolist())
            k = len(VRM0_PRESETS)
        clip_unit(w[self._cols] if not (self.arkit and self.use_arkit) else w, v[k:])
        return v

    def messages(self, frame: Frame) -> list[bytes]:
        """The encoded OSC messages for one frame (Val..., Apply)."""
        raw = self.values(frame).astype(">f4").tobytes()
        msgs = [p + raw[4 * k:4 * k + 4] for k, p in enumerate(self._prefix)]
        msgs.append(self._apply)
        return msgs

    def send(self, frame: Frame) -> None:
        if self.bundle:
            self.target.send(self._bundle_tmpl.fill(self.values(frame)))
        else:
            for m in self.messages(frame):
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
        else:
            address = address or "/anytalk/weights"
        self.address = address
        self.bind(ARKIT_52)

    def bind(self, shape_names: Sequence[str]) -> None:
        """Send the frame's own column names (ARKit camelCase or the model's names)."""
        super().bind(shape_names)
        names = list(shape_names)
        self._values = np.zeros(len(names), dtype=np.float32)
        if self.mode == "per-shape":
            self._prefix = [osc_string(self.address.replace("{name}", n)) + osc_string(",f")
                            for n in names]
            self._bundle_tmpl = FloatTemplate(_bundle_parts([[p, None] for p in self._prefix]))
        else:
            self._single = osc_string(self.address) + osc_string("," + "f" * len(names))
            self._single_tmpl = FloatTemplate([self._single] + [None] * len(names))

    def messages(self, frame: Frame) -> list[bytes]:
        """The encoded OSC messages for one frame."""
        w = np.clip(frame.weights, 0.0, 1.0).astype(">f4")
        if self.mode == "single":
            return [self._single + w.tobytes()]
        raw = w.tobytes()  # big-endian; slice per value (numpy scalars would be native order)
        return [p + raw[4 * k:4 * k + 4] for k, p in enumerate(self._prefix)]

    def send(self, frame: Frame) -> None:
        if self.mode == "single" or (self.bundle and len(self._prefix) > 1):
            tmpl = self._single_tmpl if self.mode == "single" else self._bundle_tmpl
            self.target.send(tmpl.fill(clip_unit(frame.weights, self._values)))
        else:
            for m in self.messages(frame):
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
    """Live Link Face UDP packets for Unreal, one per frame (ARKit models only)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["livelink"],
                 fps: float = 60.0, subject: str = "AnyTalk", device_id: str | None = None,
                 warn: Warn = _stderr_warn):
        super().__init__(host, port, "livelink", warn)
        self.fps = float(fps)
        self.subject = subject
        self.device_id = livelink_device_id(device_id)
        self._values = np.zeros(LLF_VALUE_COUNT, dtype=np.float32)
        self._last_number = -1
        # Precomputed packet: header, then the frame number and 61 floats patched in place.
        head = livelink_packet(self.device_id, subject, 0, self.fps, self._values)
        self._buf = bytearray(head)
        self._num_at = len(head) - 4 * LLF_VALUE_COUNT - 1 - 16
        self._vals = np.frombuffer(self._buf, dtype=">f4", offset=len(head) - 4 * LLF_VALUE_COUNT)

    def bind(self, shape_names: Sequence[str]) -> None:
        """Refuse anything but the 52 ARKit shapes (that is all the protocol carries)."""
        if not is_arkit_layout(shape_names):
            raise AnyTalkError(
                f"{self.label}: Live Link Face carries the 52 ARKit blendshapes, but this model "
                f"has its own shape names ({', '.join(list(shape_names)[:4])}...); "
                "use --protocol vmc or osc for it")
        super().bind(shape_names)

    def _fill(self, frame: Frame) -> None:
        number = max(int(frame.index), self._last_number + 1)
        self._last_number = number
        struct.pack_into("!I", self._buf, self._num_at, number & 0xFFFFFFFF)
        clip_unit(frame.weights, self._values[:52])
        self._vals[:52] = self._values[:52]

    def packet(self, frame: Frame) -> bytes:
        """The encoded packet for ``frame`` (numbers forced to increase)."""
        self._fill(frame)
        return bytes(self._buf)

    def send(self, frame: Frame) -> None:
        self._fill(frame)
        self.target.send(self._buf)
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
    (:mod:`anytalk_rt.runtime.writers`: same header, timecodes and decimals). Frames
    bound to a model's own (non-ARKit) names are written in ``wav2csv``'s plain layout
    instead: ``time`` in seconds, then one column per shape name.

    Rows are appended to a temporary file next to ``path`` as frames arrive and the
    file is moved into place by :meth:`close`, so ``path`` never holds a partial
    recording; a stream that produced no frame leaves no file.
    """

    def __init__(self, path: str, fps: float):
        import os
        import tempfile
        from pathlib import Path

        from anytalk_rt.arkit import LLF_CSV_COLUMNS, LLF_SHAPE_ORDER
        from anytalk_rt.runtime.writers import DECIMALS, OutputError, llf_timecode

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
        self._llf_header = ",".join(LLF_CSV_COLUMNS)
        self._decimals = DECIMALS
        self._values = np.zeros(LLF_VALUE_COUNT, dtype=np.float64)
        self.frames = 0
        self._closed = False
        self._plain = False
        self._header_done = False

    def bind(self, shape_names: Sequence[str]) -> None:
        """ARKit frames -> Live Link Face CSV; a model's own names -> plain CSV."""
        super().bind(shape_names)
        self._plain = not is_arkit_layout(shape_names)
        if self._plain:
            self._fmt_plain = ",".join([f"%.{self._decimals}f"] * (1 + len(self.names_in)))

    def _header(self) -> None:
        self._header_done = True
        self._fh.write((",".join(["time"] + self.names_in) if self._plain else self._llf_header) + "\n")

    def send(self, frame: Frame) -> None:
        if not self._header_done:
            self._header()
        if self._plain:
            w = np.clip(np.nan_to_num(frame.weights), 0.0, 1.0).tolist()
            self._fh.write(self._fmt_plain % (max(0.0, frame.time), *w) + "\n")
            self.frames += 1
            return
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
