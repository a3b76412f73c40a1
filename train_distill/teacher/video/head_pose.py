"""Undo head motion with the rig's own 3D landmarks: a per-frame affine camera, not a homography.

A homography maps one plane onto another; a face is not flat, so under yaw or pitch
it moves the lips (which sit in front of the jaw line and behind the nose tip) by
the parallax between them and the plane it fitted, and that error is as large as
speech's own lip motion at 10 degrees. The rig knows where its landmarks are in 3D:
per frame, an affine camera ``px = A @ X + b`` (2x3 plus a shift: rotation, scale and
translation under the rig's orthographic/weak-perspective view) is fitted to the
stable landmarks, and each landmark's offset from where that camera puts its neutral
3D point is taken back to the frontal view through the camera's in-plane part
(expression moves lips mostly in the face plane).

The detector does not put its points exactly on the rig's landmark vertices: its
neutral-render points are lifted onto 3D points beside the vertices (same depth), so
the fit and the features share the detector's own constant bias, which then cancels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FrontalResult:
    """Landmarks mapped to the neutral frontal view.

    Attributes:
        frontal: (F,68,2) landmarks as the frontal camera would see them.
        residual: (F,) mean distance of the stable landmarks from the neutral, pixels.
    """

    frontal: np.ndarray
    residual: np.ndarray


def detector_points_3d(rl, neutral_px: np.ndarray) -> np.ndarray:
    """(68,3) 3D points under the detector's neutral landmarks, at the rig vertices' depths."""
    from anytalk_rt.landmarks import require_landmarks

    X = rl.rig.neutral[require_landmarks(rl.rig)].astype(np.float64)
    M, _ = rl.camera.linear_ortho()
    dxy = np.linalg.solve(M[:, :2], (np.asarray(neutral_px, np.float64) - rl.base).T).T
    return X + np.concatenate([dxy, np.zeros((len(X), 1))], axis=1)


def frontalize(lm: np.ndarray, rl, neutral_px: np.ndarray, stable_ids) -> FrontalResult:
    """Map (F,68,2) detected landmarks onto the frontal view of ``rl``'s camera.

    ``neutral_px`` are the detector's landmarks on the neutral frontal render and
    ``stable_ids`` the landmarks expressions barely move (they fix the camera).
    """
    lm = np.asarray(lm, np.float64)
    neutral_px = np.asarray(neutral_px, np.float64)
    X = detector_points_3d(rl, neutral_px)
    M, _ = rl.camera.linear_ortho()
    ids = np.asarray(stable_ids, np.int64)
    design = np.concatenate([X[ids], np.ones((len(ids), 1))], axis=1)  # (k,4)
    pinv = np.linalg.pinv(design)  # (4,k): the same least squares for every frame
    P = np.einsum("ak,fkc->fac", pinv, lm[:, ids])  # (F,4,2): rows A.T (3) and b (1)
    A = np.transpose(P[:, :3], (0, 2, 1))  # (F,2,3)
    b = P[:, 3]  # (F,2)
    pred = np.einsum("fcd,jd->fjc", A, X) + b[:, None]  # neutral points under each frame's camera
    dxy = np.linalg.solve(A[:, :, :2], np.transpose(lm - pred, (0, 2, 1)))  # (F,2,68) in-plane offsets
    frontal = neutral_px[None] + np.einsum("cd,fdj->fjc", M[:, :2], dxy)
    resid = np.linalg.norm(frontal[:, ids] - neutral_px[ids], axis=2).mean(axis=1)
    return FrontalResult(frontal=frontal, residual=resid)
