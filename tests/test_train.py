"""Distillation training: config, data loading, a tiny real training run, resume, CLI errors.
(The loss terms and frame masks: tests/test_train_losses.py.)"""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from anytalk_rt.timebase import HOP  # noqa: E402
from anytalk_rt.train_distill.student import train as T  # noqa: E402
from anytalk_rt.train_distill.student.augment import AugmentConfig, Augmenter  # noqa: E402
from anytalk_rt.train_distill.student.dataset import (PHONE_CLASSES, CropSampler, load_teacher_data,  # noqa: E402
                                              phone_onehot)
from anytalk_rt.train_distill.student.checkpoint import load_checkpoint  # noqa: E402
from anytalk_rt.train_distill.student.train_config import TrainConfig, TrainError  # noqa: E402
from anytalk_rt.train_distill.teacher.store import DatasetError  # noqa: E402

from fixtures_train import TINY, tiny_config as _cfg  # noqa: E402


@pytest.fixture(scope="module")
def tiny_run(train_teacher_set, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "run"
    return T.train(_cfg(train_teacher_set, out))


def test_config_roundtrip_and_unknown_key(tmp_path):
    cfg = TrainConfig(data="d", out="o", epochs=3, augment={"p_noise": 0.1})
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(TrainError, match="unknown key"):
        TrainConfig.from_dict({"data": "d", "epoch": 3})
    with pytest.raises(Exception, match="augmentation settings: unknown key"):
        TrainConfig.from_dict({"augment": {"p_nosie": 0.1}})
    with pytest.raises(TrainError, match="norm"):
        TrainConfig.from_dict({"norm": "huber"})
    p = tmp_path / "c.json"
    p.write_text("{not json")
    with pytest.raises(TrainError, match="not valid JSON"):
        TrainConfig.load(p)


def test_one_cycle_shape():
    cfg = TrainConfig()
    lr0, b0 = T.one_cycle(0.0, cfg)
    peak, bp = T.one_cycle(cfg.pct_start, cfg)
    end, _ = T.one_cycle(1.0, cfg)
    assert lr0 == pytest.approx(0.008 / 25) and peak == pytest.approx(0.008)
    assert end < lr0 / 1000 and b0 == pytest.approx(0.95) and bp == pytest.approx(0.85)


def test_split_by_voice_and_crops_align_targets(train_teacher_set):
    data = load_teacher_data(train_teacher_set, phone_tracks=True)
    assert {c.voice for c in data.val} == {"v_val"}
    assert "v_val" not in {c.voice for c in data.train}
    s = CropSampler(data.train, crop_frames=50, context_frames=10, lookahead_frames=8)
    b = s.batch(8, np.random.default_rng(0))
    assert b.audio.shape == (8, (10 + 50 + 8) * HOP) and b.feat.shape == (8, 50, 14, 2)
    assert b.weights.shape == (8, 50, 52) and b.bilabial.shape == (8, 50)
    # without augmentation, a crop's targets are the clip's frames at the audio's times
    c = data.train[0]
    x, (f, w, _, ph) = CropSampler._cut(c, 30, 40, 1.0)
    np.testing.assert_array_equal(x, c.audio[30 * HOP:70 * HOP])
    np.testing.assert_array_equal(w, c.weights[30:70])
    np.testing.assert_array_equal(ph, c.phone_hot[30:70])
    # every target frame has one phone (silence included), in the batch too
    assert b.phones.shape == (8, 50, len(PHONE_CLASSES))
    np.testing.assert_allclose(b.phones.sum(-1), 1.0, atol=1e-6)


def test_phone_tracks_follow_the_phone_segments():
    phones = [("sil", 0.0, 0.1), ("M", 0.1, 0.18), ("AA1", 0.18, 0.3), ("??", 0.3, 0.35)]
    hot = phone_onehot(phones, 40)
    labels = [PHONE_CLASSES[i] for i in hot.argmax(1)]
    assert labels[:10] == ["sil"] * 10 and labels[10:18] == ["M"] * 8 and labels[18:30] == ["AA"] * 12
    assert labels[30:] == ["sil"] * 10  # unknown labels and frames after the last phone
    assert hot.sum(1).tolist() == [1.0] * 40


def test_augmented_neutral_frames_are_silence_in_the_phone_targets(train_teacher_set):
    data = load_teacher_data(train_teacher_set, phone_tracks=True)
    aug = Augmenter(AugmentConfig.from_dict({"p_nonspeech": 1.0}), [c.audio for c in data.train])
    b = CropSampler(data.train, 50, 10, 8, aug).batch(4, np.random.default_rng(1))
    assert not b.weights.any() and (b.phones[..., 0] == 1.0).all()


def test_bad_sets_raise_clear_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_teacher_data(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a teacher set"):
        load_teacher_data(tmp_path / "empty")


def test_tiny_training_lowers_both_losses(tiny_run):
    hist = json.loads((tiny_run / T.HISTORY_FILE).read_text())
    assert len(hist) == TINY["epochs"]
    first, last = hist[0], hist[-1]
    for split in ("train", "val"):
        assert last[split]["feat"] < 0.7 * first[split]["feat"], (split, first, last)
        assert last[split]["recon"] < 0.2 * first[split]["recon"], (split, first, last)
    for name in (T.CONFIG_FILE, T.CHECKPOINT, T.LOSS_PNG, T.METRICS_FILE, T.STATE_FILE):
        assert (tiny_run / name).is_file(), name
    assert (tiny_run / T.LOSS_PNG).read_bytes()[:4] == b"\x89PNG"


def test_run_directory_contents(tiny_run, train_teacher_set):
    cfg = json.loads((tiny_run / T.CONFIG_FILE).read_text())
    assert cfg["train"]["data"] == str(train_teacher_set) and cfg["student"]["lookahead_ms"] == 60
    assert cfg["commit"] and cfg["augment"]["p_noise"] == 0.5
    assert TrainConfig.load(tiny_run / T.CONFIG_FILE).epochs == TINY["epochs"]
    model, scfg, extra = load_checkpoint(tiny_run / T.CHECKPOINT)
    assert extra["rig_id"] == "facecap" and len(extra["shape_names"]) == 52
    assert scfg.feat_std is not None and scfg.mel_mean is not None
    m = json.loads((tiny_run / T.METRICS_FILE).read_text())
    assert m["voices"] == ["v_val"] and m["n_clips"] == 5
    assert 0 <= m["weight_mae"] < 0.05 and m["feat_error"] > 0
    assert m["training"]["samples_per_s"] > 0
    if m["phonetic"] is not None:  # the built-in rig is present
        assert m["phonetic"]["opening"]["n"] > 0
        assert m["headline"]["jerk_vs_teacher"] is not None


@pytest.mark.parametrize("phone_weight", [0.0, 0.5])
def test_resume_continues_to_the_same_result(train_teacher_set, tmp_path, phone_weight):
    kw = dict(epochs=4, phone_weight=phone_weight)
    straight = T.train(_cfg(train_teacher_set, tmp_path / "a", **kw))

    class Stop(Exception):
        pass

    def stop_after_two(ep):
        if ep["epoch"] == 2:
            raise Stop

    with pytest.raises(Stop):
        T.train(_cfg(train_teacher_set, tmp_path / "b", **kw), on_epoch=stop_after_two)
    assert not (tmp_path / "b" / T.METRICS_FILE).exists()
    with pytest.raises(TrainError, match="--resume"):
        T.train(_cfg(train_teacher_set, tmp_path / "b", **kw))
    with pytest.raises(TrainError, match="cannot resume with seed"):
        T.train(_cfg(train_teacher_set, tmp_path / "b", seed=5, **kw), resume=True)
    resumed = T.train(_cfg(train_teacher_set, tmp_path / "b", **kw), resume=True)
    ha = json.loads((straight / T.HISTORY_FILE).read_text())
    hb = json.loads((resumed / T.HISTORY_FILE).read_text())
    assert [h["epoch"] for h in hb] == [1, 2, 3, 4]
    assert [h["train"] for h in hb] == [h["train"] for h in ha]
    sa = torch.load(straight / T.CHECKPOINT, weights_only=True)["state_dict"]
    sb = torch.load(resumed / T.CHECKPOINT, weights_only=True)["state_dict"]
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    # the training-only phone head is in the resumable state, never in the checkpoint
    state = torch.load(resumed / T.STATE_FILE, weights_only=True)
    assert ("phone_head" in state) == (phone_weight > 0)
    assert not any(k.startswith("phone") for k in sb)


def test_batches_made_in_children_train_the_same_model(train_teacher_set, tmp_path):
    """Prefetching batches in forked children (the default) changes nothing but the speed."""
    runs = [T.train(_cfg(train_teacher_set, tmp_path / f"w{k}", epochs=2, batch_workers=k)) for k in (0, 2)]
    sa, sb = (torch.load(r / T.CHECKPOINT, weights_only=True)["state_dict"] for r in runs)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    ha, hb = (json.loads((r / T.HISTORY_FILE).read_text()) for r in runs)
    assert [h["train"] for h in ha] == [h["train"] for h in hb]


def test_a_killed_batch_worker_stops_the_run_with_a_clear_error_and_it_resumes(train_teacher_set, tmp_path):
    import multiprocessing
    import os
    import signal

    def kill_the_worker(ep):
        if ep["epoch"] == 1:  # as the OOM killer would
            for p in multiprocessing.active_children():
                if p.name.startswith("anytalk-batches"):
                    os.kill(p.pid, signal.SIGKILL)

    cfg = _cfg(train_teacher_set, tmp_path / "k", epochs=3)
    with pytest.raises(TrainError, match=r"batch worker 0 died .*continue it with --resume"):
        T.train(cfg, on_epoch=kill_the_worker)
    run = T.train(cfg, resume=True)
    assert [h["epoch"] for h in json.loads((run / T.HISTORY_FILE).read_text())] == [1, 2, 3]
