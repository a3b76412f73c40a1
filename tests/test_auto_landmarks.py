"""Automatic landmark vertices on rigs nobody prepared: lips on their own lips, plausibility."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from anytalk_rt.errors import AnyTalkError, RigError
from anytalk_rt.bench.rigzoo import GROUPS, landmark_group_errors
from anytalk_rt.landmarks import RigLandmarks
from fixtures_rigzoo import OBJ_SHAPES, RENAMED, TRANSFORMS, zoo_rig

dlib = pytest.importorskip("dlib")

#: Per-group bounds (mouth widths) on the mean distance to the hand-assigned vertices: about
#: twice what the plain rig measures (docs/RETARGET.md; tilted copies measure up to 0.1 on the
#: eyes), so a regression shows.
BOUNDS = {"jaw": 0.2, "brows": 0.35, "nose": 0.15, "eyes": 0.15, "outer_lips": 0.12, "inner_lips": 0.1}


@pytest.fixture(scope="module")
def detector():
    from anytalk_rt.train_distill.teacher.video.landmark_detect import get_detector

    try:
        return get_detector("dlib")
    except AnyTalkError as exc:  # predictor file missing
        pytest.skip(str(exc))


@pytest.mark.parametrize("transform", list(TRANSFORMS))
@pytest.mark.parametrize("renamed", [False, True])
def test_inner_lips_land_on_opposite_lips(detector, transform, renamed):
    """A closed-mouth neutral at any scale, place and orientation: 62 on the upper lip, 66 on
    the lower, parted by the jaw shape; Z-up, -Z-facing and rolled rigs come back upright."""
    from anytalk_rt.train_distill.teacher.rig_checks import MIN_OPENING, check_rig, opening_per_shape, solve_mask
    from anytalk_rt.train_distill.teacher.video.rig_orient import frontal_landmarks

    rig, found, turned = frontal_landmarks(zoo_rig(transform, renamed=renamed), detector)
    assert turned == (transform in ("z_up", "face_minus_z", "roll15"))
    assert found.ids[62] != found.ids[66]
    jaw = OBJ_SHAPES.index("jawOpen")
    assert found.lip_shape == jaw  # found by what it does to the mouth, whatever its name
    rig = dataclasses.replace(rig, landmark_vertices=found.ids)
    rl = RigLandmarks(rig)
    assert opening_per_shape(rl)[jaw] > 10 * MIN_OPENING
    check_rig(rig, rl, solve_mask(rig))
    errs = landmark_group_errors(rig, found.ids)
    assert all(errs[g] < BOUNDS[g] for g in GROUPS), errs


def test_renamed_shapes_are_not_arkit():
    rig = zoo_rig("plain", renamed=True)
    assert not rig.arkit_coverage() and rig.opening_shapes() == []
    assert RENAMED["jawOpen"] == "Jaw_Drop"


def _hand_px():
    from anytalk_rt.builtin import builtin_rig

    return RigLandmarks(builtin_rig()).base.copy()


def test_plausibility_accepts_the_hand_assigned_landmarks():
    from anytalk_rt.train_distill.teacher.video.lip_sides import landmark_problems

    assert landmark_problems(_hand_px()) == []


def test_plausibility_names_what_is_wrong():
    from anytalk_rt.train_distill.teacher.video.lip_sides import check_landmarks, landmark_problems

    px = _hand_px()
    mirrored = px.copy()
    mirrored[:, 0] = 512 - mirrored[:, 0]
    assert any("left and right swapped" in p for p in landmark_problems(mirrored))
    flipped = px.copy()
    flipped[:, 1] = 512 - flipped[:, 1]
    assert any("brows above eyes" in p for p in landmark_problems(flipped))
    corners = px.copy()
    corners[[48, 51]] = corners[[51, 48]]
    assert any("mouth corners" in p for p in landmark_problems(corners))
    with pytest.raises(RigError, match="implausible.*--landmark-vertices") as exc:
        check_landmarks("r.glb", mirrored)
    assert "\n" not in str(exc.value)


def test_plausibility_catches_both_inner_lips_on_one_lip():
    """The old assignment (62 and 66 on the same lower-lip vertex) is refused."""
    from anytalk_rt.builtin import builtin_rig
    from anytalk_rt.train_distill.teacher.video.lip_sides import find_lip_sides, landmark_problems
    from anytalk_rt.train_distill.teacher.video.render import Renderer

    rig = builtin_rig()
    r = Renderer(rig, size=512)
    ids = rig.landmark_vertices.copy()
    px = r.project(rig.neutral[ids])
    sides = find_lip_sides(rig, r.project, px)
    assert rig.names[sides.shape] == "jawOpen"
    assert landmark_problems(px, sides, ids) == []
    ids[62] = ids[66]
    bad = landmark_problems(r.project(rig.neutral[ids]), sides, ids)
    assert any("62 on the wrong lip" in p for p in bad) and any("do not part" in p for p in bad)


def test_turned_rig_keeps_its_ids_and_weights_meaning():
    """Turning is rigid: a Z-up copy comes back with the plain rig's vertices, up to scale."""
    from anytalk_rt.train_distill.teacher.rig_checks import ensure_landmarks

    plain, how_plain = ensure_landmarks(zoo_rig("plain"))
    zup, how = ensure_landmarks(zoo_rig("z_up"))
    assert how_plain == "auto (dlib)" and how == "auto (dlib, turned to face the camera)"
    np.testing.assert_array_equal(plain.landmark_vertices, zup.landmark_vertices)
    np.testing.assert_allclose(zup.neutral, plain.neutral, atol=1e-6)


def test_axis_orientations_are_the_24_rotations():
    from anytalk_rt.train_distill.teacher.video.rig_orient import axis_orientations

    rots = axis_orientations()
    assert len(rots) == 24 and np.allclose(rots[0], np.eye(3))
    assert all(np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0) for r in rots)
