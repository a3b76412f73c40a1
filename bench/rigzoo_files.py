"""Zoo rigs as files the way other tools write them: extra meshes, split primitives, VRM.

* :func:`extra_meshes`: teeth, lower teeth, tongue, eyeballs and hair around the built-in head.
* :func:`write_extras_glb`: the head plus those meshes; the lower teeth carry the face's
  morph targets (zero but for the jaw) and come first in the file, as exporters write them.
* :func:`write_one_mesh_glb`: lower teeth, face and tongue as primitives of one mesh, all with targets.
* :func:`write_split_glb`: the face split in two primitives sharing morph targets, under a
  node with scale and rotation, below a parent node with its own transform.
* :func:`write_zoo_vrm`: VRM 0.x or 1.0 whose expressions A/I/U/E/O + Blink mix the head's morphs.

Each writer returns the path; :func:`anytalk_rt.rig_io.load_rig` reads the file back.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from anytalk_rt.atomic import atomic_write_bytes
from anytalk_rt.gltf_write import glb_bytes, write_gltf
from anytalk_rt.rig import Rig

#: expression -> (VRM 0.x preset, VRM 1.0 preset, {ARKit morph: weight 0..1})
VRM_EXPRESSIONS: dict[str, tuple[str, str, dict[str, float]]] = {
    "A": ("a", "aa", {"jawOpen": 1.0}),
    "I": ("i", "ih", {"mouthStretchLeft": 0.8, "mouthStretchRight": 0.8, "jawOpen": 0.15}),
    "U": ("u", "ou", {"mouthPucker": 1.0}),
    "E": ("e", "ee", {"mouthStretchLeft": 0.5, "mouthStretchRight": 0.5, "jawOpen": 0.4}),
    "O": ("o", "oh", {"mouthFunnel": 1.0, "jawOpen": 0.6}),
    "Blink": ("blink", "blink", {"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0}),
}


def _sphere(centre, radii, n: int = 10, top_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A UV ellipsoid (or its upper half: a cap) as (vertices, triangles)."""
    th = np.linspace(0.0, np.pi / 2 if top_only else np.pi, n + 1)
    ph = np.linspace(0.0, 2 * np.pi, 2 * n, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    m = 2 * n
    f = [(i * m + j, (i + 1) * m + j, (i + 1) * m + (j + 1) % m) for i in range(n) for j in range(m)]
    f += [(i * m + j, (i + 1) * m + (j + 1) % m, i * m + (j + 1) % m) for i in range(n) for j in range(m)]
    return v * np.asarray(radii) + np.asarray(centre), np.asarray(f, np.int64)


def extra_meshes(rig: Rig, mouth: np.ndarray, width: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Static meshes around ``rig`` (``mouth``: mouth centre, ``width``: mouth width): the built-in
    eyes and teeth, a tongue behind the lips, a hair cap over the head."""
    from anytalk_rt.builtin import builtin_rig

    out = {k: (np.asarray(v, np.float64), np.asarray(f, np.int64)) for k, (v, f) in builtin_rig().extra_meshes.items()}
    out["tongue"] = _sphere(mouth + np.array([0.0, -0.1, -0.45]) * width, np.array([0.3, 0.08, 0.4]) * width, 6)
    lo, hi = rig.neutral.min(0), rig.neutral.max(0)
    c = (lo + hi) / 2
    out["hair"] = _sphere([c[0], hi[1] - 0.35 * (hi[1] - lo[1]), c[2] - 0.1 * (hi[2] - lo[2])],
                          (hi - lo) * np.array([0.56, 0.4, 0.56]), 10, top_only=True)
    return out


class _Blob:
    """glTF buffer, views and accessors being built."""

    def __init__(self) -> None:
        self.data, self.views, self.accessors = bytearray(), [], []

    def add(self, arr: np.ndarray, ctype: int, gtype: str, minmax: bool = False) -> int:
        raw = np.ascontiguousarray(arr).tobytes()
        self.data.extend(b"\x00" * (-len(self.data) % 4))
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)})
        self.data.extend(raw)
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": int(arr.shape[0]), "type": gtype}
        if minmax:
            acc.update(min=[float(x) for x in arr.min(0)], max=[float(x) for x in arr.max(0)])
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def primitive(self, v: np.ndarray, f: np.ndarray, deltas: np.ndarray | None = None) -> dict:
        p = {"attributes": {"POSITION": self.add(np.asarray(v, np.float32), 5126, "VEC3", True)},
             "indices": self.add(np.asarray(f, np.uint32).reshape(-1), 5125, "SCALAR"), "mode": 4}
        if deltas is not None:
            p["targets"] = [{"POSITION": self.add(np.asarray(d, np.float32), 5126, "VEC3", True)} for d in deltas]
        return p


def _write(path: Path, blob: _Blob, nodes: list, meshes: list, roots: list[int]) -> Path:
    doc = {"asset": {"version": "2.0", "generator": "anytalk-rt rig zoo"}, "scene": 0,
           "scenes": [{"nodes": roots}], "nodes": nodes, "meshes": meshes, "accessors": blob.accessors,
           "bufferViews": blob.views, "buffers": [{"byteLength": len(blob.data)}]}
    atomic_write_bytes(path, glb_bytes(doc, bytes(blob.data)))
    return path


def _lower_teeth(rig: Rig, teeth: tuple[np.ndarray, np.ndarray], jaw: str):
    """The lower half of ``teeth`` and its targets: all zero but ``jaw``, which moves each tooth
    vertex as the nearest face vertex moves."""
    v, f = teeth
    keep = np.flatnonzero(v[:, 1] < np.median(v[:, 1]))
    remap = -np.ones(len(v), np.int64)
    remap[keep] = np.arange(len(keep))
    tri = remap[f]
    tri = tri[(tri >= 0).all(1)]
    d = np.zeros((rig.n_shapes, len(keep), 3))
    j = rig.names.index(jaw)
    near = np.argmin(np.linalg.norm(rig.neutral[None] - v[keep][:, None], axis=2), axis=1)
    d[j] = rig.deltas[j][near]
    return v[keep], tri, d


def write_extras_glb(path, rig: Rig, extras: dict, jaw: str) -> Path:
    """``rig`` plus ``extras``; a lower-teeth mesh with all of the face's targets (only ``jaw``
    moves it) is node 0, so a loader picking "the mesh with most targets" by order gets it wrong."""
    blob = _Blob()
    names = list(rig.names)
    meshes = [{"name": "Teeth_Lower", "primitives": [blob.primitive(*_lower_teeth(rig, extras["teeth"], jaw))],
               "extras": {"targetNames": names}},
              {"name": "Head", "primitives": [blob.primitive(rig.neutral, rig.faces, rig.deltas)],
               "extras": {"targetNames": names}}]
    nodes = [{"name": "Teeth_Lower", "mesh": 0}, {"name": "Head", "mesh": 1}]
    for name in ("eyeLeft", "eyeRight", "tongue", "hair"):
        ev, ef = extras[name]
        meshes.append({"name": name, "primitives": [blob.primitive(ev, ef)]})
        nodes.append({"name": name, "mesh": len(meshes) - 1})
    return _write(Path(path), blob, nodes, meshes, list(range(len(nodes))))


def write_one_mesh_glb(path, rig: Rig, extras: dict, jaw: str) -> tuple[Path, int]:
    """One mesh whose primitives are the lower teeth (first), the face and the tongue, all with
    the face's targets (as single-mesh exports with a mouth-interior material). Returns the path
    and the loaded rig's index of the face's first vertex."""
    blob = _Blob()
    tv, tf, td = _lower_teeth(rig, extras["teeth"], jaw)
    gv, gf = extras["tongue"]
    prims = [blob.primitive(tv, tf, td), blob.primitive(rig.neutral, rig.faces, rig.deltas),
             blob.primitive(gv, gf, np.zeros((rig.n_shapes, len(gv), 3)))]
    meshes = [{"name": "Body", "primitives": prims, "extras": {"targetNames": list(rig.names)}}]
    return _write(Path(path), blob, [{"name": "Body", "mesh": 0}], meshes, [0]), len(tv)


def _quat(axis: np.ndarray, deg: float) -> np.ndarray:
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    h = np.radians(deg) / 2
    return np.concatenate([a * np.sin(h), [np.cos(h)]])


def write_split_glb(path, rig: Rig, split_y: float) -> tuple[Path, np.ndarray]:
    """The face as two primitives (triangles above / below ``split_y``, seam vertices in both)
    in a node with scale and rotation (the head ends up Z-up, facing -Y) whose parent is moved
    and scaled too. Returns the path and, per vertex of the loaded rig, the ``rig`` vertex it copies."""
    child = {"name": "Face", "mesh": 0, "scale": [0.5, 0.5, 0.5], "rotation": _quat([1, 0, 0], 90.0).tolist(),
             "translation": [0.0, 0.2, 0.0]}
    parent = {"name": "Armature", "children": [1], "scale": [40.0, 40.0, 40.0], "translation": [1.0, 2.0, -3.0]}
    blob = _Blob()
    centroid_y = rig.neutral[rig.faces].mean(1)[:, 1]
    prims, order = [], []
    for sel in (centroid_y >= split_y, centroid_y < split_y):
        tri = rig.faces[sel]
        used = np.unique(tri)
        remap = np.zeros(rig.n_vertices, np.int64)
        remap[used] = np.arange(len(used))
        prims.append(blob.primitive(rig.neutral[used], remap[tri], rig.deltas[:, used]))
        order.append(used)
    meshes = [{"name": "Face", "primitives": prims, "extras": {"targetNames": list(rig.names)}}]
    return _write(Path(path), blob, [parent, child], meshes, [0]), np.concatenate(order)


def write_zoo_vrm(path, rig: Rig, version: str, extras: dict | None = None) -> Path:
    """``rig`` (ARKit morph names) as VRM ``version`` ("0.x" faces -Z, "1.0" +Z) with
    :data:`VRM_EXPRESSIONS` bound to its morphs (weights 0..100 in 0.x, 0..1 in 1.0). ``extras``
    (static meshes) are written after the face; expressions that open the jaw also bind the
    teeth mesh's morph 0, as avatars whose teeth follow the jaw do (a loader must skip it)."""
    names = list(rig.names)
    extras = dict(extras or {})
    teeth = 1 + list(extras).index("teeth") if "teeth" in extras else None  # mesh and node index

    def more(mix: dict) -> list[tuple[int, float]]:
        return [(teeth, mix["jawOpen"])] if teeth is not None and "jawOpen" in mix else []

    if version == "0.x":
        groups = [{"name": g, "presetName": p0, "isBinary": False, "materialValues": [],
                   "binds": [{"mesh": 0, "index": names.index(m), "weight": 100.0 * w} for m, w in mix.items()]
                   + [{"mesh": k, "index": 0, "weight": 100.0 * w} for k, w in more(mix)]}
                  for g, (p0, _p1, mix) in VRM_EXPRESSIONS.items()]
        ext = {"VRM": {"specVersion": "0.0", "blendShapeMaster": {"blendShapeGroups": groups}}}
        turn = np.array([-1.0, 1.0, -1.0])
        rig = Rig(neutral=rig.neutral * turn, deltas=rig.deltas * turn, names=names, faces=rig.faces,
                  extra_meshes={k: (v * turn, f) for k, (v, f) in extras.items()}, rig_id=rig.rig_id)
    else:
        preset = {p1: {"isBinary": False,
                       "morphTargetBinds": [{"node": 0, "index": names.index(m), "weight": w} for m, w in mix.items()]
                       + [{"node": k, "index": 0, "weight": w} for k, w in more(mix)]}
                  for _g, (_p0, p1, mix) in VRM_EXPRESSIONS.items()}
        ext = {"VRMC_vrm": {"specVersion": "1.0", "expressions": {"preset": preset}}}
        rig = Rig(neutral=rig.neutral, deltas=rig.deltas, names=names, faces=rig.faces, extra_meshes=extras,
                  rig_id=rig.rig_id)
    return write_gltf(path, rig, fmt="glb", node_scale=1.5, node_translation=(0.0, 1.4, 0.0), extensions=ext,
                      generator=f"anytalk-rt rig zoo (VRM {json.dumps(version)})")
