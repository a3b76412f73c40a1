"""VRM0 presets from ARKit weights: what a VMC sink sends for ``A I U E O`` and the blinks.

:func:`vrm0_presets`, with
``open = clip((jawOpen - mouthClose) / 0.6)`` (the lips' real opening: on ARKit rigs
mouthClose cancels the jaw; 0.6 jawOpen counts as a fully open "A"),
``round = max(mouthFunnel, mouthPucker)`` and
``wide = max(mean(mouthStretchL/R), mean(mouthSmileL/R))``::

    A = open * (1 - round) * (1 - wide)     E = open * (1 - round) * wide
    I = (1 - open) * (1 - round) * wide     O = open * round
    U = (1 - open) * round                  Blink_L = eyeBlinkLeft, Blink_R = eyeBlinkRight
    Joy = Angry = Sorrow = Fun = 0

The five vowels sum to at most 1 and are all 0 for a neutral face. Output order:
:data:`anytalk_rt.vrm_names.VMC_PRESETS`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52

#: jawOpen (minus mouthClose) that counts as a fully open "A".
VRM_OPEN_FULL = 0.6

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
    """The 11 VRM0 preset weights (:data:`~anytalk_rt.vrm_names.VMC_PRESETS` order) from
    52 ARKit weights."""
    return np.asarray(vrm0_presets_list(np.asarray(arkit_w, dtype=np.float64).tolist()),
                      dtype=np.float32)
