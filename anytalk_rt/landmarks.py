"""iBUG-68 landmarks, the 14 talk landmarks and the character-agnostic feature space.

Feature space (what Audio2Feat predicts, shape (F, 14, 2)): the displacement of each
talk landmark from its neutral position in a frontal view, expressed in a face frame
normalised by the character's own mouth:

* x points to the image right (the character's right), y points **up**;
* one unit is the neutral **mouth width** — the distance between the outer mouth
  corners (landmarks 48 and 54) of the neutral face in the same view.

So ``feat[t, k] = (p_t[k] - p_neutral[k]) * (1, -1) / mouth_width``. A jaw drop of
0.3 means "the landmark moved down by 30 % of this character's mouth width", which
is the same mouth motion on a small cartoon mouth and on a wide realistic one.
For video input the landmarks are first warped to the neutral view by the
expression-invariant homography (:mod:`anytalk_rt.homography`).
"""
from __future__ import annotations

import numpy as np

from anytalk_rt.camera import Camera
from anytalk_rt.errors import RigError

N_LANDMARKS = 68
#: iBUG-68 ranges (0-based, the convention of dlib and X-Pose).
JAW = tuple(range(0, 17))
BROWS = tuple(range(17, 27))
NOSE = tuple(range(27, 36))
EYES = tuple(range(36, 48))
OUTER_LIP = tuple(range(48, 60))
INNER_LIP = tuple(range(60, 68))
#: The paper's 14 talk landmarks: the 12 outer-lip points and chin points 7 and 9.
TALK_LANDMARKS: tuple[int, ...] = OUTER_LIP + (7, 9)
#: Centre upper-lip and centre lower-lip landmarks used by L_open (iBUG ids).
OPEN_PAIR: tuple[int, int] = (51, 57)
#: Positions of the open pair inside TALK_LANDMARKS.
OPEN_PAIR_TALK: tuple[int, int] = (TALK_LANDMARKS.index(51), TALK_LANDMARKS.index(57))
#: Inner-lip centre pair (upper 62, lower 66) for lip-gap metrics (iBUG ids).
INNER_PAIR: tuple[int, int] = (62, 66)
#: Outer mouth corners (iBUG ids) that define the feature unit.
MOUTH_CORNERS: tuple[int, int] = (48, 54)
N_TALK = len(TALK_LANDMARKS)


def mouth_width(neutral_landmarks_px: np.ndarray) -> float:
    """Neutral mouth width in pixels from (68, 2) landmarks."""
    a, b = neutral_landmarks_px[MOUTH_CORNERS[0]], neutral_landmarks_px[MOUTH_CORNERS[1]]
    w = float(np.hypot(*(b - a)))
    if not w > 0:
        raise RigError("mouth corners 48 and 54 coincide: landmark vertices are wrong")
    return w


def to_features(talk_px: np.ndarray, neutral_talk_px: np.ndarray, width_px: float) -> np.ndarray:
    """(F,14,2) talk landmarks in pixels -> (F,14,2) float32 features."""
    d = (np.asarray(talk_px, np.float64) - neutral_talk_px) / width_px
    d[..., 1] *= -1.0
    return d.astype(np.float32)


def from_features(feat: np.ndarray, neutral_talk_px: np.ndarray, width_px: float) -> np.ndarray:
    """Inverse of :func:`to_features`: features -> talk landmarks in pixels."""
    d = np.asarray(feat, np.float64).copy()
    d[..., 1] *= -1.0
    return neutral_talk_px + d * width_px


def require_landmarks(rig) -> np.ndarray:
    """The rig's 68 landmark vertex ids, or a :class:`RigError` saying how to add them."""
    if rig.landmark_vertices is None:
        raise RigError(
            f"{rig.source or rig.rig_id}: rig has no landmark vertices; give 68 iBUG vertex ids "
            "in the rig file ('landmark_vertices') or pass --landmark-vertices"
        )
    return rig.landmark_vertices


def rig_camera(rig, size: int = 512) -> Camera:
    """The fixed frontal orthographic camera used for a rig's landmarks and renders."""
    return Camera.fit_orthographic(rig.neutral, size=size, fill=0.8)


class RigLandmarks:
    """Linear model of a rig's projected landmarks under a frontal orthographic camera.

    ``px(weights) = base + weights @ basis`` with ``base`` (68,2) and ``basis`` (N,68,2);
    this is exact for an orthographic camera and is what the solver optimises.
    """

    def __init__(self, rig, camera: Camera | None = None) -> None:
        ids = require_landmarks(rig)
        self.rig = rig
        self.camera = camera or rig_camera(rig)
        M, o = self.camera.linear_ortho()
        self.base = rig.neutral[ids].astype(np.float64) @ M.T + o  # (68,2)
        self.basis = rig.deltas[:, ids].astype(np.float64) @ M.T  # (N,68,2)
        self.width_px = mouth_width(self.base)
        self.neutral_talk = self.base[list(TALK_LANDMARKS)]

    def landmarks_px(self, weights: np.ndarray) -> np.ndarray:
        """(F,N) weights -> (F,68,2) pixel landmarks."""
        w = np.atleast_2d(np.asarray(weights, np.float64))
        return self.base + np.tensordot(w, self.basis, axes=([1], [0]))

    def talk_px(self, weights: np.ndarray) -> np.ndarray:
        """(F,N) weights -> (F,14,2) pixel talk landmarks."""
        return self.landmarks_px(weights)[:, list(TALK_LANDMARKS)]

    def features(self, weights: np.ndarray) -> np.ndarray:
        """(F,N) weights -> (F,14,2) normalised talk-landmark features."""
        return to_features(self.talk_px(weights), self.neutral_talk, self.width_px)

    def features_to_px(self, feat: np.ndarray) -> np.ndarray:
        """(F,14,2) features -> (F,14,2) talk landmarks in this rig's pixels."""
        return from_features(feat, self.neutral_talk, self.width_px)

    def lip_gap(self, weights: np.ndarray) -> np.ndarray:
        """(F,) vertical gap between landmarks 51 and 57 (outer lips), in mouth widths."""
        p = self.landmarks_px(weights)
        return (p[:, OPEN_PAIR[1], 1] - p[:, OPEN_PAIR[0], 1]) / self.width_px

    def inner_lip_gap(self, weights: np.ndarray) -> np.ndarray:
        """(F,) vertical gap between inner-lip landmarks 62 and 66, in mouth widths.

        About 0 for sealed lips (slightly negative when the lips press into each other);
        "closed" for metrics means ``gap <= 0.10 * gap(jawOpen=1)``.
        """
        p = self.landmarks_px(weights)
        return (p[:, INNER_PAIR[1], 1] - p[:, INNER_PAIR[0], 1]) / self.width_px
