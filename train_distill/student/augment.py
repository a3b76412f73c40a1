"""On-the-fly audio augmentation for distillation: real microphones, rooms and voices.

The teacher set is clean synthetic speech; the student must work on laptop microphones
in echoey rooms and on voices the teacher never had. Each augmentation below runs per
crop with its own probability (:class:`AugmentConfig`), all driven by one
``numpy.random.Generator`` so a batch is reproducible from ``(seed, step)``.

What each does, with its range (defaults):

* **speed** (``p_speed``, factor 0.85-1.25): resampling-based speed change. Pitch,
  formants and tempo all scale by the factor (a 1.2x male voice has female-like pitch
  and formants). The crop is taken from ``factor`` times as much source audio and the
  targets are time-stretched by the same factor, so audio and targets stay aligned.
  Done at crop time (:func:`audio_fx.speed_crop`), before the rest.
* **events** (``p_events``): breaths (band-passed noise bursts with a smooth envelope),
  clicks (short decaying impulses) and room-noise patches placed in the crop's silent
  stretches, labelled neutral (zero weights, zero features). ``p_nonspeech``: the whole
  crop is replaced by such non-speech and room tone (``nonspeech_range_db`` below the
  speech level), all targets neutral. Without
  these the student moved its mouth in silence.
* **reverb** (``p_reverb``, RT60 0.1-0.8 s, direct-to-reverberant ratio -3..+12 dB):
  convolution with a synthetic room impulse response (exponentially decaying noise
  tail after a direct path and a pre-delay of 1-15 ms).
* **noise** (``p_noise``, SNR 5-40 dB relative to the crop's speech RMS): white, pink,
  brown or babble (2-5 other training clips summed).
* **eq** (``p_eq``): random RBJ biquads: high-pass 40-400 Hz, low-pass 3-7.5 kHz and a
  peaking filter (150-5000 Hz, -10..+10 dB, Q 0.5-2); with ``p_telephone`` instead a
  300-3400 Hz telephone band.
* **vocal tract length** (``p_vtlp``, factor 0.88-1.12): the log-mel front end sees the
  spectrum with its frequency axis scaled by the factor (piecewise linear, the top 20 %
  of the band squeezed so Nyquist stays put), as a shorter or longer vocal tract moves
  formants and harmonics, at the same tempo. It is applied inside the student's front
  end during training (the factor rides on the batch, :func:`audio_fx.warp_positions`), so it
  costs nothing. Off by default; the shipped recipes before it set no factor.
* **narrowband** (``p_narrowband``): an 8 kHz voice path heard at 16 kHz (steep 3.3-3.9 kHz
  low-pass, high-pass, half the time mu-law companding), :func:`audio_fx.narrowband`; it
  replaces the EQ step when drawn.
* **tonal sources** (``p_tonal``): the noise under speech and the room tone of non-speech
  crops are, with this probability, music-like tones or machine hum
  (:mod:`nonspeech`) instead of coloured noise or babble.
* **gain** (``p_gain``, -20..+6 dB).
* **clipping** (``p_clip``): hard clipping at 30-90 % of the crop's peak. Every crop is
  finally clipped to [-1, 1] like a real ADC.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.timebase import HOP, SAMPLE_RATE
from anytalk_rt.train_distill.student.audio_fx import (add_noise, apply_gain, colored_noise, hard_clip,
                                                        narrowband, random_eq, random_event, reverb, rms, silent_runs,
                                                        slice_padded, synth_rir, telephone_band)
from anytalk_rt.train_distill.student.nonspeech import tonal_source


class AugmentConfigError(AnyTalkError):
    """An augmentation setting is unknown or out of range."""


@dataclass
class AugmentConfig:
    """Probabilities and ranges of the training augmentations (see module docstring)."""

    p_speed: float = 0.5
    """Probability of a resampling speed change (pitch + formants + tempo)."""
    speed_range: tuple[float, float] = (0.85, 1.25)
    """Speed factors; > 1 raises pitch and formants and shortens the speech."""
    p_events: float = 0.3
    """Probability of breaths/clicks/room noise in the crop's silent stretches."""
    p_nonspeech: float = 0.05
    """Probability that the whole crop becomes non-speech with neutral targets."""
    nonspeech_range_db: tuple[float, float] = (20.0, 50.0)
    """Level of the non-speech crop's room tone below the crop's speech RMS, dB. The
    shipped models up to round 12 used (20, 50): a pink-noise recording at -30 dBFS on
    its own (alsa-utils Noise.wav) then opened some models' jaws to 0.1-0.16."""
    p_reverb: float = 0.4
    """Probability of simulated-room reverberation."""
    rt60_range: tuple[float, float] = (0.1, 0.8)
    """Reverberation time of the synthetic room impulse response, seconds."""
    drr_range_db: tuple[float, float] = (-3.0, 12.0)
    """Direct-to-reverberant energy ratio, dB."""
    p_noise: float = 0.5
    """Probability of additive noise."""
    snr_range_db: tuple[float, float] = (5.0, 40.0)
    """Signal-to-noise ratio relative to the crop's speech RMS, dB."""
    p_eq: float = 0.4
    """Probability of random microphone EQ / band-limiting."""
    p_telephone: float = 0.1
    """Probability (given EQ) of a 300-3400 Hz telephone band instead of random EQ."""
    p_narrowband: float = 0.0
    """Probability of an 8 kHz voice path (instead of the EQ step)."""
    p_tonal: float = 0.0
    """Probability that added noise or a non-speech crop's room tone is music or hum."""
    p_gain: float = 0.8
    """Probability of a random gain."""
    gain_range_db: tuple[float, float] = (-20.0, 6.0)
    """Gain range, dB."""
    p_clip: float = 0.05
    """Probability of hard clipping below the crop's peak."""
    clip_range: tuple[float, float] = (0.3, 0.9)
    """Clipping threshold as a fraction of the crop's peak."""
    p_vtlp: float = 0.0
    """Probability of a vocal-tract-length (frequency-axis) warp of the crop's log-mel."""
    vtlp_range: tuple[float, float] = (0.88, 1.12)
    """Warp factor range (log-uniform); > 1 raises formants."""

    def to_dict(self) -> dict:
        """Plain JSON-able dict."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "AugmentConfig":
        """Build from a dict; unknown keys and probabilities outside [0, 1] are errors."""
        check_config_keys(cls, d, "augmentation settings", AugmentConfigError)
        kw = {k: tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else v for k, v in d.items()}
        cfg = cls(**kw)
        cfg.validate()
        return cfg

    @classmethod
    def off(cls) -> "AugmentConfig":
        """Every augmentation disabled (validation, debugging)."""
        return cls(**{f.name: 0.0 for f in dataclasses.fields(cls) if f.name.startswith("p_")})

    def validate(self) -> None:
        """Raise :class:`AugmentConfigError` for probabilities or ranges that make no sense."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.startswith("p_") and not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise AugmentConfigError(f"augmentation {f.name}={v!r} must be a probability in [0, 1]")
            if f.name.endswith("_range") or f.name.endswith("_range_db"):
                if len(v) != 2 or not v[0] <= v[1]:
                    raise AugmentConfigError(f"augmentation {f.name}={v!r} must be (low, high) with low <= high")
        if self.speed_range[0] <= 0.3 or self.speed_range[1] > 3.0:
            raise AugmentConfigError(f"augmentation speed_range={self.speed_range} must lie in (0.3, 3]")
        if self.vtlp_range[0] < 0.7 or self.vtlp_range[1] > 1.4:
            raise AugmentConfigError(f"augmentation vtlp_range={self.vtlp_range} must lie in [0.7, 1.4]")



# ------------------------------------------------------------------------ augmenter
def _maybe_factor(p: float, bounds: tuple[float, float], rng: np.random.Generator) -> float:
    """With probability ``p`` a log-uniform factor in ``bounds`` (symmetric about 1 in
    ratio), else 1.0; draws nothing from ``rng`` when ``p`` is 0."""
    if p > 0 and rng.random() < p:
        lo, hi = bounds
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    return 1.0


class Augmenter:
    """Applies :class:`AugmentConfig` to one crop at a time.

    ``noise_pool`` is a list of float32 audio arrays (other training clips) used for
    babble noise. Call :meth:`crop` to cut a (possibly speed-changed) crop and
    :meth:`__call__` to apply the rest in place-safe fashion.
    """

    def __init__(self, cfg: AugmentConfig, noise_pool: Sequence[np.ndarray] = ()):
        cfg.validate()
        self.cfg = cfg
        self.noise_pool = list(noise_pool)

    def speed_factor(self, rng: np.random.Generator) -> float:
        """1.0, or a random speed factor with probability ``p_speed``."""
        return _maybe_factor(self.cfg.p_speed, self.cfg.speed_range, rng)

    def vtlp_factor(self, rng: np.random.Generator) -> float:
        """1.0, or a random frequency-warp factor with probability ``p_vtlp`` (no draw when off)."""
        return _maybe_factor(self.cfg.p_vtlp, self.cfg.vtlp_range, rng)

    def __call__(self, audio: np.ndarray, feat: np.ndarray, weights: np.ndarray, rng: np.random.Generator,
                 offset: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Augment one crop: ``audio`` (m*HOP,), ``feat`` (n,14,2), ``weights`` (n,N).

        Target frame ``i`` is audio frame ``offset + i`` (the audio may carry context
        before and lookahead after the targets). Returns new arrays; targets change only
        where events make frames neutral.
        """
        c = self.cfg
        x = audio.astype(np.float32, copy=True)
        feat, weights = feat.copy(), weights.copy()
        speech_rms = max(rms(x), 1e-4)
        if c.p_nonspeech > 0 and rng.random() < c.p_nonspeech:
            x = self._nonspeech(x.size, speech_rms, rng)
            feat[:] = 0.0
            weights[:] = 0.0
        elif c.p_events > 0 and rng.random() < c.p_events:
            x = self._events(x, feat, weights, speech_rms, rng, offset)
        if c.p_reverb > 0 and rng.random() < c.p_reverb:
            rt60 = float(rng.uniform(*c.rt60_range))
            x = reverb(x, synth_rir(rt60, rng, drr_db=float(rng.uniform(*c.drr_range_db))))
        if c.p_noise > 0 and rng.random() < c.p_noise:
            x = add_noise(x, self._noise(x.size, rng), float(rng.uniform(*c.snr_range_db)), ref_rms=speech_rms)
        if c.p_narrowband > 0 and rng.random() < c.p_narrowband:
            x = narrowband(x, rng)
        elif c.p_eq > 0 and rng.random() < c.p_eq:
            x = telephone_band(x) if rng.random() < c.p_telephone else random_eq(x, rng)
        if c.p_gain > 0 and rng.random() < c.p_gain:
            x = apply_gain(x, float(rng.uniform(*c.gain_range_db)))
        if c.p_clip > 0 and rng.random() < c.p_clip:
            peak = float(np.max(np.abs(x))) if x.size else 0.0
            if peak > 0:
                x = hard_clip(x, peak * float(rng.uniform(*c.clip_range)))
        return np.clip(x, -1.0, 1.0).astype(np.float32), feat, weights

    # -- pieces
    def _noise(self, n: int, rng: np.random.Generator) -> np.ndarray:
        if self.cfg.p_tonal > 0 and rng.random() < self.cfg.p_tonal:
            return tonal_source(n, rng)
        kinds = ["white", "pink", "brown"] + (["babble"] if self.noise_pool else [])
        kind = kinds[rng.integers(len(kinds))]
        if kind != "babble":
            return colored_noise(n, kind, rng)
        out = np.zeros(n, np.float32)
        for _ in range(int(rng.integers(2, 6))):
            src = self.noise_pool[rng.integers(len(self.noise_pool))]
            if src.size <= n:
                seg = slice_padded(src, 0, n)
            else:
                seg = src[int(rng.integers(src.size - n)):][:n].astype(np.float32)
            r = rms(seg)
            if r > 0:
                out += seg / r
        return out

    def _nonspeech(self, n: int, level: float, rng: np.random.Generator) -> np.ndarray:
        if self.cfg.p_tonal > 0 and rng.random() < self.cfg.p_tonal:
            tone = tonal_source(n, rng)
        else:
            tone = colored_noise(n, ("white", "pink", "brown")[rng.integers(3)], rng)
        room = tone * level * 10 ** (
            -rng.uniform(*self.cfg.nonspeech_range_db) / 20)
        x = room.astype(np.float32)
        for _ in range(int(rng.integers(1, 4))):
            k = int(rng.uniform(0.05, 0.6) * SAMPLE_RATE)
            k = min(k, n)
            s = int(rng.integers(0, n - k + 1))
            x[s:s + k] += random_event(k, rng) * np.float32(level * 10 ** (-rng.uniform(0, 20) / 20))
        return x

    def _events(self, x: np.ndarray, feat: np.ndarray, weights: np.ndarray, level: float,
                rng: np.random.Generator, offset: int) -> np.ndarray:
        runs = silent_runs(weights, feat, min_len=8)
        for a, b in runs:
            # keep a few frames of margin from the speech on each side
            a2, b2 = a + 2, b - 2
            if b2 - a2 < 4:
                continue
            k = int(rng.integers(4, b2 - a2 + 1))
            s = int(rng.integers(a2, b2 - k + 1))
            ev = random_event(k * HOP, rng) * np.float32(level * 10 ** (-rng.uniform(0, 20) / 20))
            x[(offset + s) * HOP:(offset + s + k) * HOP] += ev
            feat[s:s + k] = 0.0
            weights[s:s + k] = 0.0
        return x
