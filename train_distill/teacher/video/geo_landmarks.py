"""Landmark vertices without a face detector: from the rig's geometry and its own motion.

For stylised and anime faces dlib finds no face in any orientation. The speech path
needs only the mouth: the 14 talk landmarks (outer lips 48-59, chin 7 and 9), the
inner-lip pair 62/66 (lip gap, rig checks, metrics) and the corners 48/54 (the feature
unit). They are found here from what the rig does:

* **Lip seam.** The opening shape is the one whose motion tears apart the most pairs of
  vertices that sit next to each other in 3D (a lip that moves against a lip that stays):
  on a closed mouth those pairs are the lip seam. Of each pair the vertex that moves more
  is on the lower lip.
* **Orientation.** Down is the axis nearest to the lower lip's motion; front is the axis
  (across it) along which the mouth sticks out of the mesh most. The remaining roll is
  taken out from the corner line. Turning is rigid, so ids and weights keep their meaning.
* **Corners** 48/54 are the seam's extreme left/right; inner lips 60-67 are seam vertices
  at the upper or lower side, the centres 62/66 on the symmetry plane (the corners' midpoint).
* **Outer lips** 49-53 / 55-59: the lips' outer border has no geometric mark, so they sit
  at the built-in head's proportions (in mouth widths from the seam) on the still
  (upper) or moving (lower) side.
* **Chin** 7/8/9: the lowest front vertex in its column that still moves with the jaw.
* **Everything else** (jaw line, brows, nose, eyes) is a placeholder at the built-in
  head's proportions around the mouth: retargeting, the rig checks and the metrics never
  read them.

The mouth landmarks are checked like the detector's (corners at the ends of the lips,
upper lip above lower, each lip landmark on its own lip); failures raise a one-line
:class:`RigError`. A rig with no shape that parts two touching surfaces is refused as
having no mouth-opening shape.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from anytalk_rt.train_distill.teacher.video.auto_landmarks import AutoLandmarks
from anytalk_rt.train_distill.teacher.video.lip_sides import (
    LipSides,
    check_landmarks,
    mouth_band,
)
from anytalk_rt.train_distill.teacher.video.render import Renderer
from anytalk_rt.train_distill.teacher.video.rig_orient import (
    MIN_TILT_DEG,
    level_eyes,
    turn_rig,
)
from scipy.spatial import cKDTree

from anytalk_rt.errors import RigError

#: Neighbours (3D) searched per vertex for the lip seam.
_K = 9
#: A pair is on the seam when closer than this many median edge lengths ...
_NEAR_EDGES = 1.5
#: ... and the opening shape moves one by this fraction of its 99th-percentile motion more.
_TEAR = 0.25
#: Least seam pairs for a shape to count as opening the lips.
_MIN_PAIRS = 4
#: Least inner-lip opening 62 -> 66 (mouth widths) of the opening shape: a jaw drop parts the
#: built-in head's lips by ~0.9; a smile, which also tears the seam, by ~0.03.
_MIN_GAP = 0.1
#: Half-width (mouth widths) of the column searched for each chin landmark.
_CHIN_COLUMN = 0.06
#: A chin vertex moves with the jaw by at least this fraction of the lower lip's motion (the
#: built-in head's chin points 7-9 move by 0.4-0.6 of it).
_CHIN_MOTION = 0.3
#: Inner-lip landmarks: iBUG id -> (side, template landmark whose x it takes).
_INNER = {60: ("upper", 60), 61: ("upper", 61), 62: ("upper", 62), 63: ("upper", 63),
          64: ("upper", 64), 65: ("lower", 65), 66: ("lower", 66), 67: ("lower", 67)}
_OUTER_UPPER = (49, 50, 51, 52, 53)
_OUTER_LOWER = (55, 56, 57, 58, 59)
_CHIN = (7, 8, 9)
#: Rolls below this (degrees) are left alone: the seam's ends mark the corners less
#: exactly than eyes mark the eye line.
MIN_ROLL_DEG = 2 * MIN_TILT_DEG


@dataclass
class LipSeam:
    """The opening shape and the vertex pairs it tears apart (upper, lower vertex ids)."""

    shape: int
    upper: np.ndarray
    lower: np.ndarray


def _seam_pairs(d: np.ndarray, nb: np.ndarray, near: np.ndarray, edge_len: float
                ) -> tuple[float, np.ndarray, np.ndarray]:
    """How much ``d`` tears close vertex pairs apart (the summed tear, in edge lengths, of
    pairs it moves apart by more than half an edge) and the (upper, lower) ids of the pairs
    it tears most (by :data:`_TEAR` of its largest tear; lower = moves more)."""
    diff = np.linalg.norm(d[nb] - d[:, None], axis=2) / edge_len
    diff = np.where(near, diff, 0.0)
    score = float(diff[diff > 0.5].sum())
    if not score > 0:
        return 0.0, np.zeros(0, np.int64), np.zeros(0, np.int64)
    i, j = np.nonzero(diff > _TEAR * np.percentile(diff[diff > 0.5], 99))
    a, b = i, nb[i, j]
    keep = a < b  # each pair once
    a, b = a[keep], b[keep]
    mag = np.linalg.norm(d, axis=1)
    swap = mag[a] > mag[b]
    return score, np.where(swap, b, a), np.where(swap, a, b)


def _no_opening(rig, n_shapes: int) -> RigError:
    return RigError(f"{rig.source or rig.rig_id}: rig has no mouth-opening shape: none of its "
                    f"{n_shapes} speech shape(s) moves one lip away from the other (no face detector "
                    "found a face, so the lips were found from the shapes' motion); add a jawOpen / "
                    "mouth-open blendshape, or give the 68 landmark vertex ids by hand "
                    "(--landmark-vertices ids.json)")


def find_lip_seam(rig, mask: np.ndarray | None = None) -> LipSeam:
    """The shape (of ``mask``) that tears touching vertex pairs apart most, and its seam.

    Raises :class:`RigError` (the rig has no mouth-opening shape) when none tears
    :data:`_MIN_PAIRS` pairs.
    """
    v = rig.neutral.astype(np.float64)
    f = rig.faces.astype(np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edge_len = float(np.median(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)))
    dist, nb = cKDTree(v).query(v, k=min(_K, len(v)))
    near = (dist < _NEAR_EDGES * edge_len) & (nb != np.arange(len(v))[:, None])
    shapes = list(range(rig.n_shapes)) if mask is None else [int(s) for s in np.flatnonzero(mask)]
    best: tuple[float, LipSeam] | None = None
    for s in shapes:
        score, up, lo = _seam_pairs(rig.deltas[s].astype(np.float64), nb, near, edge_len)
        if len(up) >= _MIN_PAIRS and (best is None or score > best[0]):
            best = (score, LipSeam(shape=s, upper=up, lower=lo))
    if best is None:
        raise _no_opening(rig, len(shapes))
    return best[1]


def _facing_rotation(rig, seam: LipSeam) -> np.ndarray:
    """Axis-aligned rotation putting the lower lip's motion down (-Y) and the mouth in front (+Z)."""
    v = rig.neutral.astype(np.float64)
    motion = rig.deltas[seam.shape][seam.lower].astype(np.float64).mean(0)
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    up = axes[np.argmax(axes @ -motion)]
    mouth = v[np.concatenate([seam.upper, seam.lower])].mean(0) - (v.min(0) + v.max(0)) / 2
    across = axes[np.abs(axes @ up) < 0.5]
    fwd = across[np.argmax(across @ mouth)]
    return np.stack([np.cross(up, fwd), up, fwd])


def _template(size: int) -> np.ndarray:
    """(68,2) the built-in head's hand-assigned landmarks, in mouth widths from its mouth
    centre (x right, y down): the proportions used where geometry says nothing."""
    from anytalk_rt.builtin import builtin_rig

    b = builtin_rig()
    px = Renderer(b, size=size).project(b.neutral[b.landmark_vertices].astype(np.float64))
    centre = (px[48] + px[54]) / 2
    return (px - centre) / float(np.linalg.norm(px[54] - px[48]))


def _nearest(pool: np.ndarray, xy: np.ndarray, target: np.ndarray) -> int:
    return int(pool[np.argmin(np.linalg.norm(xy[pool] - target, axis=1))])


def _assign(rig, seam: LipSeam, size: int):
    """``(ids, targets, renderer, lip sides)``: 68 vertex ids and their targets (pixels) on a
    rig already facing the camera."""
    r = Renderer(rig, size=size)
    v = rig.neutral.astype(np.float64)
    xy = r.project(v)
    visible = r.visible_vertices()
    down = r.project(v + rig.deltas[seam.shape].astype(np.float64))[:, 1] - xy[:, 1]
    upper, lower = np.unique(seam.upper), np.unique(seam.lower)
    both = np.unique(np.concatenate([upper, lower]))
    front = both[visible[both]] if visible[both].any() else both
    ids = np.zeros(68, np.int64)
    ids[48], ids[54] = front[np.argmin(xy[front, 0])], front[np.argmax(xy[front, 0])]
    w = float(np.linalg.norm(xy[ids[54]] - xy[ids[48]]))
    if not w > 0:
        raise RigError(f"{rig.source or rig.rig_id}: the geometric landmark fallback finds a mouth "
                       "with no width; give the 68 landmark vertex ids by hand (--landmark-vertices ids.json)")
    xc = float(xy[ids[[48, 54]], 0].mean())
    seam_y = float(np.median(xy[front[np.abs(xy[front, 0] - xc) < 0.15 * w], 1])) if np.any(
        np.abs(xy[front, 0] - xc) < 0.15 * w) else float(xy[ids[[48, 54]], 1].mean())
    target = np.array([xc, seam_y]) + _template(size) * w
    side_pool = {"upper": upper, "lower": lower}
    for k, (side, _) in _INNER.items():
        pool = side_pool[side]
        pool_front = pool[visible[pool]] if visible[pool].any() else pool
        # inner lips lie on the seam: match the template's x, the seam's own y
        ids[k] = _nearest(pool_front, xy, np.array([target[k, 0], seam_y]))
    vis_ids = np.flatnonzero(visible)
    # The outer lips take the side the plausibility check will judge them by.
    guess = target.copy()
    guess[list(_INNER) + [48, 54]] = xy[ids[list(_INNER) + [48, 54]]]
    band = mouth_band(xy, guess)
    lo, hi = np.percentile(down[band], [5, 95]) if band.any() else (0.0, float(down[ids[66]]))
    sides = LipSides(shape=seam.shape, separation=float(hi - lo) / w, down_px=down,
                     lower=down > lo + 0.5 * (hi - lo))
    lower_side = sides.lower
    still, moving = vis_ids[~lower_side[vis_ids]], vis_ids[lower_side[vis_ids]]
    for group, pool in ((_OUTER_UPPER, still), (_OUTER_LOWER, moving)):
        for k in group:
            ids[k] = _nearest(pool if len(pool) else vis_ids, xy, target[k])
    for k in _CHIN:
        col = vis_ids[(np.abs(xy[vis_ids, 0] - target[k, 0]) < _CHIN_COLUMN * w)
                      & (xy[vis_ids, 1] > seam_y) & (down[vis_ids] >= _CHIN_MOTION * down[ids[66]])]
        ids[k] = col[np.argmax(xy[col, 1])] if len(col) else _nearest(vis_ids, xy, target[k])
    rest = [k for k in range(68) if k < 48 and k not in _CHIN]
    for k in rest:
        ids[k] = _nearest(vis_ids, xy, target[k])
    return ids, target, r, sides


def geometric_landmarks(rig, mask: np.ndarray | None = None, size: int = 512):
    """``(rig turned to face the camera, its AutoLandmarks, whether it was turned)`` without a detector.

    ``mask`` limits the shapes considered as the opening shape (the speech shapes).
    Raises a one-line :class:`RigError` when no shape opens the lips or the mouth
    landmarks are implausible.
    """
    seam = find_lip_seam(rig, mask)
    rot = _facing_rotation(rig, seam)
    turned = not np.allclose(rot, np.eye(3))
    if turned:
        rig = turn_rig(rig, rot)
    ids, target, r, sides = _assign(rig, seam, size)
    for k in range(3):  # the seam's ends find the corners better once the mouth is nearly level
        v = rig.neutral.astype(np.float64)
        level = level_eyes((v[ids[54]] - v[ids[48]]) * (1.0, 1.0, 0.0))
        angle = np.degrees(np.arccos(np.clip((np.trace(level) - 1.0) / 2.0, -1.0, 1.0)))
        if angle < (MIN_ROLL_DEG if k == 0 else 1.0):
            break
        rig, turned = turn_rig(rig, level), True
        ids, target, r, sides = _assign(rig, seam, size)
    xy = r.project(rig.neutral.astype(np.float64))
    w = float(np.linalg.norm(xy[ids[54]] - xy[ids[48]]))
    if (sides.down_px[ids[66]] - sides.down_px[ids[62]]) / w < _MIN_GAP:  # it tears, but does not open
        raise _no_opening(rig, rig.n_shapes if mask is None else int(np.count_nonzero(mask)))
    check_landmarks(rig.source or rig.rig_id, xy[ids], sides, ids, mouth_only=True)
    return rig, AutoLandmarks(ids=ids, detected_px=target, vertex_px=xy[ids],
                              ray_hit=np.zeros(68, bool), size=r.size,
                              lip_shape=sides.shape), turned
