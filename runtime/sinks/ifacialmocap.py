"""iFacialMocap sink: the iPhone app's UDP text stream, which VSeeFace, VNyan, Warudo and
other receivers accept (default 127.0.0.1:49983).

One datagram per frame, UTF-8 text (format described at ifacialmocap.com/for-developer):
``name-value|name-value|...|=head#rx,ry,rz,px,py,pz|rightEye#rx,ry,rz|leftEye#rx,ry,rz|``.
Shape names are the 52 ARKit names with the side written ``_L``/``_R``
(``mouthSmile_L``, ``eyeBlink_R``); values are whole numbers 0..100 (our weights x 100,
rounded). Angles are degrees. Speech carries no head or gaze, so the head and eye
transforms are sent as zeros (the receiver's own tracker, if any, keeps the head).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS, Frame, UdpSink, Warn, require_arkit_layout, stderr_warn

#: Head (Euler X/Y/Z in degrees, position X/Y/Z) and eye (Euler X/Y/Z) transforms: neutral.
TRANSFORM_TAIL = "=head#0,0,0,0,0,0|rightEye#0,0,0|leftEye#0,0,0|"


def ifm_name(arkit_name: str) -> str:
    """``mouthSmileLeft`` -> ``mouthSmile_L`` (iFacialMocap's spelling of the side)."""
    for side, tag in (("Left", "_L"), ("Right", "_R")):
        if arkit_name.endswith(side):
            return arkit_name[:-len(side)] + tag
    return arkit_name


#: The 52 names in the order they are sent (Apple's order).
IFM_NAMES: tuple[str, ...] = tuple(ifm_name(n) for n in ARKIT_52)


def ifm_values(weights: np.ndarray) -> np.ndarray:
    """Weights 0..1 -> the protocol's whole numbers 0..100 (clipped, rounded half up)."""
    w = np.asarray(weights, dtype=np.float32)
    return np.floor(np.clip(w, 0.0, 1.0) * 100.0 + 0.5).astype(np.int64)


class IFacialMocapSink(UdpSink):
    """iFacialMocap UDP text, one datagram per frame (ARKit models only)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["ifacialmocap"],
                 warn: Warn = stderr_warn):
        super().__init__(host, port, "ifacialmocap", warn)
        # Everything but the numbers is constant: one %-template filled per frame.
        self._template = "|".join(f"{n}-%d" for n in IFM_NAMES) + "|" + TRANSFORM_TAIL

    def bind(self, shape_names: Sequence[str]) -> None:
        """Refuse anything but the 52 ARKit shapes (that is all the protocol carries)."""
        require_arkit_layout(self.label, "iFacialMocap", shape_names)
        super().bind(shape_names)

    def packet(self, frame: Frame) -> bytes:
        """The encoded datagram for ``frame``."""
        return (self._template % tuple(ifm_values(frame.weights).tolist())).encode("ascii")

    def send(self, frame: Frame) -> None:
        self.target.send(self.packet(frame))
        self.frames += 1
