"""Live Link Face sink: UDP packets for Unreal (default 127.0.0.1:11111), DESIGN section 4.

``<I`` version 6, ``$`` + 36-character UUID, ``!i`` subject-name length + name,
``!II`` frame number + subframe, ``!II`` fps + denominator (:func:`livelink_rate`), ``!B`` 61, then 61 ``!f``
(52 ARKit shapes in Apple's order + 9 head/eye rotations, sent as 0). Frame numbers
are the output frame indices and always increase.
"""
from __future__ import annotations

import struct
import uuid as _uuid
from typing import Sequence

import numpy as np

from anytalk_rt.arkit import LLF_VALUE_COUNT
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.filters import clip_unit
from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS, Frame, UdpSink, Warn, require_arkit_layout, stderr_warn

LLF_VERSION = 6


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


def livelink_rate(fps: float) -> tuple[int, int]:
    """The frame rate as Live Link's rational ``(numerator, denominator)``: whole rates
    over 1, the NTSC family (23.976, 29.97, 59.94 ...) as ``n*1000/1001`` (what timecode
    receivers expect, e.g. 30000/1001), any other rate in thousandths."""
    fps = float(fps)
    if fps.is_integer():
        return int(fps), 1
    ntsc = fps * 1001 / 1000  # a whole number for the NTSC rates (29.97 -> 30)
    # 29.97 is 30000/1001 rounded to 4 digits: within 5e-4 of a whole number once scaled
    if round(ntsc) > 0 and abs(ntsc - round(ntsc)) < 5e-4:
        return int(round(ntsc)) * 1000, 1001
    return int(round(fps * 1000)), 1000


def livelink_packet(device_id: str, subject: str, frame_number: int, fps: float,
                    values61: np.ndarray, subframe: int = 0) -> bytes:
    """One Live Link Face UDP packet (layout in the module docstring)."""
    if len(device_id) != 37 or not device_id.startswith("$"):
        raise AnyTalkError("Live Link device id must be '$' + a 36-character UUID")
    name = subject.encode("utf-8")
    num, den = livelink_rate(fps)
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


class LiveLinkSink(UdpSink):
    """Live Link Face UDP packets for Unreal, one per frame (ARKit models only)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["livelink"],
                 fps: float = 60.0, subject: str = "AnyTalk", device_id: str | None = None,
                 warn: Warn = stderr_warn):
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
        require_arkit_layout(self.label, "Live Link Face", shape_names)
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
