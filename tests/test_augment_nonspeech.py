"""The structured non-speech of training (music-like tones, machine hum) and the 8 kHz voice
path: each is what it claims to be, seeded, and labelled neutral where it replaces speech."""
from __future__ import annotations

import numpy as np

from anytalk_rt.timebase import HOP, SAMPLE_RATE as SR
from anytalk_rt.train_distill.student import audio_fx as A
from anytalk_rt.train_distill.student.augment import AugmentConfig, Augmenter
from anytalk_rt.train_distill.student.nonspeech import machine_hum, music_like


def _band_energy(x: np.ndarray, lo: float, hi: float) -> float:
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(x.size, 1 / SR)
    return float(spec[(f >= lo) & (f < hi)].sum())


def _flatness(x: np.ndarray) -> float:
    """Spectral flatness (geometric / arithmetic mean of the power spectrum): 1 for white noise,
    near 0 for tones."""
    p = np.abs(np.fft.rfft(x)) ** 2 + 1e-20
    return float(np.exp(np.mean(np.log(p))) / np.mean(p))


def test_music_and_hum_are_unit_rms_tonal_and_seeded():
    for make in (music_like, machine_hum):
        for seed in range(4):
            a = make(2 * SR, np.random.default_rng(seed))
            b = make(2 * SR, np.random.default_rng(seed))
            assert a.dtype == np.float32 and a.shape == (2 * SR,)
            assert np.array_equal(a, b)
            assert np.isfinite(a).all() and abs(A.rms(a) - 1.0) < 1e-3
        for seed in range(6):  # a spectral line 20 dB over the median bin: tones, not noise
            p = np.abs(np.fft.rfft(make(2 * SR, np.random.default_rng(seed)))) ** 2
            assert p.max() > 100 * np.median(p), (make.__name__, seed)
    white = np.abs(np.fft.rfft(A.colored_noise(2 * SR, "white", np.random.default_rng(0)))) ** 2
    assert white.max() < 100 * np.median(white)


def test_narrowband_removes_the_upper_band_and_keeps_the_voice_band():
    x = A.colored_noise(2 * SR, "white", np.random.default_rng(1)) * np.float32(0.1)
    for seed in range(4):
        y = A.narrowband(x, np.random.default_rng(seed))
        assert y.dtype == np.float32 and y.shape == x.shape and np.isfinite(y).all()
        above = _band_energy(y, 4500, 8000) / _band_energy(x, 4500, 8000)
        voice = _band_energy(y, 500, 3000) / _band_energy(x, 500, 3000)
        assert 10 * np.log10(above) < -30 and 10 * np.log10(voice) > -3, (seed, above, voice)


def test_tonal_nonspeech_crop_is_neutral_and_tonal():
    rng = np.random.default_rng(3)
    n = 200
    audio = (0.1 * rng.standard_normal(n * HOP)).astype(np.float32)
    feat = np.full((n, 14, 2), 0.3, np.float32)
    weights = np.full((n, 52), 0.2, np.float32)
    cfg = AugmentConfig.off()
    cfg.p_nonspeech, cfg.p_tonal = 1.0, 1.0
    x, f, w = Augmenter(cfg)(audio, feat, weights, np.random.default_rng(5))
    assert not f.any() and not w.any()
    assert _flatness(x) < 0.2 * _flatness(audio)
