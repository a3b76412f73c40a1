"""Rig checks shared by retargeting and evaluation: landmarks present, speech shapes, opening.

A rig can be animated only if it has 68 landmark vertices (its own or the automatic
dlib assignment) and at least one speech shape that opens the lips; the phonetic checks
need to know which shapes open the mouth, found by geometry when names do not say.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.landmarks import INNER_PAIR, RigLandmarks
from anytalk_rt.rig import Rig

#: Smallest inner-lip opening (mouth widths) a shape at weight 1 must produce to count
#: as mouth-opening.
MIN_OPENING = 0.02
#: Names that mark eye/brow shapes on rigs without ARKit names (kept out of the solve).
_NON_SPEECH_WORDS = ("eye", "blink", "brow", "wink", "look", "lid")


def ensure_landmarks(rig: Rig) -> tuple[Rig, str]:
    """``rig`` with landmark vertices: its own, else the automatic dlib assignment.

    Returns ``(rig, how)`` with ``how`` one of ``"given"``, ``"auto (dlib)"``,
    ``"auto (dlib, turned to face the camera)"`` and, where dlib finds no plausible face in
    any orientation, ``"auto (geometric, no face detector)"`` (with the same suffix when
    turned; :mod:`anytalk_rt.train_distill.teacher.video.geo_landmarks`): a rig
    that is Z-up, faces -Z or is tilted comes back turned rigidly to face the camera
    (:mod:`anytalk_rt.train_distill.teacher.video.rig_orient`). Raises :class:`RigError`
    naming the ways to provide them when neither works.
    """
    if rig.landmark_vertices is not None:
        return rig, "given"
    how = ("give 68 iBUG vertex ids with --landmark-vertices ids.json, 'landmark_vertices' in the "
           "glTF mesh extras, or landmarks.json in an OBJ folder")
    try:
        from anytalk_rt.train_distill.teacher.video.landmark_detect import get_detector
        from anytalk_rt.train_distill.teacher.video.rig_orient import frontal_landmarks

        detector = get_detector("dlib")
    except Exception as exc:  # dlib / predictor / renderer missing: say how to do it by hand
        raise RigError(f"{rig.source or rig.rig_id}: rig has no landmark vertices and the automatic "
                       f"assignment is unavailable ({str(exc).splitlines()[0][:120]}); {how}") from None
    try:
        turned_rig, found, turned = frontal_landmarks(rig, detector)
        how = "auto (dlib, turned to face the camera)" if turned else "auto (dlib)"
    except RigError as exc:  # no plausible face in any orientation: stylised faces
        turned_rig, found, turned = _geometric(rig, exc)
        how = ("auto (geometric, no face detector, turned to face the camera)" if turned
               else "auto (geometric, no face detector)")
    return dataclasses.replace(turned_rig, landmark_vertices=found.ids), how


def _geometric(rig: Rig, dlib_error: RigError):
    """The geometric fallback (:mod:`...video.geo_landmarks`); its one-line error names both tries."""
    from anytalk_rt.train_distill.teacher.video.geo_landmarks import geometric_landmarks

    try:
        return geometric_landmarks(rig, solve_mask(rig))
    except RigError as exc:
        first = str(dlib_error).split(": ", 1)[-1].split(";")[0]
        raise RigError(f"{exc} (dlib: {first})") from None


def solve_mask(rig: Rig) -> np.ndarray:
    """Shapes to solve: the rig's speech mask; on rigs without ARKit names, minus
    shapes whose names say eye/brow/blink (they must not mimic mouth motion)."""
    mask = rig.speech_mask().copy()
    if not rig.arkit_coverage() and not hasattr(rig, "presets"):
        for i, n in enumerate(rig.names):
            if any(w in n.lower() for w in _NON_SPEECH_WORDS):
                mask[i] = False
    return mask


def opening_per_shape(rl: RigLandmarks) -> np.ndarray:
    """(N,) inner-lip opening (62 -> 66, mouth widths) each shape makes alone at weight 1."""
    up, lo = INNER_PAIR
    return (rl.basis[:, lo, 1] - rl.basis[:, up, 1]) / rl.width_px


def check_rig(rig: Rig, rl: RigLandmarks, mask: np.ndarray) -> None:
    """Refuse rigs that cannot speak: no solved shape opens the lips (RigError)."""
    if not mask.any():
        raise RigError(f"{rig.source or rig.rig_id}: rig has no speech shapes to solve (no mouth/jaw "
                       "blendshapes or VRM A/I/U/E/O expressions); add them to the rig")
    opening = opening_per_shape(rl)
    if not np.any(opening[mask] > MIN_OPENING):
        raise RigError(
            f"{rig.source or rig.rig_id}: rig has no mouth-opening shape: none of its "
            f"{int(mask.sum())} speech shape(s) moves the lower lip away from the upper lip "
            f"(inner-lip landmarks 62/66) by {MIN_OPENING} mouth widths, so vowels cannot be "
            "animated; add a jawOpen / mouth-open blendshape (or VRM 'A'/'aa' expression), or "
            "check the landmark vertices")


@dataclass
class _GeometricOpening(Rig):
    """A rig whose mouth-opening shapes are found by geometry (for unnamed shapes)."""

    opening_order: list[int] = field(default_factory=list)

    def opening_shapes(self) -> list[int]:
        """Shapes by decreasing inner-lip opening at weight 1."""
        return list(self.opening_order)


def measurement_rig(rig: Rig) -> Rig:
    """``rig`` for the phonetic checks: as it is when its names identify a mouth-opening
    shape, else a copy whose opening shapes are the ones that open the inner lips most
    (the metrics' "jaw gap" is then that shape's gap at weight 1)."""
    if rig.opening_shapes():
        return rig
    opening = opening_per_shape(RigLandmarks(rig))
    order = [int(i) for i in np.argsort(-opening) if opening[i] > MIN_OPENING]
    fields = {f.name: getattr(rig, f.name) for f in dataclasses.fields(Rig)}
    return _GeometricOpening(**fields, opening_order=order)
