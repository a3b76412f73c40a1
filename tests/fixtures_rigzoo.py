"""Rigs as users have them: the built-in head as a plain OBJ folder, transformed and renamed.

* :data:`OBJ_SHAPES`: the 20 ARKit shapes of the plain OBJ folder (17 speech, 3 eye/brow).
* :data:`RENAMED`: ARKit name -> a non-ARKit name of the kind other tools write.
* :data:`TRANSFORMS`: name -> (3,3) linear map and translation applied to the whole rig.
* :func:`zoo_rig`: the built-in head with those shapes, no landmark ids, transformed.
* ``obj_head_dir`` (session): the untransformed rig written as an OBJ folder.
"""
from __future__ import annotations

import numpy as np
import pytest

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


def zoo_rig(transform: str = "plain", renamed: bool = False, rig_id: str | None = None):
    """The built-in head with :data:`OBJ_SHAPES`, no landmark ids, under ``TRANSFORMS[transform]``."""
    from anytalk_rt.builtin import builtin_rig
    from anytalk_rt.rig import Rig

    b = builtin_rig()
    m, t = TRANSFORMS[transform]
    deltas = np.stack([b.deltas[b.index(n)] for n in OBJ_SHAPES]).astype(np.float64) @ m.T
    # An OBJ folder carries the face mesh only (no eyes or teeth).
    extras: dict = {}
    names = [RENAMED[n] for n in OBJ_SHAPES] if renamed else list(OBJ_SHAPES)
    rid = rig_id or f"zoo_{transform}{'_renamed' if renamed else ''}"
    return Rig(neutral=b.neutral.astype(np.float64) @ m.T + t, deltas=deltas, names=names, faces=b.faces,
               landmark_vertices=None, extra_meshes=extras, rig_id=rid, source=f"{rid} (test rig)")


@pytest.fixture(scope="session")
def obj_head_dir(tmp_path_factory):
    """The plain closed-mouth OBJ folder of the built-in head (neutral.obj + 20 shape OBJs)."""
    from anytalk_rt.obj_io import save_obj_folder

    folder = tmp_path_factory.mktemp("rigzoo") / "facecap_obj"
    save_obj_folder(zoo_rig("plain"), folder)
    return folder
