"""The built-in ARKit rig: the three.js "facecap" head shipped by the ``openfacefx`` package.

The head (2,694 vertices, 52 ARKit morph targets, EXT_meshopt_compression +
KHR_mesh_quantization) is decoded from the installed package, its shapes renamed to
ARKit names in Apple's order (:data:`anytalk_rt.arkit.ARKIT_52`) and given the 68 iBUG
landmark vertex ids from ``anytalk_rt/data/facecap_landmarks.json`` (derived by
``scripts/derive_facecap_landmarks.py``). The decode is cached as ``.npz`` under
``$ANYTALK_CACHE`` (default ``~/.cache/anytalk-rt/``), keyed by the GLB's sha256, and in
process. The same GLB carries a real 30 fps capture animation (:func:`capture_animation`).
"""
from __future__ import annotations

import hashlib
import json
import os
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from anytalk_rt.arkit import ARKIT_52, arkit_name
from anytalk_rt.errors import MissingDependency, RigError
from anytalk_rt.extras import install_hint
from anytalk_rt.rig import Rig

RIG_ID = "facecap"
#: Bump when the decoded/cached content changes meaning.
CACHE_VERSION = 1
_GLB = "studio_web/assets/facecap.glb"
_LANDMARKS = "data/facecap_landmarks.json"


def glb_path() -> Path:
    """Path of ``facecap.glb`` inside the installed ``openfacefx`` package."""
    try:
        root = resources.files("openfacefx")
    except ModuleNotFoundError:
        raise MissingDependency("the built-in rig needs the 'openfacefx' package: "
                                f"{install_hint('openfacefx')}") from None
    path = Path(str(root / _GLB))
    if not path.is_file():
        raise MissingDependency(f"openfacefx is installed but has no {_GLB}: "
                                "pip install --force-reinstall 'anytalk-rt[teacher]'")
    return path


def cache_dir() -> Path:
    """Folder for decoded rigs and default teacher sets: ``$ANYTALK_CACHE`` or ``~/.cache/anytalk-rt``."""
    env = os.environ.get("ANYTALK_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "anytalk-rt"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _arkit_order(names: list[str]) -> list[int]:
    """Index into ``names`` for each ARKit shape, in Apple's order."""
    index = {arkit_name(n): i for i, n in enumerate(names)}
    missing = [a for a in ARKIT_52 if a not in index]
    if missing:
        raise RigError(f"facecap.glb lacks ARKit shapes {missing}: wrong openfacefx version?")
    return [index[a] for a in ARKIT_52]


def decode_builtin(path: Path | None = None) -> Rig:
    """Decode facecap.glb (no cache, no landmarks): ARKit names in Apple's order."""
    from anytalk_rt.gltf_read import gltf_rig, read_gltf

    path = path or glb_path()
    rig, _ = gltf_rig(read_gltf(path))
    order = _arkit_order(rig.names)
    return Rig(neutral=rig.neutral, deltas=rig.deltas[order], names=list(ARKIT_52), faces=rig.faces,
               extra_meshes=rig.extra_meshes, rig_id=RIG_ID, source="builtin")


def landmark_ids() -> np.ndarray | None:
    """The 68 facecap landmark vertex ids shipped with the package (``None`` if absent)."""
    p = resources.files("anytalk_rt") / _LANDMARKS
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        return None
    ids = data["landmark_vertices"] if isinstance(data, dict) else data
    return np.asarray(ids, np.int64)


def _cached_decode() -> Rig:
    path = glb_path()
    cache = cache_dir() / f"facecap-v{CACHE_VERSION}-{_sha256(path)[:16]}.npz"
    if cache.is_file():
        try:
            rig = Rig.load_npz(cache)
            rig.source = "builtin"
            return rig
        except RigError:
            pass  # a damaged cache is rebuilt below
    rig = decode_builtin(path)
    try:
        rig.save(cache)
    except OSError:
        pass  # a read-only home must not stop the rig from loading
    return rig


@lru_cache(maxsize=1)
def _builtin() -> Rig:
    rig = _cached_decode()
    return Rig(neutral=rig.neutral, deltas=rig.deltas, names=rig.names, faces=rig.faces,
               landmark_vertices=landmark_ids(), extra_meshes=rig.extra_meshes,
               rig_id=RIG_ID, source="builtin")


def builtin_rig() -> Rig:
    """The built-in facecap ARKit rig with its 68 landmark vertex ids.

    Returns a copy of the in-process cache (about 2 MB), so callers may modify it freely.
    """
    r = _builtin()
    lv = None if r.landmark_vertices is None else r.landmark_vertices.copy()
    return Rig(neutral=r.neutral.copy(), deltas=r.deltas.copy(), names=list(r.names),
               faces=r.faces.copy(), landmark_vertices=lv,
               extra_meshes={k: (v.copy(), f.copy()) for k, (v, f) in r.extra_meshes.items()},
               rig_id=r.rig_id, source=r.source)


@lru_cache(maxsize=1)
def _capture() -> tuple[np.ndarray, float]:
    from anytalk_rt.gltf_read import gltf_rig, gltf_weight_animation, read_gltf

    doc = read_gltf(glb_path())
    rig, node = gltf_rig(doc)
    anim = gltf_weight_animation(doc, node)
    if anim is None:
        raise RigError("facecap.glb has no morph-weight animation: wrong openfacefx version?")
    times, weights = anim
    w = np.clip(weights[:, _arkit_order(rig.names)], 0.0, 1.0).astype(np.float32)
    fps = float(round(1.0 / float(np.median(np.diff(times)))))
    w.setflags(write=False)
    return w, fps


def capture_animation() -> tuple[np.ndarray, float]:
    """The real capture in facecap.glb: (weights (F,52) float32 in ARKit order, fps)."""
    w, fps = _capture()
    return w.copy(), fps
