"""Write a :class:`~anytalk_rt.rig.Rig` as an uncompressed glTF 2.0 (``.glb`` or ``.gltf``).

The counterpart of :func:`anytalk_rt.gltf_read.load_gltf`: the face becomes one mesh whose
morph targets are the rig's blendshapes (names in ``mesh.extras.targetNames``, the
Blender/three.js convention), the 68 landmark vertex ids go in
``mesh.extras.landmark_vertices``, and every ``extra_mesh`` becomes a static named node.
Reading the file back with :func:`~anytalk_rt.rig_io.load_rig` gives the rig again (float32
positions) in world space, whatever node transform was asked for: positions are stored in
the face node's local frame, the node carries the transform.

numpy only; used by the tests' rig fixtures and ``scripts/retarget_check.py``.
"""
from __future__ import annotations

import base64
import json
import os
import struct
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anytalk_rt.atomic import atomic_write_bytes, atomic_write_text
from anytalk_rt.errors import RigError
from anytalk_rt.rig import Rig

_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion ``(x, y, z, w)`` (glTF's order)."""
    x, y, z, w = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def write_gltf(path: str | os.PathLike, rig: Rig, *, fmt: str | None = None, node_scale: float = 1.0,
               node_translation: Sequence[float] = (0.0, 0.0, 0.0),
               node_rotation: Sequence[float] | None = None,
               default_weights: Sequence[float] | None = None,
               extensions: dict[str, Any] | None = None,
               generator: str = "anytalk-rt") -> Path:
    """Write ``rig`` (world space) as glTF 2.0 and return the path; the file is written atomically.

    Args:
        path: output file; its folder must exist.
        rig: the rig; its neutral, deltas, names, faces, landmark ids and extra meshes are written.
        fmt: ``"glb"`` (binary) or ``"gltf"`` (JSON with the buffer as a base64 data URI);
            default: ``gltf`` for a ``.gltf`` path, else ``glb`` (``.glb``, ``.vrm``).
        node_scale: uniform scale of the face node (positions are stored divided by it).
        node_translation: translation of the face node.
        node_rotation: unit quaternion ``(x, y, z, w)`` of the face node (default none).
        default_weights: ``mesh.weights`` (animation defaults; loaders must not treat them as
            the neutral pose); omitted when ``None``.
        extensions: top-level glTF ``extensions`` (for instance a VRM extension); their keys
            are listed in ``extensionsUsed``.
        generator: ``asset.generator``.

    Raises :class:`~anytalk_rt.errors.RigError` (one line) for an unknown ``fmt``, a
    non-positive scale, a non-unit rotation or a ``default_weights`` of the wrong length.
    """
    path = Path(path)
    fmt = fmt or ("gltf" if path.suffix.lower() == ".gltf" else "glb")
    if fmt not in ("glb", "gltf"):
        raise RigError(f"{path}: unknown glTF format {fmt!r}; use 'glb' or 'gltf'")
    if not node_scale > 0:
        raise RigError(f"{path}: node_scale must be > 0, got {node_scale}")
    rot = np.eye(3)
    if node_rotation is not None:
        q = np.asarray(node_rotation, np.float64)
        if q.shape != (4,) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-6:
            raise RigError(f"{path}: node_rotation must be a unit quaternion (x, y, z, w)")
        rot = quaternion_matrix(q)
    if default_weights is not None and len(default_weights) != rig.n_shapes:
        raise RigError(f"{path}: {len(default_weights)} default weights for {rig.n_shapes} shapes")

    blob = bytearray()
    views: list[dict] = []
    accessors: list[dict] = []

    def add(arr: np.ndarray, ctype: int, gtype: str, target: int, minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        blob.extend(b"\x00" * (-len(blob) % 4))
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), "target": target})
        blob.extend(data)
        acc: dict[str, Any] = {"bufferView": len(views) - 1, "componentType": ctype,
                               "count": int(arr.shape[0]), "type": gtype}
        if minmax:  # required by the spec for POSITION accessors
            acc["min"] = [float(x) for x in arr.min(0)]
            acc["max"] = [float(x) for x in arr.max(0)]
        accessors.append(acc)
        return len(accessors) - 1

    t = np.asarray(node_translation, np.float64).reshape(3)
    # local = R^T (world - t) / s (row vectors: p @ R == R^T p)
    pos = (((rig.neutral.astype(np.float64) - t) @ rot) / node_scale).astype(np.float32)
    targets = [{"POSITION": add(((d.astype(np.float64) @ rot) / node_scale).astype(np.float32),
                                _FLOAT, "VEC3", _ARRAY_BUFFER, True)} for d in rig.deltas]
    prim = {"attributes": {"POSITION": add(pos, _FLOAT, "VEC3", _ARRAY_BUFFER, True)},
            "indices": add(rig.faces.astype(np.uint32).reshape(-1), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER),
            "mode": 4, "targets": targets}
    extras: dict[str, Any] = {"targetNames": list(rig.names)}
    if rig.landmark_vertices is not None:
        extras["landmark_vertices"] = [int(i) for i in rig.landmark_vertices]
    face: dict[str, Any] = {"name": "face", "primitives": [prim], "extras": extras}
    if default_weights is not None:
        face["weights"] = [float(w) for w in default_weights]
    node: dict[str, Any] = {"name": "face", "mesh": 0}
    if node_scale != 1.0:
        node["scale"] = [float(node_scale)] * 3
    if np.any(t):
        node["translation"] = t.tolist()
    if node_rotation is not None:
        node["rotation"] = [float(v) for v in node_rotation]
    meshes, nodes = [face], [node]
    for name, (v, f) in rig.extra_meshes.items():
        p = {"attributes": {"POSITION": add(np.asarray(v, np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, True)},
             "indices": add(np.asarray(f, np.uint32).reshape(-1), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER)}
        meshes.append({"name": name, "primitives": [p]})
        nodes.append({"name": name, "mesh": len(meshes) - 1})
    doc: dict[str, Any] = {"asset": {"version": "2.0", "generator": generator},
                           "scene": 0, "scenes": [{"nodes": list(range(len(nodes)))}], "nodes": nodes,
                           "meshes": meshes, "accessors": accessors, "bufferViews": views,
                           "buffers": [{"byteLength": len(blob)}]}
    if extensions:
        doc["extensionsUsed"] = sorted(extensions)
        doc["extensions"] = extensions
    if fmt == "gltf":
        doc["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                    + base64.b64encode(bytes(blob)).decode("ascii"))
        atomic_write_text(path, json.dumps(doc))
    else:
        atomic_write_bytes(path, glb_bytes(doc, bytes(blob)))
    return path


def glb_bytes(doc: dict[str, Any], blob: bytes) -> bytes:
    """A GLB container of a glTF JSON ``doc`` and its binary buffer ``blob`` (buffer 0, no uri)."""
    js = json.dumps(doc).encode("utf-8")
    js += b" " * (-len(js) % 4)
    bin_ = blob + b"\x00" * (-len(blob) % 4)
    out = struct.pack("<III", _GLB_MAGIC, 2, 12 + 8 + len(js) + 8 + len(bin_))
    return out + struct.pack("<II", len(js), _JSON_CHUNK) + js + struct.pack("<II", len(bin_), _BIN_CHUNK) + bin_
