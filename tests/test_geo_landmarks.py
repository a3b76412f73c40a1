"""Landmarks without a face detector: the geometric fallback for faces dlib does not read."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from anytalk_rt.bench.rigzoo import landmark_group_errors, styled_rig
from fixtures_rigzoo import OBJ_SHAPES, zoo_rig

from anytalk_rt.errors import RigError
from anytalk_rt.rig import Rig

#: Mouth-landmark bounds (mean distance to the hand-assigned vertices, mouth widths of the
#: rig's own frontal view): about twice what is measured (docs/RETARGET.md).
PLAIN_BOUNDS = {"outer_lips": 0.03, "inner_lips": 0.03}
ANIME_BOUNDS = {"outer_lips": 0.25, "inner_lips": 0.03}


def _geo(rig):
    from anytalk_rt.train_distill.teacher.rig_checks import solve_mask
    from anytalk_rt.train_distill.teacher.video.geo_landmarks import geometric_landmarks

    return geometric_landmarks(rig, solve_mask(rig))


@pytest.mark.parametrize("transform", ["plain", "scale0.01", "z_up", "face_minus_z", "roll15", "pitch15"])
def test_geometric_mouth_landmarks_match_the_hand_assigned(transform):
    rig, found, turned = _geo(zoo_rig(transform))
    assert turned == (transform in ("z_up", "face_minus_z", "roll15"))
    assert found.lip_shape == OBJ_SHAPES.index("jawOpen")
    assert found.ids[62] != found.ids[66]
    errs = landmark_group_errors(rig, found.ids)
    bounds = PLAIN_BOUNDS if transform not in ("roll15", "pitch15") else {g: 2 * b for g, b in PLAIN_BOUNDS.items()}
    assert all(errs[g] < b for g, b in bounds.items()), errs
    assert _chin_error(rig, found.ids) < 0.15  # talk landmarks 7/9 (measured 0.03-0.09)


def _chin_error(rig, ids) -> float:
    """Mean distance of chin landmarks 7/9 from the hand-assigned ones (mouth widths)."""
    from anytalk_rt.landmarks import RigLandmarks

    a = RigLandmarks(dataclasses.replace(rig, landmark_vertices=ids))
    h = RigLandmarks(dataclasses.replace(rig, landmark_vertices=zoo_rig_hand_ids()))
    return float(np.linalg.norm(a.base[[7, 9]] - h.base[[7, 9]], axis=1).mean() / h.width_px)


def test_anime_face_dlib_fails_and_the_fallback_retargets_its_mouth():
    """The anime-like warp of the head: dlib reads no plausible face in any orientation; the
    fallback's lips sit on the hand-assigned ones and pass the rig checks."""
    pytest.importorskip("dlib")
    from anytalk_rt.train_distill.teacher.rig_checks import (
        check_rig,
        ensure_landmarks,
        opening_per_shape,
        solve_mask,
    )
    from anytalk_rt.train_distill.teacher.video.landmark_detect import get_detector
    from anytalk_rt.train_distill.teacher.video.rig_orient import frontal_landmarks

    from anytalk_rt.errors import AnyTalkError
    from anytalk_rt.landmarks import RigLandmarks

    try:
        detector = get_detector("dlib")
    except AnyTalkError as exc:
        pytest.skip(str(exc))
    anime = styled_rig()
    with pytest.raises(RigError):
        frontal_landmarks(anime, detector)
    rig, how = ensure_landmarks(anime)
    assert how == "auto (geometric, no face detector)"
    errs = landmark_group_errors(rig, rig.landmark_vertices)
    assert all(errs[g] < b for g, b in ANIME_BOUNDS.items()), errs
    assert _chin_error(rig, rig.landmark_vertices) < 0.15
    rl = RigLandmarks(rig)
    check_rig(rig, rl, solve_mask(rig))
    hand = RigLandmarks(dataclasses.replace(rig, landmark_vertices=zoo_rig_hand_ids()))
    jaw = OBJ_SHAPES.index("jawOpen")
    assert opening_per_shape(rl)[jaw] > 0.8 * opening_per_shape(hand)[jaw]
    assert abs(rl.width_px / hand.width_px - 1.0) < 0.15  # the feature unit (measured: 8% narrower)


def zoo_rig_hand_ids() -> np.ndarray:
    from anytalk_rt.builtin import builtin_rig

    return builtin_rig().landmark_vertices


def test_rig_that_cannot_open_its_lips_is_refused_in_one_line():
    """Only sideways / smile / eye shapes: no shape parts the lips."""
    keep = ["mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight", "eyeBlinkLeft", "browInnerUp"]
    base = styled_rig()
    mute = Rig(neutral=base.neutral, deltas=base.deltas[[OBJ_SHAPES.index(n) for n in keep]], names=keep,
               faces=base.faces, rig_id="mute", source="mute.glb")
    from anytalk_rt.train_distill.teacher.rig_checks import (
        check_rig,
        ensure_landmarks,
        solve_mask,
    )

    with pytest.raises(RigError, match="no mouth-opening shape") as exc:
        rig, _ = ensure_landmarks(mute)
        from anytalk_rt.landmarks import RigLandmarks

        check_rig(rig, RigLandmarks(rig), solve_mask(rig))
    assert "\n" not in str(exc.value)


def test_anime_obj_folder_retargets_end_to_end(tiny_teacher_set, random_run, tmp_path):
    pytest.importorskip("dlib")
    from anytalk_rt.obj_io import save_obj_folder

    save_obj_folder(styled_rig(), tmp_path / "anime")
    out = tmp_path / "model"
    cmd = [sys.executable, "-m", "anytalk_rt", "retarget", "--rig", str(tmp_path / "anime"), "--data",
           str(tiny_teacher_set), "--run", str(random_run), "--out", str(out), "--minutes", "0",
           "--max-clips", "8", "--no-audio-pass", "--no-progress"]
    r = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "retarget_report.json").read_text())
    assert rep["landmarks"] == "auto (geometric, no face detector)"
    # The warped rig opens little with its hand-assigned ids too (42.5% on these 8 clips, 35%
    # here): its narrow mouth, not the landmarks (docs/RETARGET.md).
    assert rep["phonetic"]["closure"] >= 0.9 and rep["phonetic"]["opening"] >= 0.25, rep["phonetic"]
    assert (out / "model.onnx").is_file()
