"""Expression-invariant landmarks and frame-to-neutral homographies (AnyTalk step 4).

A talking-head video moves the head as well as the mouth. AnyTalk removes the head
motion by mapping each frame's landmarks onto the neutral render with a homography
estimated only from landmarks that expressions barely move: the 68 landmarks are
ranked by their mean displacement over single-blendshape activations of the rig and
the most expression-variant half is dropped (:func:`stable_landmarks`).

OpenCV is imported lazily (it is an optional dependency of the ``teacher`` extra).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anytalk_rt.errors import AnyTalkError, require
from anytalk_rt.landmarks import N_LANDMARKS


@dataclass
class HomographyResult:
    """Per-frame homographies from a frame's landmarks to the neutral view.

    Attributes:
        H: (F, 3, 3) float64 homographies, normalised so ``H[:, 2, 2] == 1``.
        n_interpolated: frames whose homography could not be estimated (no result,
            non-finite, fewer than 4 valid points) and were filled from neighbours.
        valid: (F,) bool, True where the homography was estimated from the frame itself.
    """

    H: np.ndarray
    n_interpolated: int
    valid: np.ndarray


def landmark_displacement(rl) -> np.ndarray:
    """(68,) mean pixel displacement of each landmark over single-shape activations
    (each shape alone at weight 1), over the shapes that move any landmark."""
    disp = np.linalg.norm(rl.basis, axis=2)  # (N, 68)
    moving = disp.max(axis=1) > 0
    if not moving.any():
        raise AnyTalkError("no blendshape moves any landmark: cannot rank expression-invariant landmarks")
    return disp[moving].mean(axis=0)


def stable_landmarks(rl, keep: float = 0.5) -> np.ndarray:
    """Sorted ids of the ``keep`` fraction of the 68 landmarks that expressions move least.

    ``rl`` is a :class:`anytalk_rt.landmarks.RigLandmarks`. At least 4 are kept (a
    homography needs 4 points). Ties keep the lower id.
    """
    if not 0 < keep <= 1:
        raise AnyTalkError(f"keep must be a fraction in (0, 1], got {keep}")
    disp = landmark_displacement(rl)
    n_keep = max(4, int(np.ceil(keep * N_LANDMARKS)))
    order = np.argsort(disp, kind="stable")
    return np.sort(order[:n_keep]).astype(np.int64)


def _normalise(H: np.ndarray | None) -> np.ndarray | None:
    if H is None:
        return None
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return None
    H = H / H[2, 2]
    if not np.all(np.isfinite(H)) or abs(np.linalg.det(H[:2, :2])) < 1e-9:
        return None
    return H


def estimate_homographies(lm: np.ndarray, neutral: np.ndarray, ids, *,
                          reproj_threshold_px: float = 3.0, confidence: float = 0.999,
                          max_iters: int = 2000, seed: int = 0) -> HomographyResult:
    """Per-frame homography mapping frame landmarks ``lm[f, ids]`` onto ``neutral[ids]``.

    ``lm`` is (F, 68, 2) pixels (NaN marks a missing point), ``neutral`` (68, 2).
    Uses ``cv2.findHomography`` with ``cv2.USAC_MAGSAC``. Frames where it fails are
    filled by interpolating the neighbouring frames' homographies element-wise (the
    nearest one at the clip ends, identity if no frame succeeded) and counted.
    """
    lm = np.asarray(lm, dtype=np.float64)
    neutral = np.asarray(neutral, dtype=np.float64)
    ids = np.asarray(ids, dtype=np.int64)
    if lm.ndim != 3 or lm.shape[1:] != (N_LANDMARKS, 2):
        raise AnyTalkError(f"frame landmarks must be (frames, 68, 2), got {lm.shape}")
    if neutral.shape != (N_LANDMARKS, 2) or not np.all(np.isfinite(neutral)):
        raise AnyTalkError(f"neutral landmarks must be finite (68, 2), got {neutral.shape}")
    if ids.ndim != 1 or len(ids) < 4 or ids.min() < 0 or ids.max() >= N_LANDMARKS:
        raise AnyTalkError("homography landmark ids must be at least 4 ids in 0..67")
    cv2 = require("cv2", "teacher")
    F = len(lm)
    H = np.zeros((F, 3, 3))
    valid = np.zeros(F, dtype=bool)
    dst_all = neutral[ids]
    for f in range(F):
        src = lm[f, ids]
        ok = np.all(np.isfinite(src), axis=1)
        if ok.sum() < 4:
            continue
        cv2.setRNGSeed(seed + f)  # USAC samples randomly: keep results reproducible
        try:
            Hf, _ = cv2.findHomography(src[ok].astype(np.float32), dst_all[ok].astype(np.float32),
                                       cv2.USAC_MAGSAC, reproj_threshold_px,
                                       maxIters=max_iters, confidence=confidence)
        except cv2.error:
            Hf = None
        Hf = _normalise(Hf)
        if Hf is not None:
            H[f] = Hf
            valid[f] = True
    n_bad = int(F - valid.sum())
    if n_bad:
        _fill(H, valid)
    return HomographyResult(H=H, n_interpolated=n_bad, valid=valid)


def _fill(H: np.ndarray, valid: np.ndarray) -> None:
    """Interpolate missing homographies in place from the valid ones."""
    if not valid.any():
        H[:] = np.eye(3)
        return
    t = np.arange(len(H))
    good = np.flatnonzero(valid)
    flat = H.reshape(len(H), 9)
    for k in range(9):
        flat[~valid, k] = np.interp(t[~valid], good, flat[good, k])


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply homographies to points: H (3,3) with pts (..., 2), or H (F,3,3) with
    pts (F, K, 2). Returns float64 points of the same shape."""
    H = np.asarray(H, dtype=np.float64)
    p = np.asarray(pts, dtype=np.float64)
    if p.shape[-1] != 2:
        raise AnyTalkError(f"points must end in a dimension of 2, got {p.shape}")
    if H.shape == (3, 3):
        hom = p @ H[:, :2].T + H[:, 2]
    elif H.ndim == 3 and H.shape[1:] == (3, 3) and p.ndim == 3 and len(p) == len(H):
        hom = np.einsum("fkj,fij->fki", p, H[:, :, :2]) + H[:, None, :, 2]
    else:
        raise AnyTalkError(f"cannot apply homographies of shape {H.shape} to points of shape {p.shape}")
    return hom[..., :2] / hom[..., 2:3]
