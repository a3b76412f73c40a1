"""Frontal cameras fitted to a face and projection of vertices to pixels.

Pixel coordinates have the origin at the image's top-left corner, x to the right and
y downwards (image convention). The world is Y-up with +Z towards the viewer.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A frontal camera looking down -Z at ``center``.

    Attributes:
        kind: ``"ortho"`` or ``"perspective"``.
        width, height: image size in pixels.
        center: (3,) world point that maps to the image centre.
        scale: orthographic pixels per world unit (ortho only).
        focal: focal length in pixels (perspective only).
        distance: eye distance from ``center`` along +Z (perspective only).
    """

    kind: str
    width: int
    height: int
    center: tuple[float, float, float]
    scale: float = 1.0
    focal: float = 0.0
    distance: float = 0.0

    @classmethod
    def fit_orthographic(cls, points: np.ndarray, size: int | tuple[int, int] = 512,
                         fill: float = 0.8) -> "Camera":
        """Orthographic camera whose view holds ``points``' X/Y box at ``fill`` of the image."""
        w, h = (size, size) if isinstance(size, int) else size
        p = np.asarray(points, np.float64).reshape(-1, 3)
        lo, hi = p.min(0), p.max(0)
        ext = max(hi[0] - lo[0], hi[1] - lo[1], 1e-9)
        c = (lo + hi) / 2
        return cls("ortho", int(w), int(h), (float(c[0]), float(c[1]), float(c[2])),
                   scale=float(fill * min(w, h) / ext))

    @classmethod
    def fit_perspective(cls, points: np.ndarray, size: int | tuple[int, int] = 512,
                        fill: float = 0.8, fov_deg: float = 20.0) -> "Camera":
        """Perspective camera with vertical field of view ``fov_deg`` framing ``points``."""
        w, h = (size, size) if isinstance(size, int) else size
        p = np.asarray(points, np.float64).reshape(-1, 3)
        lo, hi = p.min(0), p.max(0)
        ext = max(hi[0] - lo[0], hi[1] - lo[1], 1e-9)
        c = (lo + hi) / 2
        focal = 0.5 * min(w, h) / np.tan(np.radians(fov_deg) / 2)
        # Distance so that the extent covers `fill` of the image at the front of the box.
        distance = focal * ext / (fill * min(w, h)) + (hi[2] - c[2])
        return cls("perspective", int(w), int(h), (float(c[0]), float(c[1]), float(c[2])),
                   focal=float(focal), distance=float(distance))

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project (..., 3) world points to (..., 2) pixel coordinates."""
        p = np.asarray(points, np.float64)
        rel = p - np.asarray(self.center)
        if self.kind == "ortho":
            s = self.scale
            x, y = rel[..., 0] * s, rel[..., 1] * s
        elif self.kind == "perspective":
            z = self.distance - rel[..., 2]  # depth from the eye along -Z
            x, y = self.focal * rel[..., 0] / z, self.focal * rel[..., 1] / z
        else:
            raise ValueError(f"unknown camera kind {self.kind!r}")
        return np.stack([x + self.width / 2.0, self.height / 2.0 - y], axis=-1)

    def linear_ortho(self) -> tuple[np.ndarray, np.ndarray]:
        """(2,3) matrix M and (2,) offset o with ``project(p) == p @ M.T + o`` (ortho only)."""
        if self.kind != "ortho":
            raise ValueError("only an orthographic camera is linear")
        s = self.scale
        M = np.array([[s, 0.0, 0.0], [0.0, -s, 0.0]])
        c = np.asarray(self.center)
        o = np.array([self.width / 2.0 - s * c[0], self.height / 2.0 + s * c[1]])
        return M, o
