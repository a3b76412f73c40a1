"""Signal primitives of the training augmentation (:mod:`augment` draws and combines them):
level and noise, EQ, synthetic reverb, speed change and vocal-tract warp, breaths and clicks.

Plain numpy/scipy functions of a signal and a ``numpy.random.Generator``; 16 kHz audio and
100 fps targets (:mod:`anytalk_rt.timebase`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import signal

from anytalk_rt.timebase import HOP, SAMPLE_RATE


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


def narrowband(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An 8 kHz voice path (phone, Bluetooth hands-free headset, VoIP) heard at 16 kHz: a steep
    low-pass at 3.3-3.9 kHz (the codec's anti-aliasing), a 100-300 Hz high-pass, and half the
    time G.711 mu-law 8-bit companding."""
    lp = signal.butter(8, float(rng.uniform(3300.0, 3900.0)), btype="lowpass", fs=SAMPLE_RATE, output="sos")
    hp = signal.butter(2, float(rng.uniform(100.0, 300.0)), btype="highpass", fs=SAMPLE_RATE, output="sos")
    y = signal.sosfilt(hp, signal.sosfilt(lp, x))
    if rng.random() < 0.5:
        peak = float(np.max(np.abs(y))) if y.size else 0.0
        if peak > 0:
            mu = 255.0
            v = np.clip(y / peak, -1.0, 1.0)
            code = np.round(np.sign(v) * np.log1p(mu * np.abs(v)) / np.log1p(mu) * 127.0) / 127.0
            y = np.sign(code) * np.expm1(np.abs(code) * np.log1p(mu)) / mu * peak
    return y.astype(np.float32)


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
    seg = slice_padded(audio, s0, n_src)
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


def slice_padded(x: np.ndarray, start: int, n: int) -> np.ndarray:
    """``x[start:start + n]`` as float32, zero-padded where it runs past either end."""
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


def random_event(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` samples of one non-speech event: a breath, a click or a patch of coloured noise."""
    kind = rng.integers(3)
    if kind == 0:
        return breath(n, rng)
    if kind == 1:
        return click(n, rng)
    return colored_noise(n, ("white", "pink", "brown")[rng.integers(3)], rng)
