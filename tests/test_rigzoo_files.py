"""Rig zoo files as users have them (extra meshes, split primitives, VRM, 12 shapes): fast checks.

Each case is written to a file, read back with ``load_rig`` and given landmarks with no
hand-given ids; the landmarks must sit on the face (not the teeth or tongue) and pass the
rig checks. The end-to-end retarget of the hardest case is in test_retarget_zoo.py.
"""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.bench.rigzoo import FILE_CASES, GROUPS, SUBSET12, file_rig, landmark_group_errors, zoo_rig

pytest.importorskip("dlib")

#: Per-group bounds (mouth widths), as tests/test_auto_landmarks.py.
BOUNDS = {"jaw": 0.2, "brows": 0.35, "nose": 0.15, "eyes": 0.15, "outer_lips": 0.12, "inner_lips": 0.1}
#: the shape that parts the lips, per case (found by motion, not by name)
OPENER = {"extras": "jawOpen", "one_mesh": "jawOpen", "split": "jawOpen", "vrm0": "A", "vrm1": "aa", "subset12": "jawOpen"}


@pytest.fixture(scope="module")
def zoo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("rigzoo_files")


def builtin_hand():
    from anytalk_rt.builtin import builtin_rig

    return builtin_rig().landmark_vertices


def _load(case, folder):
    if case == "subset12":
        return zoo_rig("plain", shapes=SUBSET12), builtin_hand()
    return file_rig(case, folder / case)


def test_glb_face_is_the_head_not_the_teeth_with_the_same_targets(zoo_dir):
    """The lower teeth come first in the file and carry all 20 targets: the head is still the face."""
    rig, _hand = file_rig("extras", zoo_dir / "pick")
    assert rig.n_vertices == zoo_rig("plain").n_vertices
    assert {"Teeth_Lower", "tongue", "hair", "eyeLeft", "eyeRight"} <= set(rig.extra_meshes)
    np.testing.assert_allclose(rig.neutral, zoo_rig("plain").neutral, atol=1e-6)


def test_split_glb_joins_its_primitives_in_world_space(zoo_dir):
    rig, _hand = file_rig("split", zoo_dir / "join")
    base = zoo_rig("plain")
    assert rig.n_vertices > base.n_vertices and rig.n_shapes == base.n_shapes  # seam vertices twice
    size = np.ptp(rig.neutral, axis=0)
    assert size[2] > 15 * np.ptp(base.neutral[:, 1])  # Z-up (node rotation), 20x the head (node scales)


@pytest.mark.parametrize("case", [*FILE_CASES, "subset12"])
def test_zoo_file_landmarks_on_the_face(zoo_dir, case):
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.train_distill.teacher.rig_checks import check_rig, ensure_landmarks, solve_mask

    rig, hand = _load(case, zoo_dir)
    turned, how = ensure_landmarks(rig)
    assert how.startswith("auto (dlib")
    ids = turned.landmark_vertices
    assert ids.max() < rig.n_vertices and ids[62] != ids[66]  # lips apart
    if case == "one_mesh":  # on the face primitive, not the teeth before it or the tongue after it
        first = int(hand[0] - builtin_hand()[0])
        assert first > 0 and ids.min() >= first and ids.max() < first + zoo_rig("plain").n_vertices
    rl = RigLandmarks(turned)
    check_rig(turned, rl, solve_mask(turned))
    opener = turned.names.index(OPENER[case])
    d = turned.deltas[opener]
    assert d[ids[66], :].any() and np.linalg.norm(d[ids[66]]) > np.linalg.norm(d[ids[62]])  # 66 on the jaw's lip
    errs = landmark_group_errors(turned, ids, hand)
    assert all(errs[g] < BOUNDS[g] for g in GROUPS), errs
