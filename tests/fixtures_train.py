"""A small synthetic teacher set for training tests (written with the real store writer).

The audio is a learnable toy language: voiced "vowels" (a harmonic series at the
voice's pitch, shaped by one of three formant patterns) during which the teacher opens
the jaw by an amount tied to the vowel, short near-silent "bilabials" during which
the teacher seals the lips (mouthClose tied to jawOpen), and silences that are neutral.
Features are a fixed linear function of the weights, as they are for a real rig.
Voices differ in pitch; the last voice is held out as ``val``.
"""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.timebase import FPS, SAMPLE_RATE as SR

#: A small student and batch so a training run takes seconds on one thread.
TINY = dict(epochs=14, batch=16, crop_s=1.0, context_s=0.3, val_crops=16, lr_max=0.004,
            model={"channels": 32, "expand": 64, "dilations": [1, 2, 4, 1, 2, 4]}, progress=False)


def tiny_config(data, out, **kw):
    """A ``TrainConfig`` for :data:`TINY` training on ``data`` into ``out`` (``kw`` overrides)."""
    from anytalk_rt.train_distill.student.train_config import TrainConfig

    d = dict(TINY)
    d.update(kw)
    return TrainConfig(data=str(data), out=str(out), **d)


#: (phone, jawOpen) for the toy vowels; formant centres in Hz.
_VOWELS = (("AA", 0.8, (800, 1200)), ("IY", 0.25, (300, 2300)), ("UW", 0.35, (320, 800)))
_VOICES = (("v_low", 100.0), ("v_mid", 140.0), ("v_high", 190.0), ("v_val", 160.0))


def _feat_matrix() -> np.ndarray:
    rng = np.random.default_rng(1234)
    m = rng.normal(0, 0.05, (len(ARKIT_52), 14, 2))
    m[ARKIT_52.index("jawOpen"), :, 1] = -np.linspace(0.1, 0.4, 14)
    m[ARKIT_52.index("mouthClose"), :, 1] = np.linspace(0.05, 0.35, 14)
    return m.astype(np.float32)


def _vowel_audio(n: int, f0: float, formants: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n) / SR
    f0t = f0 * (1 + 0.03 * np.sin(2 * np.pi * rng.uniform(2, 5) * t))
    phase = 2 * np.pi * np.cumsum(f0t) / SR
    x = np.zeros(n)
    for k in range(1, int(4000 // f0)):
        fk = k * f0
        amp = sum(np.exp(-((fk - fc) / 150.0) ** 2) for fc in formants) + 0.02
        x += amp * np.sin(k * phase)
    env = np.minimum(1.0, np.minimum(np.arange(n), np.arange(n)[::-1]) / (0.02 * SR))
    return x * env


def make_synthetic_clip(rng: np.random.Generator, f0: float, duration: float = 2.5):
    """(audio, feat, weights, phones) of one toy utterance."""
    n = int(duration * SR)
    nf = int(np.ceil(duration * FPS))
    audio = np.zeros(n)
    w = np.zeros((nf, len(ARKIT_52)), np.float32)
    phones = []
    t = float(rng.uniform(0.15, 0.35))
    phones.append(("sil", 0.0, t))
    jo, mc = ARKIT_52.index("jawOpen"), ARKIT_52.index("mouthClose")
    while t < duration - 0.45:
        if rng.random() < 0.35:
            d = float(rng.uniform(0.06, 0.1))
            phones.append(("M" if rng.random() < 0.5 else "B", t, t + d))
            a, b = int(t * FPS), int((t + d) * FPS)
            w[a:b, jo] = 0.15
            w[a:b, mc] = 0.15
            audio[int(t * SR):int((t + d) * SR)] = 0.01 * rng.standard_normal(int((t + d) * SR) - int(t * SR))
            t += d
        name, opening, formants = _VOWELS[rng.integers(len(_VOWELS))]
        d = float(rng.uniform(0.12, 0.3))
        s0, s1 = int(t * SR), int((t + d) * SR)
        audio[s0:s1] = 0.3 * _vowel_audio(s1 - s0, f0, formants, rng)
        a, b = int(t * FPS), int((t + d) * FPS)
        w[a:b, jo] = opening
        phones.append((name, t, t + d))
        t += d
        if rng.random() < 0.3:
            d = float(rng.uniform(0.2, 0.3))
            phones.append(("sil", t, t + d))
            t += d
    phones.append(("sil", t, duration))
    # ~30 ms ramps, like a viseme model
    k = np.hanning(7)[1:-1]
    k /= k.sum()
    for j in (jo,):
        w[:, j] = np.convolve(w[:, j], k, mode="same")
    w[:, mc] = np.minimum(w[:, mc], w[:, jo])
    w = np.clip(w, 0, 1)
    feat = np.tensordot(w, _feat_matrix(), axes=([1], [0])).astype(np.float32)
    peak = np.abs(audio).max()
    audio = (audio / peak * 0.8 if peak > 0 else audio).astype(np.float32)
    return audio, feat, w, phones


def make_synthetic_teacher_set(out_dir, n_clips: int = 20, seed: int = 0, duration: float = 2.5):
    """Write a toy teacher set with ``n_clips`` clips (3/4 train voices, 1/4 the val voice)."""
    from anytalk_rt.train_distill.teacher.store_writer import TeacherSetWriter

    rng = np.random.default_rng(seed)
    wr = TeacherSetWriter(out_dir, rig_id="facecap", shape_names=list(ARKIT_52), fps=FPS, seed=seed,
                          source="synthetic-test")
    for i in range(n_clips):
        voice, f0 = _VOICES[i % len(_VOICES)]
        audio, feat, w, phones = make_synthetic_clip(rng, f0 * float(rng.uniform(0.95, 1.05)), duration)
        wr.write_clip(f"c{i:03d}", audio, feat, w, w, phones,
                      {"engine": "synthetic", "voice": voice, "speaker": voice,
                       "split": "val" if voice == "v_val" else "train", "text": "toy"})
    return out_dir


@pytest.fixture(scope="session")
def train_teacher_set(tmp_path_factory):
    """Path of a 20-clip synthetic teacher set (15 train clips, 5 val clips of a held-out voice)."""
    return make_synthetic_teacher_set(tmp_path_factory.mktemp("train_set") / "set", n_clips=20)
