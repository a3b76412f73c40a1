"""Rig fixtures shared by every area's tests, and a minimal glTF writer.

* ``builtin_rig`` (session): the facecap ARKit head with landmarks.
* ``second_rig`` (session): the facecap head re-meshed (1-to-4 subdivision, shuffled
  vertex order), scaled x3 and moved, with non-ARKit shape names and some shapes merged
  or left out, written as an OBJ folder and loaded back. Use it to prove that code does
  not assume facecap's topology, size or names.
"""
from __future__ import annotations

import json
import struct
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


def subdivide(neutral: np.ndarray, deltas: np.ndarray, faces: np.ndarray):
    """1-to-4 midpoint subdivision; original vertices keep their ids, midpoints follow."""
    f = faces.astype(np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    mid = len(neutral) + inv.reshape(3, -1).T  # (T,3): midpoint ids of edges 01, 12, 20
    v = np.concatenate([neutral, 0.5 * (neutral[uniq[:, 0]] + neutral[uniq[:, 1]])])
    d = np.concatenate([deltas, 0.5 * (deltas[:, uniq[:, 0]] + deltas[:, uniq[:, 1]])], axis=1)
    a, b, c = f.T
    m01, m12, m20 = mid.T
    new_faces = np.concatenate([np.stack(t, 1) for t in
                                ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))])
    return v, d, new_faces


def make_second_rig(base, folder: Path, seed: int = 0):
    """Build the ``second_rig`` OBJ folder from the built-in rig and load it back."""
    from anytalk_rt.rig import Rig
    from anytalk_rt.rig_io import load_rig, save_obj_folder

    rng = np.random.default_rng(seed)
    names = list(SECOND_RIG_SHAPES)
    deltas = np.stack([sum(base.deltas[base.index(s)] for s in SECOND_RIG_SHAPES[n]) for n in names])
    v, d, f = subdivide(base.neutral.astype(np.float64), deltas.astype(np.float64), base.faces)
    perm = rng.permutation(len(v))  # new vertex k is old vertex perm[k]
    new_id = np.empty_like(perm)
    new_id[perm] = np.arange(len(perm))
    scale, offset = 3.0, np.array([0.5, 12.0, -2.0])
    rig = Rig(neutral=v[perm] * scale + offset, deltas=d[:, perm] * scale, names=names,
              faces=new_id[f], landmark_vertices=new_id[base.landmark_vertices], rig_id="second")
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


# ------------------------------------------------------------------ minimal glTF writer
def _pad(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * (-len(b) % 4)


def write_glb(path, rig, node_scale: float = 1.0, fmt: str = "glb") -> Path:
    """Write ``rig`` as an uncompressed glTF 2.0 (``fmt`` "glb" or "gltf" with a data URI).

    The face's positions are stored divided by ``node_scale`` and its node carries that
    scale (and a translation), so loaders must apply node transforms; extra meshes
    become separate named nodes; target names and landmark ids go in ``mesh.extras``.
    """
    import base64

    path = Path(path)
    blob = bytearray()
    views, accessors = [], []

    def add(arr: np.ndarray, ctype: int, gtype: str, target: int | None = None, minmax=False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        while len(blob) % 4:
            blob.append(0)
        view = {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
        if target:
            view["target"] = target
        blob.extend(data)
        views.append(view)
        acc = {"bufferView": len(views) - 1, "componentType": ctype, "count": int(arr.shape[0]), "type": gtype}
        if minmax:
            acc["min"] = [float(x) for x in arr.min(0)]
            acc["max"] = [float(x) for x in arr.max(0)]
        accessors.append(acc)
        return len(accessors) - 1

    shift = np.array([0.25, -0.5, 0.125])
    pos = ((rig.neutral.astype(np.float64) - shift) / node_scale).astype(np.float32)
    prim = {"attributes": {"POSITION": add(pos, 5126, "VEC3", 34962, True)},
            "indices": add(rig.faces.astype(np.uint32).reshape(-1), 5125, "SCALAR", 34963),
            "mode": 4,
            "targets": [{"POSITION": add((d / node_scale).astype(np.float32), 5126, "VEC3", 34962, True)}
                        for d in rig.deltas]}
    extras = {"targetNames": list(rig.names)}
    if rig.landmark_vertices is not None:
        extras["landmark_vertices"] = [int(i) for i in rig.landmark_vertices]
    meshes = [{"name": "face", "primitives": [prim], "weights": [0.5] * rig.n_shapes, "extras": extras}]
    nodes = [{"name": "face", "mesh": 0, "scale": [node_scale] * 3, "translation": shift.tolist()}]
    for name, (v, f) in rig.extra_meshes.items():
        p = {"attributes": {"POSITION": add(np.asarray(v, np.float32), 5126, "VEC3", 34962, True)},
             "indices": add(np.asarray(f, np.uint32).reshape(-1), 5125, "SCALAR", 34963)}
        meshes.append({"primitives": [p]})
        nodes.append({"name": name, "mesh": len(meshes) - 1})
    doc = {"asset": {"version": "2.0", "generator": "anytalk-rt tests"},
           "scene": 0, "scenes": [{"nodes": list(range(len(nodes)))}], "nodes": nodes,
           "meshes": meshes, "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(blob)}]}
    if fmt == "gltf":
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()
        path.write_text(json.dumps(doc))
        return path
    js = _pad(json.dumps(doc).encode(), b" ")
    bin_ = _pad(bytes(blob))
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(bin_))
    out += struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(bin_), 0x004E4942) + bin_
    path.write_bytes(out)
    return path
