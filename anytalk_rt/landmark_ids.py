"""User-given landmark vertex ids: 68 ids from a JSON file or a list, applied to a rig."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.rig import Rig


def with_landmark_ids(rig: Rig, spec: str | os.PathLike | Sequence[int]) -> Rig:
    """A copy of ``rig`` whose 68 landmark vertex ids are ``spec`` (ids or a JSON file of them)."""
    ids = read_landmark_ids(spec) if isinstance(spec, (str, os.PathLike)) else list(spec)
    return Rig(neutral=rig.neutral, deltas=rig.deltas, names=rig.names, faces=rig.faces,
               landmark_vertices=np.asarray(ids, np.int64), extra_meshes=rig.extra_meshes,
               rig_id=rig.rig_id, source=rig.source)


def read_landmark_ids(path: str | os.PathLike) -> list[int]:
    """68 vertex ids from a JSON file: a list, or an object with ``landmark_vertices``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RigError(f"{path}: landmark file not found") from None
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise RigError(f"{path}: landmark file is not JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("landmark_vertices")
    if not isinstance(data, list) or len(data) != 68 or not all(isinstance(i, int) for i in data):
        raise RigError(f"{path}: expected 68 integer vertex ids (a list or {{'landmark_vertices': [...]}})")
    return data
