"""Turn a rig to face the camera before its landmark vertices are found.

The landmark camera looks down -Z at a Y-up face (:mod:`anytalk_rt.camera`). Files come
Z-up (Blender, 3ds Max: face along -Y), facing -Z (VRM 0.x, some FBX exports) or tilted.
The rig is tried in each of the 24 axis-aligned orientations, the common conventions
first, until the detector finds a plausible face on its neutral render (a face seen
from behind reads mirrored and is refused by the plausibility check). The remaining
roll is then read off the found eye vertices in the frontal view (the line from the
right eye to the left should run along +X) and taken out when more than
:data:`MIN_TILT_DEG`. Yaw and pitch are left alone: eyelid vertices differ in depth
from eye to eye and faces differ in profile, so neither has a face-independent
reference, and the detector copes with 15 degrees of each. Turning is rigid, so vertex ids and shape weights mean the same.
"""
from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.train_distill.teacher.video.auto_landmarks import AutoLandmarks, auto_landmark_vertices
from anytalk_rt.train_distill.teacher.video.landmark_detect import LandmarkDetector

#: Residual rolls below this (degrees) are left alone: not worth a second detection.
MIN_TILT_DEG = 3.0
#: iBUG eye landmarks of the character's right (image left) and left eye.
_RIGHT_EYE, _LEFT_EYE = list(range(36, 42)), list(range(42, 48))


def _frame(up: np.ndarray, fwd: np.ndarray) -> np.ndarray:
    """Rotation taking a file's ``up`` to +Y and its ``fwd`` (towards the viewer) to +Z."""
    return np.stack([np.cross(up, fwd), up, fwd]).astype(np.float64)


def axis_orientations() -> list[np.ndarray]:
    """The 24 axis-aligned rotations, the common file conventions first."""
    e = np.eye(3)
    common = [(e[1], e[2]), (e[1], -e[2]), (e[2], -e[1]), (e[2], e[1])]  # Y-up +-Z, Z-up -+Y
    rest = [(s * e[i], t * e[j]) for i, j in itertools.permutations(range(3), 2)
            for s in (1, -1) for t in (1, -1)]
    out: list[np.ndarray] = []
    for up, fwd in common + rest:
        r = _frame(up, fwd)
        if not any(np.allclose(r, o) for o in out):
            out.append(r)
    return out


def turn_rig(rig, rotation: np.ndarray):
    """A copy of ``rig`` (any Rig subclass) rotated by ``rotation`` (3,3) about the origin."""
    r = np.asarray(rotation, np.float64)
    extras = {k: (np.asarray(v, np.float64) @ r.T, f) for k, (v, f) in rig.extra_meshes.items()}
    return dataclasses.replace(rig, neutral=rig.neutral.astype(np.float64) @ r.T,
                               deltas=rig.deltas.astype(np.float64) @ r.T, extra_meshes=extras)


def level_eyes(eye_line: np.ndarray) -> np.ndarray:
    """The smallest rotation (3,3) that turns ``eye_line`` (3,) onto +X (Rodrigues)."""
    a = np.asarray(eye_line, np.float64)
    a = a / (np.linalg.norm(a) or 1.0)
    x = np.array([1.0, 0.0, 0.0])
    axis, c = np.cross(a, x), float(a @ x)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1.0 - c) * kx @ kx


def frontal_landmarks(rig, detector: LandmarkDetector, size: int = 512):
    """``(rig turned to face the camera, its AutoLandmarks, whether it was turned)``.

    Raises the first orientation's :class:`RigError` (it names the fix) when no
    orientation shows a plausible face.
    """
    first: RigError | None = None
    for k, rot in enumerate(axis_orientations()):
        cand = rig if k == 0 else turn_rig(rig, rot)
        try:
            found = auto_landmark_vertices(cand, detector, size=size)
        except RigError as exc:
            first = first or exc
            continue
        return _untilt(cand, found, detector, size, turned=k > 0)
    raise first if first is not None else RigError(f"{rig.source or rig.rig_id}: no face found")


def _untilt(rig, found: AutoLandmarks, detector: LandmarkDetector, size: int, turned: bool):
    v = rig.neutral.astype(np.float64)
    line = v[found.ids[_LEFT_EYE]].mean(0) - v[found.ids[_RIGHT_EYE]].mean(0)
    rot = level_eyes(line * (1.0, 1.0, 0.0))  # roll only: in the image plane
    angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)))
    if angle < MIN_TILT_DEG:
        return rig, found, turned
    level = turn_rig(rig, rot)
    try:
        return level, auto_landmark_vertices(level, detector, size=size), True
    except RigError:  # the tilted view was plausible; keep it
        return rig, found, turned
