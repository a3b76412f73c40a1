"""The rig zoo: the built-in head as users would have it (plain OBJ shapes, moved, turned, renamed).

* :data:`OBJ_SHAPES`: the 20 ARKit shapes of the plain rig (17 speech, 3 eye/brow).
* :data:`RENAMED`: ARKit name -> a non-ARKit name of the kind other tools write.
* :data:`TRANSFORMS`: name -> (3,3) linear map and translation applied to the whole rig.
* :func:`zoo_rig`: the built-in head with those shapes, no landmark ids, transformed.
* :func:`styled_rig`: the same head warped to anime-like proportions (dlib reads no face).

Used by ``anytalk-rt bench retarget`` and by the tests' fast checks.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from anytalk_rt.builtin import builtin_rig
from anytalk_rt.landmarks import (
    BROWS,
    EYES,
    INNER_LIP,
    JAW,
    NOSE,
    OUTER_LIP,
    RigLandmarks,
)
from anytalk_rt.rig import Rig

OBJ_SHAPES = ["jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
              "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight", "mouthStretchLeft",
              "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
              "mouthPressLeft", "eyeBlinkLeft", "eyeBlinkRight", "browInnerUp"]
RENAMED = {"jawOpen": "Jaw_Drop", "mouthClose": "Lips_Seal", "mouthFunnel": "MTH_A", "mouthPucker": "MTH_U",
           "mouthLeft": "Mouth_Shift_L", "mouthRight": "Mouth_Shift_R", "mouthSmileLeft": "Grin_L",
           "mouthSmileRight": "Grin_R", "mouthFrownLeft": "Sad_L", "mouthFrownRight": "Sad_R",
           "mouthStretchLeft": "Wide_L", "mouthStretchRight": "Wide_R", "mouthRollLower": "LipIn_Lo",
           "mouthRollUpper": "LipIn_Up", "mouthShrugLower": "Chin_Up", "mouthShrugUpper": "Lip_Raise",
           "mouthPressLeft": "Press_L", "eyeBlinkLeft": "Blink_L", "eyeBlinkRight": "Blink_R",
           "browInnerUp": "Brows_Worry"}


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


#: name -> (linear map (3,3), translation (3,)) in the head's own units (it is ~0.2 wide).
TRANSFORMS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "plain": (np.eye(3), np.zeros(3)),
    "scale0.01": (0.01 * np.eye(3), np.zeros(3)),
    "scale100": (100.0 * np.eye(3), np.zeros(3)),
    "shifted": (np.eye(3), np.array([3.0, -1.5, 7.0])),
    "yaw15": (_rot("y", 15.0), np.zeros(3)),
    "pitch15": (_rot("x", 15.0), np.zeros(3)),
    "roll15": (_rot("z", 15.0), np.zeros(3)),
    "z_up": (np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]), np.zeros(3)),  # Blender: up +Z, face -Y
    "face_minus_z": (_rot("y", 180.0), np.zeros(3)),
}


#: a 12-shape subset of :data:`OBJ_SHAPES` (what a small hand-made rig has).
SUBSET12 = ["jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthSmileLeft", "mouthSmileRight",
            "mouthStretchLeft", "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "eyeBlinkLeft",
            "eyeBlinkRight"]

#: zoo rigs read back from files (:mod:`anytalk_rt.bench.rigzoo_files`): name -> what it is.
FILE_CASES: dict[str, str] = {
    "extras": "GLB: head + lower teeth carrying the face's targets (first in the file), eyes, tongue, hair",
    "one_mesh": "GLB: lower teeth (first), face and tongue as primitives of one mesh, all with the targets",
    "split": "GLB: face in two primitives sharing targets, node scale/rotation under a moved parent (Z-up)",
    "vrm0": "VRM 0.x (faces -Z) with eyes, teeth, tongue, hair: expressions A/I/U/E/O + Blink over the head's morphs",
    "vrm1": "VRM 1.0 with eyes, teeth, tongue, hair: expressions aa/ih/ou/ee/oh + blink over the head's morphs",
}


def zoo_rig(transform: str = "plain", renamed: bool = False, rig_id: str | None = None,
            shapes: list[str] | None = None):
    """The built-in head with ``shapes`` (default :data:`OBJ_SHAPES`), no landmark ids, under
    ``TRANSFORMS[transform]``."""
    b = builtin_rig()
    m, t = TRANSFORMS[transform]
    shapes = list(shapes or OBJ_SHAPES)
    deltas = np.stack([b.deltas[b.index(n)] for n in shapes]).astype(np.float64) @ m.T
    # An OBJ folder carries the face mesh only (no eyes or teeth).
    extras: dict = {}
    names = [RENAMED[n] for n in shapes] if renamed else shapes
    rid = rig_id or f"zoo_{transform}{'_renamed' if renamed else ''}"
    return Rig(neutral=b.neutral.astype(np.float64) @ m.T + t, deltas=deltas, names=names, faces=b.faces,
               landmark_vertices=None, extra_meshes=extras, rig_id=rid, source=f"{rid} (zoo rig)")


def _anime_warp(p: np.ndarray, centre: np.ndarray, width: float) -> np.ndarray:
    """Anime-like proportions around the mouth (units: mouth widths from its centre): the upper
    face 1.6x taller, the mouth 0.6x as wide, the jaw narrowing to a pointy chin."""
    q = (np.asarray(p, np.float64) - centre) / width
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    below = np.clip(-y / 1.2, 0.0, 1.0)
    x2 = x * (1.0 - 0.4 * np.exp(-(x ** 2 + 2.0 * y ** 2))) * (1.0 - 0.5 * below)
    y2 = np.where(y > 0, 1.6 * y, y * (1.0 + 0.3 * below))
    return np.stack([x2, y2, z], 1) * width + centre


def styled_rig(rig_id: str = "zoo_anime") -> Rig:
    """The plain zoo rig warped to anime-like proportions (big upper face, small mouth, pointy
    chin; no texture, no eyes): a face dlib does not read. Same vertices as the built-in head,
    so its hand-assigned ids still mark the same points."""
    base = zoo_rig("plain")
    hand = builtin_rig().landmark_vertices
    v = base.neutral.astype(np.float64)
    centre, width = v[hand[[48, 54]]].mean(0), float(np.linalg.norm(v[hand[54]] - v[hand[48]]))
    neutral = _anime_warp(v, centre, width)
    deltas = np.stack([_anime_warp(v + d, centre, width) - neutral for d in base.deltas.astype(np.float64)])
    return Rig(neutral=neutral, deltas=deltas, names=base.names, faces=base.faces, landmark_vertices=None,
               extra_meshes={}, rig_id=rig_id, source=f"{rig_id} (zoo rig)")


#: iBUG-68 groups the landmark error is reported for.
GROUPS: dict[str, tuple[int, ...]] = {"jaw": JAW, "brows": BROWS, "nose": NOSE, "eyes": EYES,
                                      "outer_lips": OUTER_LIP, "inner_lips": INNER_LIP}


def file_rig(case: str, folder: Path) -> tuple[Rig, np.ndarray]:
    """Write the :data:`FILE_CASES` rig ``case`` into ``folder``, load it back with
    :func:`anytalk_rt.rig_io.load_rig` (no landmark ids); also the hand-assigned ids on its vertices."""
    from anytalk_rt.bench.rigzoo_files import (
        extra_meshes,
        write_extras_glb,
        write_one_mesh_glb,
        write_split_glb,
        write_zoo_vrm,
    )
    from anytalk_rt.rig_io import load_rig

    base, hand = zoo_rig("plain"), builtin_rig().landmark_vertices
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if case in ("extras", "one_mesh"):
        v = base.neutral
        centre, width = v[hand[[48, 54]]].mean(0), float(np.linalg.norm(v[hand[54]] - v[hand[48]]))
        extras = extra_meshes(base, centre, width)
        if case == "extras":
            path = write_extras_glb(folder / "extras.glb", base, extras, "jawOpen")
        else:
            path, first = write_one_mesh_glb(folder / "one_mesh.glb", base, extras, "jawOpen")
            hand = hand + first
    elif case == "split":
        path, order = write_split_glb(folder / "split.glb", base, float(base.neutral[hand[33], 1]))
        first = {int(o): k for k, o in reversed(list(enumerate(order)))}
        hand = np.array([first[int(h)] for h in hand], np.int64)
    elif case in ("vrm0", "vrm1"):
        v = base.neutral
        centre, width = v[hand[[48, 54]]].mean(0), float(np.linalg.norm(v[hand[54]] - v[hand[48]]))
        path = write_zoo_vrm(folder / f"{case}.vrm", base, "0.x" if case == "vrm0" else "1.0",
                             extra_meshes(base, centre, width))
    else:
        raise KeyError(case)
    return load_rig(path), hand


def landmark_group_errors(rig: Rig, ids: np.ndarray, hand_ids: np.ndarray | None = None) -> dict[str, float]:
    """Mean distance per group (mouth widths, frontal view of ``rig``) from the vertices ``ids``
    to the built-in head's hand-assigned ones (``hand_ids``; default: ``rig`` is a zoo rig with
    the built-in head's vertices)."""
    hand_ids = builtin_rig().landmark_vertices if hand_ids is None else hand_ids
    hand = RigLandmarks(dataclasses.replace(rig, landmark_vertices=np.asarray(hand_ids, np.int64)))
    auto = RigLandmarks(dataclasses.replace(rig, landmark_vertices=np.asarray(ids, np.int64)))
    err = np.linalg.norm(auto.base - hand.base, axis=1) / hand.width_px
    out = {g: float(err[list(ix)].mean()) for g, ix in GROUPS.items()}
    out["all"] = float(err.mean())
    return out
