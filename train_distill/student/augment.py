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
  Done at crop time (:func:`speed_crop`), before the rest.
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
  end during training (the factor rides on the batch, :func:`warp_positions`), so it
  costs nothing. Off by default; the shipped recipes before it set no factor.
* **gain** (``p_gain``, -20..+6 dB).
* **clipping** (``p_clip``): hard clipping at 30-90 % of the crop's peak. Every crop is
  finally clipped to [-1, 1] like a real ADC.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import signal

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.timebase import HOP, SAMPLE_RATE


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


# ----------------------------------------------------------------------------- basics
def rms(x: np.ndarray) -> float:
    """Root mean square of a signal (0 for an empty one)."""
    return float(np.sqrt(np.mean(np.square(x, dtype=np.float64)))) if x.size else 0.0


def apply_gain(x: np.ndarray, db: float) -> np.ndarray:
    """Scale by ``db`` decibels."""
    return (x * np.float32(10.0 ** (db / 20.0))).astype(np.float32)


def hard_clip(x: np.ndarray, level: float) -> np.ndarray:
    """Clip to [-level, level]."""
    return np.clip(x, -level, level).astype(np.float32)


def colored_noise(n: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Unit-RMS noise: ``white`` (flat), ``pink`` (1/f power) or ``brown`` (1/f^2 power)."""
    white = rng.standard_normal(n)
    if kind == "white":
        out = white
    else:
        spec = np.fft.rfft(white)
        f = np.fft.rfftfreq(n, 1.0 / SAMPLE_RATE)
        f[0] = f[1] if n > 1 else 1.0
        f = np.maximum(f, 20.0)  # no runaway DC drift
        spec = spec / (np.sqrt(f) if kind == "pink" else f)
        out = np.fft.irfft(spec, n)
    r = rms(out)
    return (out / r if r > 0 else out).astype(np.float32)


def add_noise(x: np.ndarray, noise: np.ndarray, snr_db: float, ref_rms: float | None = None) -> np.ndarray:
    """Add ``noise`` scaled so that ``ref_rms`` (default: RMS of ``x``) / noise RMS = ``snr_db``."""
    ref = rms(x) if ref_rms is None else ref_rms
    nr = rms(noise)
    if ref <= 0 or nr <= 0:
        return x.astype(np.float32)
    scale = ref / nr * 10.0 ** (-snr_db / 20.0)
    return (x + noise[: x.size] * np.float32(scale)).astype(np.float32)


# ------------------------------------------------------------------------------- EQ
def biquad(kind: str, f0: float, q: float = 0.7071, gain_db: float = 0.0, sr: int = SAMPLE_RATE
           ) -> tuple[np.ndarray, np.ndarray]:
    """RBJ audio-EQ-cookbook biquad ``(b, a)`` for ``lowpass``, ``highpass`` or ``peaking``."""
    w0 = 2.0 * np.pi * min(f0, 0.49 * sr) / sr
    cw, alpha = np.cos(w0), np.sin(w0) / (2.0 * q)
    if kind == "lowpass":
        b = np.array([(1 - cw) / 2, 1 - cw, (1 - cw) / 2])
        a = np.array([1 + alpha, -2 * cw, 1 - alpha])
    elif kind == "highpass":
        b = np.array([(1 + cw) / 2, -(1 + cw), (1 + cw) / 2])
        a = np.array([1 + alpha, -2 * cw, 1 - alpha])
    elif kind == "peaking":
        A = 10.0 ** (gain_db / 40.0)
        b = np.array([1 + alpha * A, -2 * cw, 1 - alpha * A])
        a = np.array([1 + alpha / A, -2 * cw, 1 - alpha / A])
    else:
        raise ValueError(f"unknown biquad kind {kind!r}")
    return b / a[0], a / a[0]


def apply_filter(x: np.ndarray, ba: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Causal IIR filtering (keeps timing: no look-ahead introduced)."""
    return signal.lfilter(ba[0], ba[1], x).astype(np.float32)


_TELEPHONE_SOS = signal.butter(4, [300.0, 3400.0], btype="bandpass", fs=SAMPLE_RATE, output="sos")


def telephone_band(x: np.ndarray) -> np.ndarray:
    """300-3400 Hz band-pass (4th-order Butterworth), like a phone line."""
    return signal.sosfilt(_TELEPHONE_SOS, x).astype(np.float32)


def random_eq(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random microphone: some of high-pass, low-pass and a peaking boost/cut."""
    if rng.random() < 0.6:
        x = apply_filter(x, biquad("highpass", float(np.exp(rng.uniform(np.log(40), np.log(400))))))
    if rng.random() < 0.6:
        x = apply_filter(x, biquad("lowpass", float(rng.uniform(3000, 7500))))
    if rng.random() < 0.7:
        x = apply_filter(x, biquad("peaking", float(np.exp(rng.uniform(np.log(150), np.log(5000)))),
                                   q=float(rng.uniform(0.5, 2.0)), gain_db=float(rng.uniform(-10, 10))))
    return x


# --------------------------------------------------------------------------- reverb
def synth_rir(rt60: float, rng: np.random.Generator, drr_db: float = 3.0, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Synthetic room impulse response: direct path, 1-15 ms pre-delay, decaying noise tail.

    The tail's energy falls 60 dB in ``rt60`` seconds; its total energy relative to the
    direct path is set by ``drr_db``. The tail is low-passed a little (air absorption).
    """
    n = int(min(rt60 * 1.1, 1.0) * sr) + 1
    pre = int(rng.uniform(0.001, 0.015) * sr)
    t = np.arange(n - pre) / sr
    tail = rng.standard_normal(n - pre) * np.exp(-6.907755 * t / rt60)  # ln(1000) = 60 dB
    tail = signal.lfilter(*biquad("lowpass", float(rng.uniform(4000, 7500)), sr=sr), tail)
    e = float(np.sum(tail ** 2))
    h = np.zeros(n)
    h[0] = 1.0
    if e > 0:
        h[pre:] = tail * np.sqrt(10.0 ** (-drr_db / 10.0) / e)
    return h.astype(np.float32)


def reverb(x: np.ndarray, rir: np.ndarray) -> np.ndarray:
    """Convolve with ``rir`` (direct path at lag 0, so timing is kept) and keep the length."""
    y = signal.oaconvolve(x, rir, mode="full")[: x.size]
    return y.astype(np.float32)


def energy_decay_time(x: np.ndarray, after: int, drop_db: float = 30.0, sr: int = SAMPLE_RATE) -> float:
    """Seconds after sample ``after`` until the remaining energy falls by ``drop_db`` (Schroeder)."""
    tail = np.square(x[after:].astype(np.float64))
    edc = np.cumsum(tail[::-1])[::-1]
    if edc.size == 0 or edc[0] <= 0:
        return 0.0
    below = np.nonzero(edc <= edc[0] * 10.0 ** (-drop_db / 10.0))[0]
    return float(below[0] / sr) if below.size else float(edc.size / sr)


# ---------------------------------------------------------------------------- speed
def warp_positions(n_bins: int, factor: float, knee: float = 0.8) -> np.ndarray:
    """Fractional DFT-bin positions at which a warped spectrum's bins ``0..n_bins-1`` read
    the original one, for a vocal-tract-length factor ``factor``.

    Below the knee, bin ``k`` reads ``k / factor`` (so content moves up by ``factor``);
    above it a straight line meets the last bin, so nothing falls off the top and no
    band goes empty. ``factor == 1`` gives the identity.
    """
    top = float(n_bins - 1)
    k = np.arange(n_bins, dtype=np.float64)
    k0 = knee * top * min(1.0, factor)  # warped-domain knee: its source bin stays inside
    src0 = k0 / factor
    return np.where(k <= k0, k / factor, src0 + (k - k0) * (top - src0) / max(top - k0, 1e-9))


def speed_crop(audio: np.ndarray, targets: Sequence[np.ndarray], start_frame: int, n_frames: int,
               factor: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """Cut ``n_frames`` frames of output played ``factor`` times faster, from ``start_frame``.

    Reads ``n_frames * factor`` frames of source audio (zero-padded past either end),
    resamples it to ``n_frames * HOP`` samples (band-limited: pitch and formants scale by
    ``factor``) and linearly interpolates each per-frame target array (frames first) at
    the matching source times, so output frame ``j`` shows the teacher at source frame
    ``start_frame + j * factor``.
    """
    n_out = n_frames * HOP
    # whole source frames: exact target interpolation, FFT lengths with small factors
    n_src = _fast_frames(max(1, int(round(n_frames * factor)))) * HOP
    s0 = start_frame * HOP
    seg = _slice_padded(audio, s0, n_src)
    if n_src == n_out:
        y = seg.astype(np.float32)
    else:
        # FFT resampling of a short segment: band-limited and exact length.
        y = signal.resample(seg.astype(np.float64), n_out).astype(np.float32)
    src_t = start_frame + np.arange(n_frames) * (n_src / n_out)
    outs = []
    for tgt in targets:
        f = tgt.shape[0]
        i0 = np.clip(np.floor(src_t).astype(np.int64), 0, f - 1)
        i1 = np.clip(i0 + 1, 0, f - 1)
        frac = (src_t - np.floor(src_t)).reshape((-1,) + (1,) * (tgt.ndim - 1)).astype(np.float32)
        v = tgt[i0] * (1 - frac) + tgt[i1] * frac
        outside = (src_t < 0) | (src_t > f - 1)
        v[outside] = 0.0  # past the clip: neutral, like the zero-padded audio
        outs.append(v.astype(np.float32))
    return y, outs


def _fast_frames(n: int) -> int:
    """``n`` or a neighbour (within 2 %) whose ``n * HOP`` has only small prime factors (fast FFT)."""
    from scipy.fft import next_fast_len

    for m in range(n, n + max(1, n // 50) + 1):
        if next_fast_len(m * HOP, real=True) == m * HOP:
            return m
    return n


def _slice_padded(x: np.ndarray, start: int, n: int) -> np.ndarray:
    out = np.zeros(n, np.float32)
    a, b = max(start, 0), min(start + n, x.size)
    if b > a:
        out[a - start:b - start] = x[a:b]
    return out


# --------------------------------------------------------------------------- events
def breath(n: int, rng: np.random.Generator) -> np.ndarray:
    """A breath-like burst: band-passed noise (400-2500 Hz centre) under a raised-sine envelope."""
    noise = rng.standard_normal(n)
    fc = float(rng.uniform(400, 2500))
    lo, hi = fc / 2.0, min(fc * 2.0, 7000.0)
    sos = signal.butter(2, [lo, hi], btype="bandpass", fs=SAMPLE_RATE, output="sos")
    y = signal.sosfilt(sos, noise)
    env = np.sin(np.pi * np.arange(n) / max(n - 1, 1)) ** 2
    y = y * env
    r = rms(y)
    return (y / r if r > 0 else y).astype(np.float32)


def click(n: int, rng: np.random.Generator) -> np.ndarray:
    """A mouse/keyboard/lip-smack-like click: a few ms of decaying noise, rest zero."""
    y = np.zeros(n, np.float32)
    k = min(n, int(rng.uniform(0.002, 0.012) * SAMPLE_RATE))
    y[:k] = rng.standard_normal(k) * np.exp(-np.arange(k) / (k / 4.0 + 1.0))
    r = rms(y[:k])
    return y / r if r > 0 else y


def silent_runs(weights: np.ndarray, feat: np.ndarray, min_len: int, thresh: float = 0.05
                ) -> list[tuple[int, int]]:
    """(start, end) frame runs of at least ``min_len`` where the teacher is (near) neutral."""
    quiet = (np.abs(weights).max(axis=1) < thresh) & (np.abs(feat).reshape(feat.shape[0], -1).max(axis=1) < thresh)
    runs, start = [], None
    for i, q in enumerate(np.append(quiet, False)):
        if q and start is None:
            start = i
        elif not q and start is not None:
            if i - start >= min_len:
                runs.append((start, i))
            start = None
    return runs


def _event(n: int, rng: np.random.Generator) -> np.ndarray:
    kind = rng.integers(3)
    if kind == 0:
        return breath(n, rng)
    if kind == 1:
        return click(n, rng)
    return colored_noise(n, ("white", "pink", "brown")[rng.integers(3)], rng)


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
        if c.p_eq > 0 and rng.random() < c.p_eq:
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
        kinds = ["white", "pink", "brown"] + (["babble"] if self.noise_pool else [])
        kind = kinds[rng.integers(len(kinds))]
        if kind != "babble":
            return colored_noise(n, kind, rng)
        out = np.zeros(n, np.float32)
        for _ in range(int(rng.integers(2, 6))):
            src = self.noise_pool[rng.integers(len(self.noise_pool))]
            if src.size <= n:
                seg = _slice_padded(src, 0, n)
            else:
                seg = src[int(rng.integers(src.size - n)):][:n].astype(np.float32)
            r = rms(seg)
            if r > 0:
                out += seg / r
        return out

    def _nonspeech(self, n: int, level: float, rng: np.random.Generator) -> np.ndarray:
        room = colored_noise(n, ("white", "pink", "brown")[rng.integers(3)], rng) * level * 10 ** (
            -rng.uniform(*self.cfg.nonspeech_range_db) / 20)
        x = room.astype(np.float32)
        for _ in range(int(rng.integers(1, 4))):
            k = int(rng.uniform(0.05, 0.6) * SAMPLE_RATE)
            k = min(k, n)
            s = int(rng.integers(0, n - k + 1))
            x[s:s + k] += _event(k, rng) * np.float32(level * 10 ** (-rng.uniform(0, 20) / 20))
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
            ev = _event(k * HOP, rng) * np.float32(level * 10 ** (-rng.uniform(0, 20) / 20))
            x[(offset + s) * HOP:(offset + s + k) * HOP] += ev
            feat[s:s + k] = 0.0
            weights[s:s + k] = 0.0
        return x
