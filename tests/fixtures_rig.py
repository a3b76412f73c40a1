"""Rig fixtures shared by every area's tests, and the tests' glTF writer settings.

* ``builtin_rig`` (session): the facecap ARKit head with landmarks.
* ``second_rig`` (session): the facecap head re-meshed (1-to-4 subdivision, shuffled
  vertex order), scaled x3 and moved, with non-ARKit shape names and some shapes merged
  or left out, written as an OBJ folder and loaded back. Use it to prove that code does
  not assume facecap's topology, size or names.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

#: second_rig shape name -> facecap ARKit shapes summed into it (names are deliberately
#: not ARKit spellings; smiles/frowns/presses merged; eye-look, dimples, jaw sideways dropped).
SECOND_RIG_SHAPES: dict[str, tuple[str, ...]] = {
    "Mouth_Open": ("jawOpen",),
    "lipsClosed": ("mouthClose",),
    "Smile": ("mouthSmileLeft", "mouthSmileRight"),
    "Frown": ("mouthFrownLeft", "mouthFrownRight"),
    "Pucker_Lips": ("mouthPucker",),
    "Funnel": ("mouthFunnel",),
    "Wide": ("mouthStretchLeft", "mouthStretchRight"),
    "UpperLip_Raise": ("mouthUpperUpLeft", "mouthUpperUpRight"),
    "LowerLip_Drop": ("mouthLowerDownLeft", "mouthLowerDownRight"),
    "LipsRollIn": ("mouthRollLower", "mouthRollUpper"),
    "LipsPress": ("mouthPressLeft", "mouthPressRight"),
    "ChinRaise": ("mouthShrugLower",),
    "Jaw_Fwd": ("jawForward",),
    "CheekBlow": ("cheekPuff",),
    "Blink": ("eyeBlinkLeft", "eyeBlinkRight"),
    "Brows_Up": ("browInnerUp", "browOuterUpLeft", "browOuterUpRight"),
}


def make_second_rig(base, folder: Path, seed: int = 0):
    """Build the ``second_rig`` OBJ folder from the built-in rig and load it back."""
    from anytalk_rt.remesh import permute_vertices, subdivide
    from anytalk_rt.rig import Rig
    from anytalk_rt.obj_io import save_obj_folder
    from anytalk_rt.rig_io import load_rig

    rng = np.random.default_rng(seed)
    names = list(SECOND_RIG_SHAPES)
    deltas = np.stack([sum(base.deltas[base.index(s)] for s in SECOND_RIG_SHAPES[n]) for n in names])
    v, d, f = subdivide(base.neutral.astype(np.float64), deltas.astype(np.float64), base.faces)
    perm = rng.permutation(len(v))  # new vertex k is old vertex perm[k]
    scale, offset = 3.0, np.array([0.5, 12.0, -2.0])
    rig = permute_vertices(Rig(neutral=v * scale + offset, deltas=d * scale, names=names, faces=f,
                               landmark_vertices=base.landmark_vertices, rig_id="second"), perm)
    save_obj_folder(rig, folder)
    return load_rig(folder)


@pytest.fixture(scope="session")
def builtin_rig():
    """The built-in facecap rig (ARKit names in Apple's order, 68 landmark ids)."""
    from anytalk_rt.rig_io import load_rig

    return load_rig("builtin")


@pytest.fixture(scope="session")
def second_rig(tmp_path_factory, builtin_rig):
    """A rig of different topology, scale and shape names (an OBJ folder loaded back)."""
    return make_second_rig(builtin_rig, tmp_path_factory.mktemp("second_rig") / "second")


# ------------------------------------------------------------------ glTF writer
def write_glb(path, rig, node_scale: float = 1.0, fmt: str = "glb") -> Path:
    """Write ``rig`` with :func:`anytalk_rt.gltf_write.write_gltf` the way loaders are tested.

    The face node carries ``node_scale`` and a translation (positions are stored in its
    local frame), so a loader must apply node transforms; ``mesh.weights`` are 0.5, which a
    loader must not take for the neutral pose. ``fmt``: "glb" or "gltf" (data URI).
    """
    from anytalk_rt.gltf_write import write_gltf

    return write_gltf(path, rig, fmt=fmt, node_scale=node_scale, node_translation=(0.25, -0.5, 0.125),
                      default_weights=[0.5] * rig.n_shapes, generator="anytalk-rt tests")
