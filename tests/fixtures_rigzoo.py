"""Rigs as users have them (definitions in :mod:`anytalk_rt.bench.rigzoo`) and their OBJ folder.

* ``obj_head_dir`` (session): the untransformed zoo rig written as an OBJ folder.
"""
from __future__ import annotations

import pytest

from anytalk_rt.bench.rigzoo import OBJ_SHAPES, RENAMED, TRANSFORMS, zoo_rig

__all__ = ["OBJ_SHAPES", "RENAMED", "TRANSFORMS", "zoo_rig", "obj_head_dir"]


@pytest.fixture(scope="session")
def obj_head_dir(tmp_path_factory):
    """The plain closed-mouth OBJ folder of the built-in head (neutral.obj + 20 shape OBJs)."""
    from anytalk_rt.obj_io import save_obj_folder

    folder = tmp_path_factory.mktemp("rigzoo") / "facecap_obj"
    save_obj_folder(zoo_rig("plain"), folder)
    return folder
