"""Rig loading: one entry point for ``"builtin"``, ``.npz``, glTF/GLB, VRM and OBJ folders.

The formats live in their own modules (:mod:`anytalk_rt.gltf_read`,
:mod:`anytalk_rt.obj_io`, :mod:`anytalk_rt.vrm`, :mod:`anytalk_rt.builtin`); this one
only dispatches on the path and applies user-given landmark ids.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from anytalk_rt.errors import RigError
from anytalk_rt.gltf_read import load_gltf
from anytalk_rt.obj_io import load_obj_folder
from anytalk_rt.landmark_ids import with_landmark_ids
from anytalk_rt.rig import Rig


def load_rig(spec: str | os.PathLike, landmark_vertices: str | os.PathLike | Sequence[int] | None = None
             ) -> Rig:
    """Load a rig from ``"builtin"``, a ``.npz``, a ``.glb``/``.gltf``/``.vrm`` file or an OBJ folder.

    ``landmark_vertices`` (68 vertex ids, or a JSON file holding them) overrides the
    ids stored with the rig. Raises :class:`RigError` with a one-line message on bad input.
    """
    if str(spec) == "builtin":
        from anytalk_rt.builtin import builtin_rig

        rig = builtin_rig()
    else:
        path = Path(spec)
        if not path.exists():
            raise RigError(f"{path}: rig not found (give a .glb/.gltf, .npz, an OBJ folder or 'builtin')")
        if path.is_dir():
            rig = load_obj_folder(path)
        elif path.suffix.lower() == ".obj":
            rig = load_obj_folder(path.parent)
        elif path.suffix.lower() == ".npz":
            rig = Rig.load_npz(path)
        elif path.suffix.lower() in (".glb", ".gltf"):
            rig = load_gltf(path)
        elif path.suffix.lower() == ".vrm":
            from anytalk_rt.vrm import load_vrm

            return load_vrm(path, landmark_vertices)  # keeps the VRM expression rig type
        else:
            raise RigError(f"{path}: unknown rig format '{path.suffix}' "
                           "(use .glb/.gltf/.vrm, .npz, an OBJ folder or 'builtin')")
    if landmark_vertices is not None:
        rig = with_landmark_ids(rig, landmark_vertices)
    return rig
