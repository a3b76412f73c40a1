"""Training augmentations: each does what it says, keeps shapes and finite values, is seeded."""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.timebase import HOP, SAMPLE_RATE as SR
from anytalk_rt.train_distill.student import audio_fx as A
from anytalk_rt.train_distill.student.augment import AugmentConfig, AugmentConfigError, Augmenter


def _tone(seconds: float = 1.0, f: float = 220.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SR)) / SR
    x = 0.3 * np.sin(2 * np.pi * f * t) + 0.05 * rng.standard_normal(t.size)
    return x.astype(np.float32)


def _band_energy(x: np.ndarray, lo: float, hi: float) -> float:
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(x.size, 1 / SR)
    return float(spec[(f >= lo) & (f < hi)].sum())


def test_gain_changes_rms_by_db():
    x = _tone()
    for db in (-20.0, -6.0, 6.0):
        y = A.apply_gain(x, db)
        assert 20 * np.log10(A.rms(y) / A.rms(x)) == pytest.approx(db, abs=1e-3)


def test_noise_hits_requested_snr_and_colours_differ():
    rng = np.random.default_rng(0)
    x = _tone()
    for snr in (5.0, 20.0, 40.0):
        noise = A.colored_noise(x.size, "pink", rng)
        y = A.add_noise(x, noise, snr)
        n_rms = A.rms(y - x)
        assert 20 * np.log10(A.rms(x) / n_rms) == pytest.approx(snr, abs=0.01)
    white, brown = A.colored_noise(SR, "white", rng), A.colored_noise(SR, "brown", rng)
    # brown noise puts far more of its energy below 200 Hz than white noise
    frac = lambda z: _band_energy(z, 0, 200) / _band_energy(z, 0, 8000)  # noqa: E731
    assert frac(brown) > 10 * frac(white)


def test_lowpass_removes_energy_above_cutoff_and_highpass_below():
    rng = np.random.default_rng(1)
    x = A.colored_noise(SR, "white", rng)
    lp = A.apply_filter(x, A.biquad("lowpass", 2000.0))
    assert _band_energy(lp, 6000, 8000) < 0.02 * _band_energy(x, 6000, 8000)
    assert _band_energy(lp, 0, 1000) > 0.8 * _band_energy(x, 0, 1000)
    hp = A.apply_filter(x, A.biquad("highpass", 1000.0))
    assert _band_energy(hp, 0, 100) < 0.01 * _band_energy(x, 0, 100)
    tel = A.telephone_band(x)
    assert _band_energy(tel, 5000, 8000) < 0.01 * _band_energy(x, 5000, 8000)
    assert _band_energy(tel, 0, 150) < 0.01 * _band_energy(x, 0, 150)


def test_peaking_boosts_its_band():
    rng = np.random.default_rng(2)
    x = A.colored_noise(SR, "white", rng)
    y = A.apply_filter(x, A.biquad("peaking", 1000.0, q=1.0, gain_db=10.0))
    ratio = _band_energy(y, 900, 1100) / _band_energy(x, 900, 1100)
    assert 10 * np.log10(ratio) == pytest.approx(10.0, abs=1.0)


def test_reverb_lengthens_energy_decay_with_rt60():
    rng = np.random.default_rng(3)
    x = np.zeros(SR, np.float32)
    x[1000:1400] = rng.standard_normal(400)  # a 25 ms burst, then silence
    dry = A.energy_decay_time(x, 1400)
    short = A.energy_decay_time(A.reverb(x, A.synth_rir(0.2, rng, drr_db=0.0)), 1400)
    long = A.energy_decay_time(A.reverb(x, A.synth_rir(0.7, rng, drr_db=0.0)), 1400)
    assert dry < 0.005 < short < long
    assert long > 0.15


def test_speed_changes_pitch_and_keeps_targets_aligned():
    f0 = 200.0
    x = _tone(2.0, f0)
    n_frames = 100
    # a target ramp: frame i has value i (in source frames)
    ramp = np.arange(200, dtype=np.float32)[:, None]
    y, (t,) = A.speed_crop(x, [ramp], 0, n_frames, 1.25)
    assert y.shape == (n_frames * HOP,) and t.shape == (n_frames, 1)
    f = np.fft.rfftfreq(y.size, 1 / SR)
    peak = f[np.argmax(np.abs(np.fft.rfft(y)))]
    assert peak == pytest.approx(f0 * 1.25, rel=0.02)
    # output frame j shows source frame j * factor: tempo of targets changes consistently
    assert t[40, 0] == pytest.approx(50.0, abs=0.6)
    y2, (t2,) = A.speed_crop(x, [ramp], 0, n_frames, 0.8)
    assert t2[50, 0] == pytest.approx(40.0, abs=0.6)


def test_speed_crop_unit_factor_is_plain_slice():
    x = _tone(1.0)
    y, (t,) = A.speed_crop(x, [np.arange(100, dtype=np.float32)], 10, 20, 1.0)
    np.testing.assert_array_equal(y, x[10 * HOP:30 * HOP])
    np.testing.assert_array_equal(t, np.arange(10, 30))


def test_clipping_bounds_peak():
    y = A.hard_clip(_tone() * 3, 0.5)
    assert np.abs(y).max() == pytest.approx(0.5)


def test_events_are_labelled_neutral_and_only_in_silence():
    rng = np.random.default_rng(4)
    n = 100
    off = 10  # audio context frames before the first target frame
    x = np.zeros((n + 2 * off) * HOP, np.float32)
    w = np.zeros((n, 52), np.float32)
    w[40:60, 17] = 0.6  # speech in the middle
    f = np.zeros((n, 14, 2), np.float32)
    f[40:60] = 0.2
    cfg = AugmentConfig.off()
    cfg.p_events = 1.0
    y, f2, w2 = Augmenter(cfg)(x, f, w, rng, offset=off)
    assert y.shape == x.shape
    assert np.abs(y[off * HOP:(off + 38) * HOP]).max() > 0  # events were added in the silences
    assert np.abs(y[(off + 62) * HOP:(off + n) * HOP]).max() > 0
    np.testing.assert_array_equal(y[(off + 40) * HOP:(off + 60) * HOP], 0)  # speech untouched
    np.testing.assert_array_equal(y[:off * HOP], 0)  # context outside the targets untouched
    np.testing.assert_array_equal(w2, w)
    np.testing.assert_array_equal(f2, f)
    cfg = AugmentConfig.off()
    cfg.p_nonspeech = 1.0
    y, f3, w3 = Augmenter(cfg)(_tone(1.0)[: n * HOP], f.copy(), w.copy(), rng)
    assert not w3.any() and not f3.any() and A.rms(y) > 0
    # the room tone's level follows nonspeech_range_db (below the speech RMS)
    x = _tone(1.0)[: n * HOP]
    loud, quiet = AugmentConfig.off(), AugmentConfig.off()
    loud.p_nonspeech = quiet.p_nonspeech = 1.0
    loud.nonspeech_range_db, quiet.nonspeech_range_db = (5.0, 5.0), (45.0, 45.0)
    y_loud = Augmenter(loud)(x, f.copy(), w.copy(), np.random.default_rng(4))[0]
    y_quiet = Augmenter(quiet)(x, f.copy(), w.copy(), np.random.default_rng(4))[0]
    # same seed, same breaths and clicks: the difference is the room tone alone, whose RMS
    # (unit-RMS noise) is the speech RMS times 10^(-5/20) - 10^(-45/20)
    ratio = A.rms(y_loud - y_quiet) / A.rms(x)
    assert ratio == pytest.approx(10 ** (-5 / 20) - 10 ** (-45 / 20), rel=0.02)
    with pytest.raises(AugmentConfigError, match="nonspeech_range_db"):
        AugmentConfig(nonspeech_range_db=(30.0, 10.0)).validate()


def test_full_augmenter_shapes_finite_range_and_determinism():
    cfg = AugmentConfig(p_speed=1, p_events=1, p_reverb=1, p_noise=1, p_eq=1, p_gain=1, p_clip=1)
    pool = [_tone(2.0, 300.0, seed=s) for s in range(3)]
    aug = Augmenter(cfg, pool)
    x = _tone(1.0)
    f = np.zeros((100, 14, 2), np.float32)
    w = np.zeros((100, 52), np.float32)
    outs = [aug(x, f, w, np.random.default_rng(9)) for _ in range(2)]
    y = outs[0][0]
    assert y.shape == x.shape and y.dtype == np.float32
    assert np.all(np.isfinite(y)) and np.abs(y).max() <= 1.0
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    other = aug(x, f, w, np.random.default_rng(10))[0]
    assert not np.array_equal(other, y)


def test_config_roundtrip_and_errors():
    cfg = AugmentConfig(p_noise=0.2, snr_range_db=(10.0, 20.0))
    assert AugmentConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(AugmentConfigError, match="unknown"):
        AugmentConfig.from_dict({"p_nois": 0.5})
    with pytest.raises(AugmentConfigError, match="probability"):
        AugmentConfig.from_dict({"p_noise": 1.5})
    with pytest.raises(AugmentConfigError, match="low <= high"):
        AugmentConfig.from_dict({"gain_range_db": [6, -20]})


def test_vtlp_warp_positions_fix_the_ends_and_scale_below_the_knee():
    np.testing.assert_array_equal(A.warp_positions(159, 1.0), np.arange(159.0))
    for f in (0.8, 0.9, 1.1, 1.2):
        pos = A.warp_positions(159, f)
        assert pos[0] == 0.0 and pos[-1] == pytest.approx(158.0)
        assert np.all(np.diff(pos) > 0)  # monotone: no bin read twice, none skipped backwards
        assert pos[40] == pytest.approx(40.0 / f)  # low bins: content moves up by f
    with pytest.raises(AugmentConfigError, match="vtlp_range"):
        AugmentConfig(vtlp_range=(0.5, 1.1)).validate()


def test_vtlp_factor_draws_nothing_when_off_and_stays_in_range():
    rng = np.random.default_rng(3)
    assert Augmenter(AugmentConfig()).vtlp_factor(rng) == 1.0
    assert rng.random() == np.random.default_rng(3).random()  # the stream was not touched
    aug = Augmenter(AugmentConfig(p_vtlp=1.0, vtlp_range=(0.9, 1.1)))
    f = [aug.vtlp_factor(np.random.default_rng(s)) for s in range(50)]
    assert min(f) >= 0.9 and max(f) <= 1.1 and len(set(f)) == 50
