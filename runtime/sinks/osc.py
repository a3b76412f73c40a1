"""Plain OSC sink and the OSC encoding every OSC-based sink uses (VMC too).

OSC messages are encoded here (a few cached byte prefixes per shape and one
``struct.pack`` per value) because python-osc's builder costs several percent of a core
at 60 fps x 60 shapes; the tests decode every packet with python-osc's parser.

**Plain OSC**: ``osc_mode="per-shape"`` sends ``<address with {name}> ,f value`` per
ARKit shape (camelCase name, default ``/anytalk/{name}``); ``"single"`` sends one
message ``/anytalk/weights`` with 52 floats in Apple's ARKit order.
"""
from __future__ import annotations

import struct
from typing import Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.filters import clip_unit
from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS, Frame, UdpSink, Warn, stderr_warn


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
        # The same datagram as one struct.pack of (constant run, float, ...): what
        # :meth:`pack` fills from a list of Python floats.
        merged: list[bytes | None] = []
        for p in parts:
            if p is not None and merged and merged[-1] is not None:
                merged[-1] += p
            elif p is None or p:
                merged.append(p)
        self._struct = struct.Struct(">" + "".join("f" if p is None else f"{len(p)}s" for p in merged))
        self._args = [0.0 if p is None else bytes(p) for p in merged]
        slots = [i for i, p in enumerate(merged) if p is None]
        step = slots[1] - slots[0] if len(slots) > 1 else 1
        # floats at evenly spaced places (every other one, or all in a row): one list slice
        even = bool(slots) and slots == list(range(slots[0], slots[-1] + 1, step))
        self._slots = slice(slots[0], slots[-1] + 1, step) if even else slots

    def fill(self, values: np.ndarray) -> memoryview:
        """Patch ``values`` (n,) in; returns a view of the datagram (valid until the next fill)."""
        self._be[:] = values
        self.buf[self._pos] = self._be.view(np.uint8)
        return memoryview(self.buf)

    def pack(self, values: list[float]) -> bytes:
        """The datagram for ``values`` (n Python floats, float32 on the wire as in
        :meth:`fill`; the same bytes): no numpy call, which costs tens of µs for each
        distinct routine the first time after the live loop's sleep (fill's scatter)."""
        args, slots = self._args, self._slots
        if type(slots) is slice:
            args[slots] = values
        else:
            for i, v in zip(slots, values):
                args[i] = v
        return self._struct.pack(*args)


def bundle_parts(messages: Sequence[Sequence[bytes | None]]) -> list[bytes | None]:
    """Template parts of an OSC bundle (time tag 1) of messages given as template parts."""
    parts: list[bytes | None] = [b"#bundle\0", struct.pack(">Q", 1)]
    for m in messages:
        size = sum(4 if p is None else len(p) for p in m)
        parts.append(struct.pack(">i", size))
        parts.extend(m)
    return parts


class OscSink(UdpSink):
    """Plain OSC: one address per shape (``{name}`` template) or one message with all."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["osc"],
                 mode: str = "per-shape", address: str | None = None,
                 bundle: bool = False, warn: Warn = stderr_warn):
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
            self._bundle_tmpl = FloatTemplate(bundle_parts([[p, None] for p in self._prefix]))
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
