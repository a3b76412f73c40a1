"""Soft targets: the mean of trained students' outputs, blended into the training targets."""
from __future__ import annotations

import json

import numpy as np
import pytest

from anytalk_rt.cli import main
from anytalk_rt.runtime.engine import StreamingEngine
from anytalk_rt.train_distill.student import train as T
from anytalk_rt.train_distill.student.dataset import load_teacher_data
from anytalk_rt.train_distill.student.soft_targets import SoftTargetError, apply_soft_targets, make_soft_targets
from anytalk_rt.train_distill.teacher.store import TeacherSet


@pytest.fixture(scope="module")
def soft_file(train_teacher_set, exported_model, tmp_path_factory):
    """Soft targets of the random student and the built-in default model (two different nets)."""
    out = tmp_path_factory.mktemp("soft") / "soft.npz"
    make_soft_targets([exported_model, "default"], train_teacher_set, out)
    return out


def test_soft_targets_are_the_mean_of_the_models_on_the_teacher_grid(soft_file, train_teacher_set,
                                                                      exported_model):
    ts = TeacherSet(train_teacher_set)
    z = np.load(soft_file)
    meta = json.loads(str(z["meta"]))
    train_ids = [e["clip_id"] for e in ts.manifest if e["split"] == "train"]
    assert meta["n_clips"] == len(train_ids) and len(meta["models"]) == 2
    assert all(len(m["sha256"]) == 64 for m in meta["models"])
    assert not any(k.startswith(f"{e['clip_id']}/") for e in ts.manifest if e["split"] == "val" for k in z.files)
    c = ts.clip(train_ids[0])
    outs = [StreamingEngine(m).convert(c.audio, c.sample_rate, fps=c.fps) for m in (exported_model, "default")]
    n = c.weights.shape[0]
    want_w = (outs[0][1][:n] + outs[1][1][:n]) / 2
    want_f = (outs[0][2][:n] + outs[1][2][:n]) / 2
    got_w, got_f = z[f"{c.clip_id}/weights"], z[f"{c.clip_id}/feat"]
    assert got_w.shape == c.weights.shape and got_f.shape == c.feat.shape
    assert np.abs(got_w - want_w).max() < 1e-6 and np.abs(got_f - want_f).max() < 1e-6
    assert np.abs(outs[0][1][:n] - outs[1][1][:n]).max() > 1e-3  # the two nets really differ


def test_blend_shares(soft_file, train_teacher_set):
    base = load_teacher_data(train_teacher_set)
    z = np.load(soft_file)
    for mix in (0.0, 0.5, 1.0):
        data = load_teacher_data(train_teacher_set)
        assert apply_soft_targets(data.train, soft_file, mix, data.shape_names) == len(data.train)
        for c, b in zip(data.train, base.train):
            act = np.abs(b.feat).reshape(len(b.feat), -1).max(1) > 0.004  # the teacher moves here
            soft_w, soft_f = z[f"{c.clip_id}/weights"], z[f"{c.clip_id}/feat"]
            np.testing.assert_allclose(c.weights[act], (1 - mix) * b.weights[act] + mix * soft_w[act], atol=1e-6)
            np.testing.assert_allclose(c.feat[act], (1 - mix) * b.feat[act] + mix * soft_f[act], atol=1e-6)
            np.testing.assert_array_equal(c.weights[~act], b.weights[~act])  # rest stays the teacher's
            assert 0 < act.sum() < len(act)
        assert [c.weights.tolist() for c in data.val] == [c.weights.tolist() for c in base.val]


def test_files_that_do_not_fit_the_set_are_clear_errors(soft_file, train_teacher_set, tmp_path):
    data = load_teacher_data(train_teacher_set)
    with pytest.raises(SoftTargetError, match="no soft targets for clip c"):
        apply_soft_targets(data.val, soft_file, 0.5, data.shape_names)  # val clips are not in it
    with pytest.raises(SoftTargetError, match="other shape names"):
        apply_soft_targets(data.train, soft_file, 0.5, data.shape_names[::-1])
    z = dict(np.load(soft_file))
    first = data.train[0].clip_id
    z[f"{first}/weights"] = z[f"{first}/weights"][:-1]
    short = tmp_path / "short.npz"
    np.savez(short, **z)
    with pytest.raises(SoftTargetError, match=f"clip {first} has"):
        apply_soft_targets(data.train, short, 0.5, data.shape_names)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(SoftTargetError, match="not a soft-target file"):
        apply_soft_targets(data.train, junk, 0.5, data.shape_names)
    with pytest.raises(SoftTargetError, match="not found"):
        apply_soft_targets(data.train, tmp_path / "none.npz", 0.5, data.shape_names)


def test_training_config_checks_the_mix_and_the_file(train_teacher_set, tmp_path):
    with pytest.raises(T.TrainError, match="soft_mix"):
        T.TrainConfig(data=str(train_teacher_set), out=str(tmp_path / "r"), soft_mix=1.5).validate()
    cfg = T.TrainConfig(data=str(train_teacher_set), out=str(tmp_path / "r"), epochs=1,
                        soft_targets=str(tmp_path / "missing.npz"), progress=False)
    with pytest.raises(T.TrainError, match="soft-target file not found"):
        T.train(cfg)


def test_cli_writes_the_file_and_bad_input_is_one_line(train_teacher_set, exported_model, tmp_path, capsys):
    out = tmp_path / "s.npz"
    assert main(["soft-targets", "--data", str(train_teacher_set), "--model", str(exported_model),
                 "--out", str(out), "--quiet"]) == 0
    assert "wrote" in capsys.readouterr().out and out.is_file()
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"nope")
    bad = {
        "not npz": ["--model", str(exported_model), "--out", str(tmp_path / "s.txt")],
        "missing folder": ["--model", str(exported_model), "--out", str(tmp_path / "no" / "s.npz")],
        "not onnx": ["--model", str(junk), "--out", str(tmp_path / "b.npz")],
    }
    for name, argv in bad.items():
        assert main(["soft-targets", "--data", str(train_teacher_set), *argv, "--quiet"]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), (name, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.onnx", "s.npz"]
