"""OBJ folder rigs: ``neutral.obj`` plus one OBJ per shape with the same vertex order."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.landmark_ids import read_landmark_ids
from anytalk_rt.rig import Rig


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V,3) and triangles (T,3) of a Wavefront OBJ (polygons fan-triangulated)."""
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    try:
        text = path.read_text(errors="strict")
    except FileNotFoundError:
        raise RigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError):
        raise RigError(f"{path}: not a text OBJ file") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif parts[0] == "f":
                idx = []
                for tok in parts[1:]:
                    i = int(tok.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                tris.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
        except (ValueError, IndexError):
            raise RigError(f"{path}:{lineno}: malformed OBJ line '{line.strip()[:40]}'") from None
    if not verts:
        raise RigError(f"{path}: no vertices ('v' lines): not a mesh")
    v = np.asarray(verts, np.float64)
    f = np.asarray(tris, np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise RigError(f"{path}: face indices out of range")
    return v, f


def load_obj_folder(folder: str | os.PathLike) -> Rig:
    """``neutral.obj`` plus one ``<shape>.obj`` per blendshape (same vertex order).

    An optional ``landmarks.json`` in the folder gives the 68 landmark vertex ids.
    """
    folder = Path(folder)
    neutral_path = folder / "neutral.obj"
    if not neutral_path.is_file():
        raise RigError(f"{folder}: OBJ rig folder needs 'neutral.obj' plus one <shape>.obj per blendshape")
    neutral, faces = read_obj(neutral_path)
    shape_files = sorted(p for p in folder.glob("*.obj") if p.name != "neutral.obj")
    if not shape_files:
        raise RigError(f"{folder}: no blendshape OBJs next to neutral.obj (one <shape>.obj per shape)")
    deltas = np.zeros((len(shape_files), len(neutral), 3))
    for k, p in enumerate(shape_files):
        v, _ = read_obj(p)
        if len(v) != len(neutral):
            raise RigError(f"{p}: has {len(v)} vertices but neutral.obj has {len(neutral)}; every "
                           "blendshape OBJ must keep the neutral's vertices and order")
        deltas[k] = v - neutral
    lm_path = folder / "landmarks.json"
    lm = np.asarray(read_landmark_ids(lm_path), np.int64) if lm_path.is_file() else None
    return Rig(neutral=neutral, deltas=deltas, names=[p.stem for p in shape_files], faces=faces,
               landmark_vertices=lm, rig_id=folder.name, source=str(folder))


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a minimal OBJ (``v`` and ``f`` lines) atomically."""
    lines = [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in np.asarray(vertices, np.float64)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces, np.int64)]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def save_obj_folder(rig: Rig, folder: str | os.PathLike) -> None:
    """Write ``rig`` as an OBJ folder that :func:`load_obj_folder` reads back."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_obj(folder / "neutral.obj", rig.neutral, rig.faces)
    for name, d in zip(rig.names, rig.deltas):
        write_obj(folder / f"{name}.obj", rig.neutral + d, rig.faces)
    if rig.landmark_vertices is not None:
        (folder / "landmarks.json").write_text(json.dumps([int(i) for i in rig.landmark_vertices]))
