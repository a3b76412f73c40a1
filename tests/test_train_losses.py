"""Distillation training's loss terms and frame masks (tests/test_train.py: config, data,
runs, resume)."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from anytalk_rt.timebase import FPS, SAMPLE_RATE  # noqa: E402
from anytalk_rt.train_distill.student import loss_masks as LM  # noqa: E402
from anytalk_rt.train_distill.student import losses as L  # noqa: E402
from anytalk_rt.train_distill.student import train as T  # noqa: E402
from anytalk_rt.train_distill.student.dataset import (PHONE_CLASSES, CropSampler, load_teacher_data,  # noqa: E402
                                                      phone_onehot)
from anytalk_rt.train_distill.student.train_config import TrainConfig, TrainError  # noqa: E402
from fixtures_train import tiny_config as _cfg  # noqa: E402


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


def test_prior_warmup_scales_exactly_the_rest_and_motion_priors(train_teacher_set):
    """prior_scale 0 removes the rest, stream-start, jerk and stillness terms and nothing else;
    the scale is linear in between."""
    from anytalk_rt.train_distill.student.model import Student

    data = load_teacher_data(train_teacher_set)
    rig = T.load_rig_for(data.rig_id)
    if rig is None:
        pytest.skip("built-in rig not available")
    priors = {"rest_weight": 4.0, "start_weight": 0.5, "jerk_weight": 10.0, "still_weight": 10.0}
    base = dict(data="x", out="y", model={"speech_gate": True}, gate_weight=1.0, seal_weight=6.0)
    full = TrainConfig(**base, **priors)
    none = TrainConfig(**base)
    torch.manual_seed(0)
    scfg = T.student_config(data, full)
    model = Student(scfg).eval()
    batch = CropSampler(data.train, 100, 20, scfg.lookahead_frames).batch(4, np.random.default_rng(0))
    seal = L.SealCue(rig, data.shape_names)
    with torch.no_grad():
        at = {s: float(L.distill_losses(model, batch, full, seal, prior_scale=s)[0]) for s in (0.0, 0.5, 1.0)}
        without = float(L.distill_losses(model, batch, none, seal)[0])
    assert at[0.0] == pytest.approx(without, rel=1e-6)
    assert at[1.0] > at[0.0] and at[0.5] == pytest.approx((at[0.0] + at[1.0]) / 2, rel=1e-5)
    with pytest.raises(TrainError, match="prior_warmup_epochs"):
        TrainConfig(data="x", out="y", prior_warmup_epochs=-1.0).validate()
