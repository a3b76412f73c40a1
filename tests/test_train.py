"""Distillation training: config, data loading, a tiny real training run, resume, CLI errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from anytalk_rt.timebase import FPS, HOP, SAMPLE_RATE  # noqa: E402
from anytalk_rt.train_distill.student import loss_masks as LM  # noqa: E402
from anytalk_rt.train_distill.student import losses as L  # noqa: E402
from anytalk_rt.train_distill.student import train as T  # noqa: E402
from anytalk_rt.train_distill.student.augment import AugmentConfig, Augmenter  # noqa: E402
from anytalk_rt.train_distill.student.dataset import (PHONE_CLASSES, CropSampler, load_teacher_data,  # noqa: E402
                                              phone_onehot)
from anytalk_rt.train_distill.student.checkpoint import load_checkpoint  # noqa: E402
from anytalk_rt.train_distill.student.train_config import TrainConfig, TrainError  # noqa: E402
from anytalk_rt.train_distill.teacher.store import DatasetError  # noqa: E402

#: A small student and batch so a run takes seconds on one thread.
TINY = dict(epochs=14, batch=16, crop_s=1.0, context_s=0.3, val_crops=16, lr_max=0.004,
            model={"channels": 32, "expand": 64, "dilations": [1, 2, 4, 1, 2, 4]}, progress=False)


def _cfg(data, out, **kw) -> TrainConfig:
    d = dict(TINY)
    d.update(kw)
    return TrainConfig(data=str(data), out=str(out), **d)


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


def test_phone_loss_enters_the_total_and_reaches_the_body(train_teacher_set):
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set, phone_tracks=True)
    cfg = _cfg(train_teacher_set, "unused", phone_weight=1.0)
    model = Student(T.student_config(data, cfg))
    head = torch.nn.Conv1d(model.cfg.channels, len(PHONE_CLASSES), 1)
    b = CropSampler(data.train, 40, 10, model.cfg.lookahead_frames).batch(4, np.random.default_rng(0))
    torch.manual_seed(0)
    without = L.distill_losses(model, b, cfg, None)[0]
    torch.manual_seed(0)
    with_head = L.distill_losses(model, b, cfg, None, head)[0]
    assert float(with_head.detach()) > float(without.detach()) + 1.0  # ~ln(40): untrained cross-entropy
    model.zero_grad()
    (with_head - without).backward()
    assert head.weight.grad.abs().sum() > 0 and model.in_proj.weight.grad.abs().sum() > 0


def test_focus_mask_marks_bilabials_and_the_open_vowels_next_to_them():
    phones = [("sil", 0.0, 0.1), ("M", 0.1, 0.15), ("AA1", 0.15, 0.25), ("T", 0.25, 0.4),
              ("AE1", 0.4, 0.5), ("IY1", 0.5, 0.55), ("B", 0.55, 0.6)]
    hot = phone_onehot(phones, 60)[None]
    m = LM.focus_mask(hot, radius=3)[0]
    assert m.shape == (60,) and set(np.unique(m)) <= {0.0, 1.0}
    assert (m[10:15] == 1).all() and (m[55:60] == 1).all()  # the M and the B themselves
    assert (m[15:18] == 1).all() and (m[18:25] == 0).all()  # AA: only its frames near the M
    assert not m[25:40].any()  # a T is not in the focus
    assert not m[40:50].any()  # AE is 5+ frames from any bilabial
    assert not m[50:55].any()  # IY is next to the B but not an open vowel
    assert not m[:10].any()


def test_focus_term_adds_the_masked_reconstruction_error(train_teacher_set):
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set, phone_tracks=True)
    off = _cfg(train_teacher_set, "unused")
    on = _cfg(train_teacher_set, "unused", focus_weight=2.0, focus_radius_frames=4)
    model = Student(T.student_config(data, off)).eval()
    b = CropSampler(data.train, 60, 10, model.cfg.lookahead_frames).batch(4, np.random.default_rng(0))
    m = LM.focus_mask(b.phones, 4)
    assert 0 < m.sum() < m.size
    with torch.no_grad():
        base = float(L.distill_losses(model, b, off, None)[0])
        focused = float(L.distill_losses(model, b, on, None)[0])
        pw = model(torch.from_numpy(b.audio), b.context + 60, return_gate=True)[1][:, b.context:].numpy()
    err = ((pw - b.weights) ** 2).mean(-1)
    expect = 2.0 * off.recon_weight * float((err * m).sum() / m.sum())
    assert focused - base == pytest.approx(expect, rel=1e-3)
    with pytest.raises(TrainError, match="focus_weight"):
        TrainConfig(data="d", out="o", focus_weight=-1).validate()


def test_rest_anchor_adds_feat2bs_output_at_neutral_features_and_trains_it_to_rest(train_teacher_set):
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set)
    off = _cfg(train_teacher_set, "unused")
    on = _cfg(train_teacher_set, "unused", rest_weight=3.0)
    model = Student(T.student_config(data, off)).eval()
    with torch.no_grad():  # a Feat2BS that holds the lips pressed at rest, as the focus runs did
        model.feat2bs[2].bias[model.cfg.shape_names.index("mouthPressLeft")] = 1.0
    b = CropSampler(data.train, 60, 10, model.cfg.lookahead_frames).batch(4, np.random.default_rng(0))
    with torch.no_grad():
        base = float(L.distill_losses(model, b, off, None)[0])
        anchored = float(L.distill_losses(model, b, on, None)[0])
        rest = model.decode(torch.zeros(1, 28, 1))[1][0, 0].numpy()
    assert rest.max() > 0.5  # sigmoid(1 + ...) on mouthPressLeft
    expect = 3.0 * off.recon_weight * float((rest ** 2).mean())
    assert anchored - base == pytest.approx(expect, rel=1e-4)
    # the term alone drives the rest pose towards all zeros
    opt = torch.optim.Adam(model.feat2bs.parameters(), lr=0.05)
    for _ in range(50):
        opt.zero_grad()
        L.rest_pose_error(model).backward()
        opt.step()
    with torch.no_grad():
        after = model.decode(torch.zeros(1, 28, 1))[1][0, 0].numpy()
    assert after.max() < 0.1
    with pytest.raises(TrainError, match="rest_weight"):
        TrainConfig(data="d", out="o", rest_weight=-1).validate()


def test_stream_start_term_scores_a_fresh_stream_of_silence(train_teacher_set):
    from anytalk_rt.train_distill.student.model import Student

    x = L.silence_inputs()
    assert x.shape == (4, round(1.2 * SAMPLE_RATE)) and not x[0].any()
    rms_db = 20 * np.log10(np.sqrt((x[1:].astype(np.float64) ** 2).mean(axis=1)))
    assert np.allclose(rms_db, [-40, -55, -70], atol=0.2)
    data = load_teacher_data(train_teacher_set)
    off = _cfg(train_teacher_set, "unused")
    on = _cfg(train_teacher_set, "unused", start_weight=2.0)
    model = Student(T.student_config(data, off)).eval()
    b = CropSampler(data.train, 60, 10, model.cfg.lookahead_frames).batch(4, np.random.default_rng(0))
    with torch.no_grad():
        base = float(L.distill_losses(model, b, off, None)[0])
        scored = float(L.distill_losses(model, b, on, None)[0])
        w = model(torch.from_numpy(x.copy()))[1].numpy()
    expect = 2.0 * off.recon_weight * float((w.astype(np.float64) ** 2).sum(-1).mean())
    assert expect > 1.0  # an untrained Feat2BS sits near 0.5 on every shape
    assert scored - base == pytest.approx(expect, rel=1e-4)
    with pytest.raises(TrainError, match="start_weight"):
        TrainConfig(data="d", out="o", start_weight=-0.5).validate()
    # in training mode the silence pass neither uses nor updates BatchNorm's batch statistics
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items() if "running" in k or "num_batches" in k}
    err = L.stream_start_error(model)
    err.backward()
    after = model.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())
    assert model.blocks[0].bn.training and model.feat2bs[0].weight.grad is not None
    model.eval()
    with torch.no_grad():
        assert float(L.stream_start_error(model)) == pytest.approx(float(err), rel=1e-5)


def test_seal_cue_matches_rig_gap():
    rig = T.load_rig_for("facecap")
    if rig is None:
        pytest.skip("built-in rig not available")
    from anytalk_rt.arkit import ARKIT_52
    from anytalk_rt.train_distill.teacher import metrics as M

    cue = L.SealCue(rig, list(ARKIT_52))
    w = np.random.default_rng(0).uniform(0, 0.5, (6, 52)).astype(np.float32)
    rl = M.rig_landmarks(rig)
    expect = M.inner_lip_gap(rl, M.to_rig_weights(w, list(ARKIT_52), rig)) / M.jaw_gap(rl)
    got = cue.g0 + torch.from_numpy(w) @ cue.g
    np.testing.assert_allclose(got.numpy(), expect, atol=1e-4)


def test_gate_target_marks_motion_away_from_rest_widened():
    """Gate target: 1 where any landmark is displaced beyond the rest tolerance, widened by `dilate`."""
    feat = np.zeros((1, 20, 14, 2), np.float32)
    feat[0, 8:11, 3, 1] = 0.05  # the mouth moves on frames 8..10
    feat[0, 15, 0, 0] = 0.001  # below the rest tolerance: still "at rest"
    t = LM.gate_target(feat, rest_eps=0.004, dilate=2)
    assert t.shape == (1, 20) and t.dtype == np.float32
    assert np.flatnonzero(t[0]).tolist() == list(range(6, 13))
    assert LM.gate_target(feat, 0.004, 0)[0].sum() == 3


def test_gate_opening_and_jerk_terms_enter_the_loss(train_teacher_set):
    """The speech gate's BCE, the opening cue and the jerk penalty add to the loss; config
    checks catch misuse."""
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set)
    rig = T.load_rig_for(data.rig_id)
    if rig is None:
        pytest.skip("built-in rig not available")
    with pytest.raises(TrainError, match="speech_gate"):
        TrainConfig(data="x", out="y", gate_weight=0.1).validate()
    with pytest.raises(TrainError, match="open_min"):
        TrainConfig(data="x", out="y", open_min=1.5).validate()
    torch.manual_seed(0)
    cfgs = {k: TrainConfig(data="x", out="y", model={"speech_gate": True}, **kw) for k, kw in
            {"plain": {}, "gate": {"gate_weight": 1.0}, "open": {"open_weight": 100.0},
             "jerk": {"jerk_weight": 10.0}, "still": {"still_weight": 10.0}}.items()}
    scfg = T.student_config(data, cfgs["plain"])
    model = Student(scfg).eval()
    assert model.gate_head is not None
    batch = CropSampler(data.train, 100, 20, scfg.lookahead_frames).batch(4, np.random.default_rng(0))
    seal = L.SealCue(rig, data.shape_names)
    with torch.no_grad():
        loss = {k: float(L.distill_losses(model, batch, c, seal)[0]) for k, c in cfgs.items()}
    # an untrained gate sits near 0.5: its cross-entropy is about log 2
    assert loss["gate"] - loss["plain"] == pytest.approx(np.log(2), abs=0.2)
    assert loss["open"] > loss["plain"]  # an untrained mouth under-opens where the teacher is open
    assert loss["jerk"] > loss["plain"]  # an untrained student's output is not piecewise quadratic
    assert loss["still"] > loss["plain"]  # an untrained student moves where the teacher rests
    with pytest.raises(TrainError, match="jerk_weight"):
        TrainConfig(data="x", out="y", jerk_weight=-1.0).validate()


def test_silence_check_mask_keeps_long_silences_less_their_margins():
    P = len(PHONE_CLASSES)
    track = ["sil"] * 25 + ["AH"] * 5 + ["sil"] * 10 + ["M"] * 5 + [None] * 22
    ph = np.zeros((1, len(track), P), np.float32)
    for t, p in enumerate(track):
        if p is not None:  # frames without a phone count as silence, as in the check
            ph[0, t, PHONE_CLASSES.index(p)] = 1.0
    m = LM.silence_check_mask(ph)
    # 0..24: 5..19; the 10-frame pause is too short; 45..66: 50..61
    assert np.flatnonzero(m[0]).tolist() == list(range(5, 20)) + list(range(50, 62))


def test_vowel_middle_mask_marks_the_middle_of_long_enough_open_vowels():
    P = len(PHONE_CLASSES)
    track = ["sil"] * 3 + ["P"] * 4 + ["AH"] * 7 + ["Z"] * 3 + ["AA"] * 4 + ["IY"] * 6 + ["AO"] * 5
    ph = np.zeros((1, len(track), P), np.float32)
    for t, p in enumerate(track):
        ph[0, t, PHONE_CLASSES.index(p)] = 1.0
    m = LM.vowel_middle_mask(ph)
    # AH at 7..13 (middle 10), AA only 4 frames (skipped), IY not open, AO at 27..31 (middle 29)
    assert np.flatnonzero(m[0]).tolist() == [9, 10, 11, 28, 29, 30]


def _hinge_case(train_teacher_set, on: dict):
    """An untrained student, a batch with phone tracks, the rig's lip-gap cue and the losses
    without and with the config ``on``: (batch, base, scored, student gap, teacher gap)."""
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set, phone_tracks=True)
    rig = T.load_rig_for(data.rig_id)
    if rig is None:
        pytest.skip("built-in rig not available")
    seal = L.SealCue(rig, data.shape_names)
    plain = TrainConfig(data="x", out="y")
    scfg = T.student_config(data, plain)
    torch.manual_seed(0)
    model = Student(scfg).eval()
    batch = CropSampler(data.train, 100, 20, scfg.lookahead_frames).batch(8, np.random.default_rng(0))
    with torch.no_grad():
        base = float(L.distill_losses(model, batch, plain, seal)[0])
        scored = float(L.distill_losses(model, batch, TrainConfig(data="x", out="y", **on), seal)[0])
        pw = model(torch.from_numpy(batch.audio), batch.context + batch.feat.shape[1])[1][:, batch.context:]
        gs = seal.gap(pw).numpy()
        gt = seal.gap(torch.from_numpy(batch.weights)).numpy()
    return batch, base, scored, gs, gt


def test_vowel_opening_hinge_charges_an_under_open_vowel_middle(train_teacher_set):
    batch, base, scored, gs, gt = _hinge_case(train_teacher_set, {"vowel_open_weight": 10.0,
                                                                  "vowel_open_target": 0.32})
    m = LM.vowel_middle_mask(batch.phones)
    assert m.sum() > 0
    expect = 10.0 * float((np.maximum(np.minimum(gt, 0.32) - gs, 0) * m).sum() / m.sum())
    assert expect > 0.1  # an untrained student sits far from the teacher's open vowels
    assert scored - base == pytest.approx(expect, rel=1e-3, abs=1e-6)
    for bad in ({"vowel_open_weight": -1.0}, {"vowel_open_target": 1.5}):
        with pytest.raises(TrainError, match="vowel_open"):
            TrainConfig(data="x", out="y", **bad).validate()


def test_run_middles_stay_inside_their_runs():
    keep = np.array([[0, 1, 1, 1, 0, 0, 1, 1, 1, 1, 1, 0, 1]], bool)
    m = LM.run_middles(keep.astype(np.int8), keep)
    assert np.flatnonzero(m[0]).tolist() == [1, 2, 3, 7, 8, 9, 12]
    assert np.flatnonzero(LM.run_middles(keep.astype(np.int8), keep, min_frames=4)[0]).tolist() == [7, 8, 9]


def test_closure_hinge_charges_lips_apart_at_the_middle_of_a_bilabial(train_teacher_set):
    batch, base, scored, gs, gt = _hinge_case(train_teacher_set, {"close_weight": 10.0, "close_target": 0.06})
    m = LM.run_middles(batch.bilabial.astype(np.int8), batch.bilabial)
    assert m.sum() > 0 and not (m.astype(bool) & ~batch.bilabial).any()
    expect = 10.0 * float((np.maximum(gs - np.maximum(gt, 0.06), 0) * m).sum() / m.sum())
    assert expect > 0.01  # an untrained student leaves the lips apart on some P/B/M
    assert scored - base == pytest.approx(expect, rel=1e-3)
    for bad in ({"close_weight": -1.0}, {"close_target": 1.0}):
        with pytest.raises(TrainError, match="close_"):
            TrainConfig(data="x", out="y", **bad).validate()


def test_settle_hinge_charges_only_rest_frames_moving_faster_than_its_speed(train_teacher_set):
    """The settling term adds settle_weight x the mean, over at-rest frames, of how far the
    fastest shape's step exceeds settle_speed (units/s at FPS frames a second); a high enough speed
    charges nothing."""
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set, phone_tracks=True)
    plain = TrainConfig(data="x", out="y")
    scfg = T.student_config(data, plain)
    torch.manual_seed(0)
    model = Student(scfg).eval()
    batch = CropSampler(data.train, 100, 20, scfg.lookahead_frames).batch(4, np.random.default_rng(0))
    on = TrainConfig(data="x", out="y", settle_weight=50.0, settle_speed=0.3)
    never = TrainConfig(data="x", out="y", settle_weight=50.0, settle_speed=1e6)
    with torch.no_grad():
        base = float(L.distill_losses(model, batch, plain, None)[0])
        scored = float(L.distill_losses(model, batch, on, None)[0])
        free = float(L.distill_losses(model, batch, never, None)[0])
        pw = model(torch.from_numpy(batch.audio), batch.context + batch.feat.shape[1])[1][:, batch.context:]
    rest = 1.0 - LM.gate_target(batch.feat, plain.gate_rest_eps, plain.gate_dilate)[:, 1:]
    rest = np.maximum(rest, LM.silence_check_mask(batch.phones)[:, 1:])
    step = np.abs(np.diff(pw.numpy().astype(np.float64), axis=1)).max(-1)
    over = np.maximum(step - 0.3 / FPS, 0.0)
    expect = 50.0 * float((over * rest).sum() / max(rest.sum(), 1.0))
    assert rest.sum() > 0 and expect > 0
    assert scored - base == pytest.approx(expect, rel=1e-3)
    assert free == pytest.approx(base, rel=1e-6)
    for bad in ({"settle_weight": -1.0}, {"settle_speed": -0.1}):
        with pytest.raises(TrainError, match="settle_"):
            TrainConfig(data="x", out="y", **bad).validate()


def test_vtlp_factors_ride_on_the_batch_and_change_the_loss(train_teacher_set):
    """Vocal-tract-length warping: off, the batch has no factors and the same crops as
    before it existed; on, every crop gets a factor in range and the loss sees it."""
    import dataclasses

    from anytalk_rt.train_distill.student.augment import AugmentConfig, Augmenter
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set)
    off = CropSampler(data.train, 50, 10, 6, Augmenter(AugmentConfig.off()))
    plain = CropSampler(data.train, 50, 10, 6)
    b_off, b_plain = off.batch(6, np.random.default_rng(1)), plain.batch(6, np.random.default_rng(1))
    assert b_off.mel_warp is None
    np.testing.assert_array_equal(b_off.audio, b_plain.audio)
    on = CropSampler(data.train, 50, 10, 6, Augmenter(dataclasses.replace(AugmentConfig.off(), p_vtlp=1.0)))
    b_on = on.batch(6, np.random.default_rng(1))
    assert b_on.mel_warp.shape == (6,) and np.all((b_on.mel_warp >= 0.88) & (b_on.mel_warp <= 1.12))
    assert np.all(b_on.mel_warp != 1.0)
    cfg = TrainConfig(data="x", out="y")
    torch.manual_seed(0)
    model = Student(T.student_config(data, cfg)).eval()
    with torch.no_grad():
        warped = float(L.distill_losses(model, b_on, cfg, None)[0])
        b_on.mel_warp = None
        unwarped = float(L.distill_losses(model, b_on, cfg, None)[0])
    assert warped != pytest.approx(unwarped, rel=1e-6)


def test_focus_radius_is_checked():
    with pytest.raises(TrainError, match="focus_radius_frames"):
        TrainConfig(focus_radius_frames=-2).validate()
