"""glTF 2.0 / GLB morph-target rigs: parse the document, decode accessors, build a :class:`Rig`.

glTF support covers what face exporters produce: embedded (GLB) or external / data-URI
buffers (kept inside the rig's folder: :mod:`anytalk_rt.gltf_uri`), interleaved and
sparse accessors, ``KHR_mesh_quantization`` (integer positions and deltas, normalised
ints dequantised) and ``EXT_meshopt_compression`` (each compressed bufferView decoded
with :func:`meshopt.decode_gltf_buffer`, imported lazily).
The mesh with the most morph targets is the face (on a tie, the one with more vertices:
teeth often carry the face's target list); every other mesh becomes a static
``extra_mesh`` in world space. Positions take the full node transform, morph deltas
only its linear part. ``mesh.weights`` are animation defaults, not the neutral pose, so
the neutral is always all-zero weights.
"""
from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anytalk_rt.errors import RigError, require
from anytalk_rt.gltf_uri import read_buffer_uri
from anytalk_rt.rig import Rig

#: glTF componentType -> numpy dtype (little endian).
_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
              5125: np.uint32, 5126: np.float32}
#: Divisor that maps a normalised integer to [-1, 1] / [0, 1] (KHR_mesh_quantization).
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0, 5125: 4294967295.0}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_GLB_MAGIC = 0x46546C67
_JSON_CHUNK = 0x4E4F534A
_BIN_CHUNK = 0x004E4942



@dataclass
class GltfDocument:
    """A parsed glTF: its JSON plus buffers, with accessor decoding."""

    json: dict
    buffers: list[bytes | None]
    source: str

    def __post_init__(self) -> None:
        self._views: dict[int, bytes] = {}

    # -- raw data
    def view_bytes(self, index: int) -> bytes:
        """Bytes of bufferView ``index``, decompressed when it uses EXT_meshopt_compression."""
        if index in self._views:
            return self._views[index]
        try:
            view = self.json["bufferViews"][index]
        except (KeyError, IndexError):
            raise RigError(f"{self.source}: bufferView {index} does not exist (corrupt file)") from None
        ext = view.get("extensions", {}).get("EXT_meshopt_compression")
        if ext is not None:
            data = self._meshopt_view(ext)
        else:
            buf = self._buffer(view.get("buffer", 0))
            start = view.get("byteOffset", 0)
            data = buf[start:start + view["byteLength"]]
            if len(data) != view["byteLength"]:
                raise RigError(f"{self.source}: bufferView {index} runs past its buffer (truncated file)")
        self._views[index] = data
        return data

    def _buffer(self, index: int) -> bytes:
        if index >= len(self.buffers) or self.buffers[index] is None:
            raise RigError(f"{self.source}: buffer {index} has no data (missing .bin or "
                           "a meshopt fallback buffer without its compressed source)")
        return self.buffers[index]  # type: ignore[return-value]

    def _meshopt_view(self, ext: dict) -> bytes:
        meshopt = require("meshopt", "teacher")
        buf = self._buffer(ext.get("buffer", 0))
        start = ext.get("byteOffset", 0)
        raw = buf[start:start + ext["byteLength"]]
        count, stride, mode = ext["count"], ext["byteStride"], ext.get("mode", "ATTRIBUTES")
        filt = ext.get("filter", "NONE")
        try:
            out = meshopt.decode_gltf_buffer(raw, count, stride, mode, None if filt == "NONE" else filt)
        except Exception as exc:  # the decoder reports corrupt data with its own exception types
            raise RigError(f"{self.source}: cannot decode meshopt-compressed data ({exc})") from None
        out = np.asarray(out)
        if mode != "ATTRIBUTES":  # index modes return index values: store them as `stride` bytes each
            out = out.astype({2: "<u2", 4: "<u4"}.get(stride, "<u4"))
        return np.ascontiguousarray(out).tobytes()

    # -- accessors
    def accessor(self, index: int, dequantize: bool = True) -> np.ndarray:
        """Accessor ``index`` as an (count, ncomp) array (float64 when dequantised).

        Normalised integers are mapped to [0,1]/[-1,1]; other integers keep their values
        (quantised positions are undone by the node transform, as the glTF spec says).
        """
        try:
            acc = self.json["accessors"][index]
            ctype, count, ncomp = acc["componentType"], acc["count"], _NCOMP[acc["type"]]
            dtype = np.dtype(_COMPONENT[ctype]).newbyteorder("<")
        except (KeyError, IndexError, TypeError):
            raise RigError(f"{self.source}: accessor {index} is missing or malformed") from None
        if "bufferView" in acc:
            arr = self._strided(acc, dtype, count, ncomp)
        else:
            arr = np.zeros((count, ncomp), dtype)
        sparse = acc.get("sparse")
        if sparse:
            arr = arr.copy()
            idx_info, val_info = sparse["indices"], sparse["values"]
            n = sparse["count"]
            idt = np.dtype(_COMPONENT[idx_info["componentType"]]).newbyteorder("<")
            ib = self.view_bytes(idx_info["bufferView"])
            idx = np.frombuffer(ib, idt, count=n, offset=idx_info.get("byteOffset", 0))
            vb = self.view_bytes(val_info["bufferView"])
            vals = np.frombuffer(vb, dtype, count=n * ncomp, offset=val_info.get("byteOffset", 0))
            if idx.size and idx.max() >= count:
                raise RigError(f"{self.source}: sparse accessor {index} has indices out of range")
            arr[idx] = vals.reshape(n, ncomp)
        if not dequantize:
            return arr
        out = arr.astype(np.float64)
        if acc.get("normalized") and ctype in _NORM:
            out /= _NORM[ctype]
            if ctype in (5120, 5122):
                out = np.maximum(out, -1.0)  # the spec clamps the most negative code
        return out

    def _strided(self, acc: dict, dtype: np.dtype, count: int, ncomp: int) -> np.ndarray:
        view = self.json["bufferViews"][acc["bufferView"]]
        data = self.view_bytes(acc["bufferView"])
        offset = acc.get("byteOffset", 0)
        elem = dtype.itemsize * ncomp
        stride = view.get("byteStride") or elem
        need = offset + (count - 1) * stride + elem if count else 0
        if need > len(data):
            raise RigError(f"{self.source}: accessor data runs past its bufferView (corrupt file)")
        if count == 0:
            return np.zeros((0, ncomp), dtype)
        raw = np.frombuffer(data, np.uint8)
        rows = np.lib.stride_tricks.as_strided(raw[offset:], shape=(count, elem), strides=(stride, 1))
        return np.ascontiguousarray(rows).view(dtype).reshape(count, ncomp)

    # -- scene graph
    def node_matrices(self) -> dict[int, np.ndarray]:
        """World 4x4 matrix of every node reachable from the default scene."""
        nodes = self.json.get("nodes", [])
        scenes = self.json.get("scenes")
        if scenes:
            roots = scenes[self.json.get("scene", 0)].get("nodes", [])
        else:
            children = {c for n in nodes for c in n.get("children", [])}
            roots = [i for i in range(len(nodes)) if i not in children]
        out: dict[int, np.ndarray] = {}
        stack = [(r, np.eye(4)) for r in roots]
        while stack:
            i, parent = stack.pop()
            if i in out or i >= len(nodes):
                continue
            out[i] = parent @ _local_matrix(nodes[i])
            stack.extend((c, out[i]) for c in nodes[i].get("children", []))
        return out

    def parents(self) -> dict[int, int]:
        """Child node -> parent node."""
        return {c: i for i, n in enumerate(self.json.get("nodes", [])) for c in n.get("children", [])}


def _local_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # glTF is column-major
    t = np.asarray(node.get("translation", [0, 0, 0]), np.float64)
    x, y, z, w = node.get("rotation", [0, 0, 0, 1])
    s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = r * s
    m[:3, 3] = t
    return m


def read_gltf(path: str | os.PathLike) -> GltfDocument:
    """Parse a ``.glb`` or ``.gltf`` file (buffers included) or raise :class:`RigError`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RigError(f"{path}: rig not found") from None
    except OSError as exc:
        raise RigError(f"{path}: cannot read ({exc.strerror})") from None
    if data[:4] == struct.pack("<I", _GLB_MAGIC):
        doc_json, bin_chunk = _parse_glb(data, path)
    else:
        try:
            doc_json = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise RigError(f"{path}: not a glTF file (neither GLB nor glTF JSON); "
                           "export the character as glTF 2.0") from None
        bin_chunk = None
    if not isinstance(doc_json, dict) or "asset" not in doc_json:
        raise RigError(f"{path}: not a glTF 2.0 file (no 'asset' entry)")
    version = str(doc_json["asset"].get("version", ""))
    if not version.startswith("2"):
        raise RigError(f"{path}: glTF version {version or '?'} is not supported; re-export as glTF 2.0")
    buffers: list[bytes | None] = []
    for i, b in enumerate(doc_json.get("buffers", [])):
        uri = b.get("uri")
        if uri is None:
            # GLB: the first uri-less buffer is the BIN chunk; others are meshopt fallbacks.
            buffers.append(bin_chunk if i == 0 and bin_chunk is not None else None)
        else:
            buffers.append(read_buffer_uri(uri, path.parent, str(path), i))
    return GltfDocument(doc_json, buffers, str(path))


def _parse_glb(data: bytes, path: Path) -> tuple[dict, bytes | None]:
    if len(data) < 20:
        raise RigError(f"{path}: truncated GLB file")
    _, version, length = struct.unpack_from("<III", data, 0)
    if version != 2:
        raise RigError(f"{path}: GLB version {version} is not supported; re-export as glTF 2.0")
    pos, doc, binc = 12, None, None
    while pos + 8 <= min(length, len(data)):
        clen, ctype = struct.unpack_from("<II", data, pos)
        chunk = data[pos + 8:pos + 8 + clen]
        if len(chunk) != clen:
            raise RigError(f"{path}: truncated GLB chunk (file is cut short)")
        if ctype == _JSON_CHUNK and doc is None:
            try:
                doc = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, ValueError):
                raise RigError(f"{path}: GLB JSON chunk is corrupt") from None
        elif ctype == _BIN_CHUNK and binc is None:
            binc = chunk
        pos += 8 + clen + (-clen % 4)
    if doc is None:
        raise RigError(f"{path}: GLB file has no JSON chunk (corrupt file)")
    return doc, binc


def _triangles(doc: GltfDocument, prim: dict, n_vertices: int) -> np.ndarray:
    mode = prim.get("mode", 4)
    if "indices" in prim:
        idx = doc.accessor(prim["indices"], dequantize=False).reshape(-1).astype(np.int64)
    else:
        idx = np.arange(n_vertices, dtype=np.int64)
    if mode == 4:
        tri = idx[: len(idx) // 3 * 3].reshape(-1, 3)
    elif mode == 5:  # strip: alternate winding
        k = np.arange(max(len(idx) - 2, 0))
        a, b, c = idx[k], idx[k + 1], idx[k + 2]
        odd = (k % 2) == 1
        tri = np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=1)
    elif mode == 6:  # fan
        k = np.arange(1, max(len(idx) - 1, 1))
        tri = np.stack([np.full_like(k, idx[0]), idx[k], idx[k + 1]], axis=1) if len(idx) >= 3 else \
            np.zeros((0, 3), np.int64)
    else:
        return np.zeros((0, 3), np.int64)  # points/lines carry no surface
    if tri.size and tri.max() >= n_vertices:
        raise RigError(f"{doc.source}: triangle indices out of range (corrupt file)")
    return tri


def _transform(points: np.ndarray, m: np.ndarray, linear_only: bool = False) -> np.ndarray:
    out = points @ m[:3, :3].T
    return out if linear_only else out + m[:3, 3]


def _mesh_instances(doc: GltfDocument) -> list[tuple[int, int, np.ndarray, str]]:
    """(node, mesh, world matrix, display name) for every mesh instance in the scene."""
    nodes = doc.json.get("nodes", [])
    meshes = doc.json.get("meshes", [])
    parents = doc.parents()
    out = []
    for ni, m in sorted(doc.node_matrices().items()):
        node = nodes[ni]
        mi = node.get("mesh")
        if mi is None or mi >= len(meshes):
            continue
        name = node.get("name") or meshes[mi].get("name")
        p = parents.get(ni)
        if not name and p is not None:
            name = nodes[p].get("name")
        out.append((ni, mi, m, name or f"mesh{mi}"))
    return out


def load_gltf(path: str | os.PathLike) -> Rig:
    """Load a glTF 2.0 / GLB character: morph targets of the face mesh become blendshapes."""
    doc = read_gltf(path)
    rig, _ = gltf_rig(doc)
    return rig


def gltf_rig(doc: GltfDocument) -> tuple[Rig, int]:
    """Build a :class:`Rig` from a parsed document; also returns the face node's index."""
    meshes = doc.json.get("meshes", [])
    instances = _mesh_instances(doc)
    if not instances:
        raise RigError(f"{doc.source}: glTF has no mesh in its scene (nothing to animate)")

    def n_targets(mi: int) -> int:
        return max((len(p.get("targets", [])) for p in meshes[mi].get("primitives", [])), default=0)

    def n_morphed_vertices(mi: int) -> int:
        accs = doc.json.get("accessors", [])
        return sum(int(accs[p["attributes"]["POSITION"]].get("count", 0)) for p in meshes[mi].get("primitives", [])
                   if p.get("targets") and p.get("attributes", {}).get("POSITION", len(accs)) < len(accs))

    # Teeth and tongue meshes often carry the face's whole target list (zero but for the jaw):
    # on a tie the face is the mesh with more vertices, not the one that comes first.
    face = max(instances, key=lambda t: (n_targets(t[1]), n_morphed_vertices(t[1]), -t[0]))
    face_node, face_mesh, face_m, _ = face
    if n_targets(face_mesh) == 0:
        raise RigError(f"{doc.source}: no mesh has morph targets; export the face's blendshapes / "
                       "shape keys as glTF morph targets")
    mesh = meshes[face_mesh]
    n_shapes = n_targets(face_mesh)
    positions, deltas, faces, offset = [], [], [], 0
    for prim in mesh.get("primitives", []):
        targets = prim.get("targets", [])
        if "POSITION" not in prim.get("attributes", {}) or len(targets) != n_shapes:
            continue
        pos = doc.accessor(prim["attributes"]["POSITION"])
        tri = _triangles(doc, prim, len(pos))
        d = np.zeros((n_shapes, len(pos), 3))
        for k, t in enumerate(targets):
            if "POSITION" in t:
                d[k] = _transform(doc.accessor(t["POSITION"]), face_m, linear_only=True)
        positions.append(_transform(pos, face_m))
        deltas.append(d)
        faces.append(tri + offset)
        offset += len(pos)
    if not positions:
        raise RigError(f"{doc.source}: the morph-target mesh has no triangle primitive with positions")
    extras = mesh.get("extras") or {}
    names = extras.get("targetNames") or (mesh["primitives"][0].get("extras") or {}).get("targetNames")
    if not isinstance(names, list) or len(names) != n_shapes:
        names = [f"target{i}" for i in range(n_shapes)]
    node_extras = doc.json["nodes"][face_node].get("extras") or {}
    lm = extras.get("landmark_vertices", node_extras.get("landmark_vertices"))
    extra_meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for ni, mi, m, name in instances:
        if ni == face_node:
            continue
        vs, fs, off = [], [], 0
        for prim in meshes[mi].get("primitives", []):
            if "POSITION" not in prim.get("attributes", {}):
                continue
            p = doc.accessor(prim["attributes"]["POSITION"])
            vs.append(_transform(p, m))
            fs.append(_triangles(doc, prim, len(p)) + off)
            off += len(p)
        if vs:
            key = name if name not in extra_meshes else f"{name}_{ni}"
            extra_meshes[key] = (np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32))
    src = Path(doc.source)
    rig = Rig(neutral=np.concatenate(positions), deltas=np.concatenate(deltas, axis=1),
              names=[str(n) for n in names], faces=np.concatenate(faces),
              landmark_vertices=_landmark_array(lm, doc.source), extra_meshes=extra_meshes,
              rig_id=src.stem, source=doc.source)
    return rig, face_node


def _landmark_array(lm, source: str) -> np.ndarray | None:
    if lm is None:
        return None
    if not isinstance(lm, list) or len(lm) != 68 or not all(isinstance(i, int) for i in lm):
        raise RigError(f"{source}: 'landmark_vertices' in the glTF extras must be 68 integer vertex ids")
    return np.asarray(lm, np.int64)


def gltf_weight_animation(doc: GltfDocument, node: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The first animation channel driving ``node``'s morph weights: (times (F,), weights (F,N))."""
    for anim in doc.json.get("animations", []):
        for ch in anim.get("channels", []):
            tgt = ch.get("target", {})
            if tgt.get("node") == node and tgt.get("path") == "weights":
                sampler = anim["samplers"][ch["sampler"]]
                times = doc.accessor(sampler["input"]).reshape(-1)
                values = doc.accessor(sampler["output"]).reshape(-1)
                n = values.size // max(times.size, 1)
                if sampler.get("interpolation") == "CUBICSPLINE":
                    # in-tangent, value, out-tangent per key: keep the values
                    vals = values.reshape(times.size, 3, -1)[:, 1]
                    return times, vals
                return times, values[: times.size * n].reshape(times.size, n)
    return None
