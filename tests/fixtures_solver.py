"""Fixtures of the solver area: a small synthetic ARKit-named rig with landmark ids.

``synthetic_rig(seed)`` builds a face-like point cloud whose first 68 vertices sit on an
iBUG-68 layout, plus random extra vertices, and gives every ARKit shape a smooth
random displacement field (a few Gaussian bumps near the part of the face the shape
belongs to). Other areas may reuse ``synthetic_rig`` / the ``synth_rig`` fixture when
they need a rig that loads instantly.
"""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.rig import Rig


def _ibug_layout() -> np.ndarray:
    """(68, 2) face-like iBUG-68 positions, world units, y up, mouth centre at (0, -0.45)."""
    p = np.zeros((68, 2))
    t = np.linspace(np.pi * 1.05, np.pi * 1.95, 17)  # jaw: ear to ear under the chin
    p[0:17] = np.c_[1.0 * np.cos(t), 0.2 + 1.1 * np.sin(t)]
    p[17:22] = np.c_[np.linspace(-0.8, -0.2, 5), 0.6 + 0.05 * np.sin(np.linspace(0, np.pi, 5))]
    p[22:27] = np.c_[np.linspace(0.2, 0.8, 5), 0.6 + 0.05 * np.sin(np.linspace(0, np.pi, 5))]
    p[27:31] = np.c_[np.zeros(4), np.linspace(0.4, 0.0, 4)]
    p[31:36] = np.c_[np.linspace(-0.2, 0.2, 5), np.full(5, -0.1)]
    for c, s in ((36, -0.45), (42, 0.45)):
        a = np.pi - np.arange(6) * np.pi / 3
        p[c:c + 6] = np.c_[s + 0.15 * np.cos(a), 0.35 + 0.06 * np.sin(a)]
    a = np.pi - np.arange(12) * np.pi / 6  # 48 corner, 51 top centre, 54 corner, 57 bottom
    p[48:60] = np.c_[0.35 * np.cos(a), -0.45 + 0.15 * np.sin(a)]
    a = np.pi - np.arange(8) * np.pi / 4  # 60 corner, 62 top, 64 corner, 66 bottom
    p[60:68] = np.c_[0.25 * np.cos(a), -0.45 + 0.05 * np.sin(a)]
    return p


def synthetic_rig(seed: int = 0, n_extra: int = 200, scale: float = 1.0) -> Rig:
    """A small random ARKit-named rig (52 shapes, ``tongueOut`` moves nothing)."""
    rng = np.random.default_rng(seed)
    lm = _ibug_layout()
    extra = rng.uniform([-1, -1.1], [1, 0.8], size=(n_extra, 2))
    xy = np.r_[lm, extra]
    z = 0.3 * np.exp(-(xy ** 2).sum(1))  # a gentle dome so z is not constant
    neutral = np.c_[xy, z] * scale
    deltas = np.zeros((52, len(xy), 3))
    for i, name in enumerate(ARKIT_52):
        if name == "tongueOut":
            continue
        if name.startswith(("jaw", "mouth", "cheek")):
            centre, spread = np.array([0.0, -0.55]), np.array([0.3, 0.15])
        elif name.startswith("nose"):
            centre, spread = np.array([0.0, 0.0]), np.array([0.3, 0.2])
        else:
            centre, spread = np.array([0.0, 0.45]), np.array([0.7, 0.2])
        field = np.zeros((len(xy), 3))
        for _ in range(3):
            c = centre + rng.normal(size=2) * spread
            r = rng.uniform(0.1, 0.25)
            amp = rng.normal(size=3) * np.array([0.06, 0.06, 0.02])
            field += np.exp(-((xy - c) ** 2).sum(1) / (2 * r * r))[:, None] * amp
        if name == "jawOpen":  # a real opening: lower lip and chin drop
            field[:, 1] -= 0.25 * np.clip(-(xy[:, 1] + 0.45) / 0.6 + 0.15, 0, 1)
        deltas[i] = field * scale
    faces = np.array([[0, 1, 2]], dtype=np.int32)
    return Rig(neutral=neutral, deltas=deltas, names=list(ARKIT_52), faces=faces,
               landmark_vertices=np.arange(68), rig_id=f"synthetic{seed}", source="synthetic")


@pytest.fixture(scope="session")
def synth_rig() -> Rig:
    """A synthetic ARKit-named rig (seed 0) that builds in milliseconds."""
    return synthetic_rig(0)
