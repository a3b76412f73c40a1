"""Which lip a vertex belongs to, from the rig's own mouth-opening motion, and the
plausibility check of automatically assigned landmark vertices.

On a closed-mouth neutral the upper and lower lips touch: the detector's inner-lip
points 62 (upper) and 66 (lower) fall on the same seam and a ray from each hits the
same, front-most lip. The rig itself says which lip is which: the shape that most
separates the lips around the mouth (a jaw drop, a lower-lip drop, an upper-lip raise)
moves one lip and not the other. Vertices are split by how far that shape moves them
down on screen; upper-lip landmarks take the nearest vertex of the still side, lower-lip
landmarks the nearest vertex of the moving side. Shapes are found by what they do, not
by name, so renamed rigs work the same.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.landmarks import MOUTH_CORNERS

#: iBUG landmarks on the upper lip (outer 49-53, inner 61-63) and on the lower lip.
UPPER_LIP: tuple[int, ...] = (49, 50, 51, 52, 53, 61, 62, 63)
LOWER_LIP: tuple[int, ...] = (55, 56, 57, 58, 59, 65, 66, 67)
#: Least lip separation (mouth widths, at weight 1) for a shape to count as opening the lips.
MIN_SEPARATION = 0.02
#: Margin (mouth widths) around the detected lips that makes the mouth band.
_BAND_MARGIN = 0.1
#: Slack (mouth widths) of the ordering checks: lip seams and corners are not exact.
_SLACK = 0.05


@dataclass
class LipSides:
    """The rig's lip-separating shape and the side of every vertex.

    Attributes:
        shape: index of the shape that most separates the lips.
        separation: how much it separates them at weight 1 (mouth widths).
        down_px: (V,) how far that shape moves each vertex down on screen (pixels).
        lower: (V,) bool, True for vertices on the moving (lower-lip / jaw) side.
    """

    shape: int
    separation: float
    down_px: np.ndarray
    lower: np.ndarray


def mouth_width_px(det: np.ndarray) -> float:
    """Distance between the detected outer mouth corners (pixels)."""
    a, b = MOUTH_CORNERS
    return float(np.linalg.norm(np.asarray(det[b]) - np.asarray(det[a])))


def mouth_band(xy: np.ndarray, det: np.ndarray) -> np.ndarray:
    """(V,) bool: vertices whose neutral projection lies in the detected lips' box (plus margin)."""
    m = _BAND_MARGIN * mouth_width_px(det)
    lips = np.asarray(det[48:68], np.float64)
    lo, hi = lips.min(0) - m, lips.max(0) + m
    return np.all((xy >= lo) & (xy <= hi), axis=1)


def find_lip_sides(rig, project, det: np.ndarray) -> LipSides | None:
    """The shape that most separates the lips around the detected mouth, and the vertex sides.

    ``project`` maps (V,3) world points to (V,2) pixels (the renderer's camera). The
    separation of a shape is the spread (5th to 95th percentile) of the downward screen
    motion of the mouth band's vertices: a lip that moves against a lip that stays.
    Returns None when no shape separates the lips by :data:`MIN_SEPARATION`.
    """
    v = rig.neutral.astype(np.float64)
    xy = project(v)
    band = mouth_band(xy, det)
    w = mouth_width_px(det)
    if band.sum() < 4 or not w > 0:
        return None
    best: tuple[float, int, np.ndarray] | None = None
    for s in range(rig.n_shapes):
        d = rig.deltas[s].astype(np.float64)
        if not np.any(d[band]):
            continue
        down = project(v + d)[:, 1] - xy[:, 1]
        lo, hi = np.percentile(down[band], [5, 95])
        sep = float(hi - lo) / w
        if best is None or sep > best[0]:
            best = (sep, s, down)
    if best is None or best[0] < MIN_SEPARATION:
        return None
    sep, s, down = best
    lo, hi = np.percentile(down[band], [5, 95])
    return LipSides(shape=s, separation=sep, down_px=down, lower=down > lo + 0.5 * (hi - lo))


def put_lips_on_sides(ids: np.ndarray, det: np.ndarray, xy: np.ndarray, visible: np.ndarray,
                      sides: LipSides) -> np.ndarray:
    """``ids`` with every upper-lip landmark on the still side and every lower-lip one on the
    moving side: a vertex on the wrong lip is replaced by the nearest (on screen) vertex of
    the right lip, preferring vertices the neutral view shows."""
    out = np.asarray(ids, np.int64).copy()
    for group, want_lower in ((UPPER_LIP, False), (LOWER_LIP, True)):
        side = sides.lower if want_lower else ~sides.lower
        pool = np.flatnonzero(side & visible)
        if pool.size == 0:
            pool = np.flatnonzero(side)
        if pool.size == 0:
            continue
        for k in group:
            if bool(sides.lower[out[k]]) != want_lower:
                out[k] = pool[np.argmin(np.linalg.norm(xy[pool] - det[k], axis=1))]
    return out


def landmark_problems(px: np.ndarray, sides: LipSides | None = None,
                      ids: np.ndarray | None = None, mouth_only: bool = False) -> list[str]:
    """What is implausible about 68 landmark positions ``px`` (pixels, y down); [] when none.

    Checks left/right order, top-to-bottom order, the mouth corners at the ends of the
    lips and, given the lip sides and the vertex ``ids``, that the lips sit on their lips.
    ``mouth_only`` keeps the checks of the lips and chin (for assignments whose eyes,
    brows and nose are placeholders).
    """
    p = np.asarray(px, np.float64)
    w = float(np.linalg.norm(p[54] - p[48]))
    if not w > 0:
        return ["mouth corners 48 and 54 on the same point"]
    tol = _SLACK * w
    out = []
    lr = [p[48, 0] < p[54, 0]] + ([] if mouth_only else [p[36:42, 0].mean() < p[42:48, 0].mean(),
                                                         p[0, 0] < p[16, 0]])
    if not all(lr):
        out.append("left and right swapped (eyes, mouth corners or jaw ends in mirrored order)")
    order = ([] if mouth_only else [p[17:27, 1].mean(), p[36:48, 1].mean(), p[30, 1]]) + [p[51, 1], p[57, 1], p[8, 1]]
    if not all(a < b for a, b in pairwise(order)):
        out.append("not brows above eyes above nose above lips above chin")
    lips_x = p[48:68, 0]
    if p[48, 0] > lips_x.min() + tol or p[54, 0] < lips_x.max() - tol:
        out.append("mouth corners 48/54 are not the ends of the lips")
    if p[62, 1] > p[66, 1] + tol or p[51, 1] > p[57, 1]:
        out.append("upper lip below the lower lip")
    if sides is not None and ids is not None:
        ids = np.asarray(ids, np.int64)
        wrong = ([k for k in UPPER_LIP if sides.lower[ids[k]]]
                 + [k for k in LOWER_LIP if not sides.lower[ids[k]]])
        if wrong:
            out.append(f"lip landmark(s) {', '.join(map(str, wrong))} on the wrong lip")
        gap = (sides.down_px[ids[66]] - sides.down_px[ids[62]]) / w
        if gap < MIN_SEPARATION:
            out.append(f"inner lips 62/66 do not part when the lips open ({gap:.3f} mouth widths)")
    return out


def check_landmarks(where: str, px: np.ndarray, sides: LipSides | None = None,
                    ids: np.ndarray | None = None, mouth_only: bool = False) -> None:
    """Raise a one-line :class:`RigError` when :func:`landmark_problems` finds any."""
    bad = landmark_problems(px, sides, ids, mouth_only)
    if bad:
        raise RigError(f"{where}: the automatic landmark vertices are implausible ({'; '.join(bad)}); "
                       "give the 68 landmark vertex ids by hand (--landmark-vertices ids.json)")
