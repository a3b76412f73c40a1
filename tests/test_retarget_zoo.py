"""Retargeting rigs as users have them, end to end through the CLI: no landmark ids given."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from fixtures_rigzoo import zoo_rig

pytest.importorskip("dlib")


def _retarget(rig_dir, data, run, out):
    """``anytalk-rt retarget`` with the quick settings the retarget tests use (exact step count)."""
    cmd = [sys.executable, "-m", "anytalk_rt", "retarget", "--rig", str(rig_dir), "--data", str(data),
           "--run", str(run), "--out", str(out), "--minutes", "0", "--max-clips", "8", "--no-audio-pass",
           "--no-progress"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def _check(r, out):
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "retarget_report.json").read_text())
    assert rep["landmarks"].startswith("auto (dlib")
    assert not any("opens too little" in f or "do not close" in f for f in rep["flags"]), rep["flags"]
    assert rep["phonetic"]["closure"] >= 0.9 and rep["phonetic"]["opening"] >= 0.8, rep["phonetic"]
    assert (out / "model.onnx").is_file()
    return rep


def test_plain_obj_folder_retargets(obj_head_dir, tiny_teacher_set, random_run, tmp_path):
    """The issue's reproducer: a closed-mouth OBJ folder, ARKit names, no landmarks.json."""
    assert not (obj_head_dir / "landmarks.json").exists()
    out = tmp_path / "model"
    rep = _check(_retarget(obj_head_dir, tiny_teacher_set, random_run, out), out)
    assert rep["landmarks"] == "auto (dlib)"


def test_renamed_z_up_tiny_obj_folder_retargets(tiny_teacher_set, random_run, tmp_path):
    """Z-up, 1/100 of the size, shapes named Jaw_Drop / Lips_Seal / MTH_A ...: found by motion."""
    from anytalk_rt.obj_io import save_obj_folder
    from anytalk_rt.rig import Rig

    base = zoo_rig("z_up", renamed=True)
    small = Rig(neutral=base.neutral * 0.01, deltas=base.deltas * 0.01, names=base.names, faces=base.faces,
                rig_id=base.rig_id)
    save_obj_folder(small, tmp_path / "zup_renamed")
    out = tmp_path / "model"
    rep = _check(_retarget(tmp_path / "zup_renamed", tiny_teacher_set, random_run, out), out)
    assert rep["landmarks"] == "auto (dlib, turned to face the camera)"
    assert "Jaw_Drop" in rep["solved_shapes"] and "Blink_L" not in rep["solved_shapes"]


def test_bench_retarget_prints_one_line_per_rig(tiny_teacher_set, random_run):
    cmd = [sys.executable, "-m", "anytalk_rt", "bench", "retarget", "--data", str(tiny_teacher_set),
           "--run", str(random_run), "--zoo", "face_minus_z:renamed", "--minutes", "0", "--max-clips", "4"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split()[:3] == ["rig", "lm_err", "inner"] and lines[1].startswith("face_minus_z:renamed")
    lm_err, inner = map(float, lines[1].split()[1:3])
    assert lm_err < 0.15 and inner < 0.1 and lines[1].endswith("ok")
    r = subprocess.run(cmd[:-6] + ["--zoo", "nosuch"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "unknown rig 'nosuch'" in r.stderr and r.stderr.count("\n") == 1


def test_one_mesh_glb_with_teeth_and_tongue_primitives_retargets(tiny_teacher_set, random_run, tmp_path):
    """The hardest zoo file: lower teeth (first), face and tongue are primitives of one mesh, all
    carrying the 20 targets; landmarks must land on the face's lips, not the teeth."""
    from anytalk_rt.bench.rigzoo import file_rig

    file_rig("one_mesh", tmp_path / "rig")
    glb = tmp_path / "rig" / "one_mesh.glb"
    out = tmp_path / "model"
    rep = _check(_retarget(glb, tiny_teacher_set, random_run, out), out)
    assert rep["landmarks"] == "auto (dlib)" and "jawOpen" in rep["solved_shapes"]
