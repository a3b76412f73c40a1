"""Synthetic non-speech with structure for training: music-like tones and machine hum.

Coloured noise alone taught the student that anything without a flat or sloped spectrum
is speech: music and fans opened its mouth (docs/NOISE.md). These sources give it harmonic
and tonal sounds that are not speech — as whole non-speech crops (neutral targets) and as
noise under speech. They are generated here from their own random draws; the noises that
``bench noise`` scores (bench/noise_sources.py, a Bach chorale) are separate code and are
never used for training.

Each function returns ``n`` samples of unit RMS at 16 kHz.
"""
from __future__ import annotations

import numpy as np
from anytalk_rt.train_distill.student.audio_fx import rms
from scipy import signal

from anytalk_rt.timebase import SAMPLE_RATE


def _unit(x: np.ndarray) -> np.ndarray:
    r = rms(x)
    return (x / r if r > 0 else x).astype(np.float32)


def _note(freq: float, k: int, rng: np.random.Generator, amps: np.ndarray) -> np.ndarray:
    """One synthetic instrument note of ``k`` samples: harmonics ``amps``, vibrato, an
    attack-decay envelope."""
    t = np.arange(k) / SAMPLE_RATE
    vib = 1.0 + rng.uniform(0.0, 0.006) * np.sin(2 * np.pi * rng.uniform(4.0, 7.0) * t)
    phase = 2 * np.pi * freq * np.cumsum(vib) / SAMPLE_RATE
    y = np.zeros(k)
    for h, a in enumerate(amps, start=1):
        if freq * h < 0.45 * SAMPLE_RATE:
            y += a * np.sin(h * phase + rng.uniform(0, 2 * np.pi))
    attack = max(int(rng.uniform(0.003, 0.06) * SAMPLE_RATE), 1)
    env = np.minimum(np.arange(k) / attack, 1.0) * np.exp(-t * rng.uniform(0.0, 6.0))
    return y * env


def _drum(k: int, rng: np.random.Generator) -> np.ndarray:
    """A kick (falling sine), snare (band noise) or hi-hat (high noise) hit of ``k`` samples."""
    t = np.arange(k) / SAMPLE_RATE
    kind = rng.integers(3)
    if kind == 0:
        f = 45.0 + 110.0 * np.exp(-t * 30.0)
        return np.sin(2 * np.pi * np.cumsum(f) / SAMPLE_RATE) * np.exp(-t * 12.0)
    noise = rng.standard_normal(k)
    band = [1000.0, 5000.0] if kind == 1 else [6000.0, 7900.0]
    sos = signal.butter(2, band, btype="bandpass", fs=SAMPLE_RATE, output="sos")
    return signal.sosfilt(sos, noise) * np.exp(-t * (25.0 if kind == 1 else 60.0))


def music_like(n: int, rng: np.random.Generator) -> np.ndarray:
    """1-4 synthetic instrument voices on a random scale and tempo, with drums half the time."""
    out = np.zeros(n)
    beat = int(SAMPLE_RATE * 60.0 / rng.uniform(60.0, 170.0))
    root = float(np.exp(rng.uniform(np.log(65.0), np.log(330.0))))
    scale = np.array([0, 2, 3, 5, 7, 8, 10] if rng.random() < 0.5 else [0, 2, 4, 5, 7, 9, 11])
    for _ in range(int(rng.integers(1, 5))):
        n_h = int(rng.integers(1, 12))
        amps = rng.uniform(0.05, 1.0, n_h) / np.arange(1, n_h + 1) ** rng.uniform(0.3, 1.5)
        octave = int(rng.integers(0, 3))
        at = int(rng.integers(0, beat))
        while at < n:
            k = min(beat * int(rng.integers(1, 5)), n - at)
            if rng.random() < 0.85:
                semis = scale[rng.integers(len(scale))] + 12 * octave
                out[at:at + k] += _note(root * 2 ** (semis / 12.0), k, rng, amps) * rng.uniform(0.3, 1.0)
            at += k
    if rng.random() < 0.5:
        kit = rng.uniform(0.2, 1.5)
        for at in range(int(rng.integers(0, beat)), n, beat // int(rng.integers(1, 3))):
            if rng.random() < 0.8:
                k = min(int(0.25 * SAMPLE_RATE), n - at)
                out[at:at + k] += _drum(k, rng) * kit
    return _unit(out)


def machine_hum(n: int, rng: np.random.Generator) -> np.ndarray:
    """A fan, fridge or PC: mains or motor harmonics and a blade tone over coloured noise,
    slowly modulated."""
    t = np.arange(n) / SAMPLE_RATE
    f0 = float(rng.choice([50.0, 60.0])) if rng.random() < 0.5 else float(rng.uniform(70.0, 400.0))
    tones = np.zeros(n)
    for h in range(1, int(rng.integers(2, 10))):
        tones += rng.uniform(0.0, 1.0) / h * np.sin(2 * np.pi * f0 * h * t + rng.uniform(0, 2 * np.pi))
    noise = np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) / np.maximum(
        np.fft.rfftfreq(n, 1.0 / SAMPLE_RATE), 20.0) ** rng.uniform(0.0, 1.0), n)
    lo, hi = float(rng.uniform(50.0, 400.0)), float(rng.uniform(1500.0, 7500.0))
    noise = signal.sosfilt(signal.butter(2, [lo, hi], btype="bandpass", fs=SAMPLE_RATE, output="sos"), noise)
    mix = _unit(tones) * rng.uniform(0.1, 1.0) + _unit(noise) * rng.uniform(0.1, 1.0)
    am = 1.0 + rng.uniform(0.0, 0.3) * np.sin(2 * np.pi * rng.uniform(0.1, 2.0) * t + rng.uniform(0, 2 * np.pi))
    return _unit(mix * am)


def tonal_source(n: int, rng: np.random.Generator) -> np.ndarray:
    """Half the time :func:`music_like`, else :func:`machine_hum`."""
    return music_like(n, rng) if rng.random() < 0.5 else machine_hum(n, rng)
