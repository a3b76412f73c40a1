"""Temporal post-processing of blendshape curves: the paper's Gaussian filter and blinks.

* :func:`gaussian_filter_time` smooths solved weights along time (AnyTalk applies a
  Gaussian filter after the per-frame optimisation).
* :func:`blink_ramp` is the paper's triangular blink, ``w = (t-s)/d`` on the way up and
  ``(d-t+s)/d`` on the way down; :func:`random_blinks` scatters such blinks over a clip
  for naturalness (the student never sees eyes, so blinks are added afterwards).
* :func:`clip_unit` clips weights to [0, 1] cheaply enough for the live path.

The ramp peaks at 0.5 at the blink's midpoint ``s + d/2`` exactly as the formula in the
paper says; pass ``peak`` to :func:`random_blinks` to scale it (1.0 = fully closed).
"""
from __future__ import annotations

import numpy as np

from anytalk_rt.errors import AnyTalkError


def clip_unit(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``np.clip(x, 0, 1, out=out)`` as two bare ufunc calls: ``np.clip`` passes through
    several Python layers, which cost tens of µs on a thread that just woke up."""
    np.maximum(x, 0.0, out=out)
    return np.minimum(out, 1.0, out=out)


def gaussian_filter_time(weights: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-filter (F, N) weights along time (axis 0) and clip them to [0, 1].

    ``sigma`` is in frames; ``sigma <= 0`` returns a clipped copy. Edges use the
    ``nearest`` mode so a clip that starts or ends open is not pulled towards zero.
    """
    w = np.asarray(weights)
    if w.ndim != 2:
        raise AnyTalkError(f"weights must be (frames, shapes), got shape {w.shape}")
    if sigma < 0 or not np.isfinite(sigma):
        raise AnyTalkError(f"Gaussian filter sigma must be >= 0 frames, got {sigma}")
    out_dtype = w.dtype if np.issubdtype(w.dtype, np.floating) else np.float64
    if sigma == 0 or w.shape[0] < 2:
        return np.clip(w, 0.0, 1.0).astype(out_dtype)
    from scipy.ndimage import gaussian_filter1d

    sm = gaussian_filter1d(w.astype(np.float64), float(sigma), axis=0, mode="nearest")
    return np.clip(sm, 0.0, 1.0).astype(out_dtype)


def blink_ramp(t: np.ndarray | float, s: float, d: float) -> np.ndarray | float:
    """The paper's triangular blink weight at time(s) ``t`` for a blink starting at ``s``
    lasting ``d`` (same unit as ``t``, e.g. seconds or frames).

    ``w = (t-s)/d`` for ``s <= t < s+d/2``, ``(d-t+s)/d`` for ``s+d/2 <= t < s+d``, else 0.
    A plain ``float`` ``t`` gives a float, without numpy (the live path, once per frame).
    """
    if not d > 0:
        raise AnyTalkError(f"blink duration must be > 0, got {d}")
    if type(t) is float:
        return (t - s) / d if s <= t < s + d / 2 else (d - t + s) / d if s + d / 2 <= t < s + d else 0.0
    t = np.asarray(t, dtype=np.float64)
    up = (t >= s) & (t < s + d / 2)
    down = (t >= s + d / 2) & (t < s + d)
    return np.where(up, (t - s) / d, np.where(down, (d - t + s) / d, 0.0))


def random_blinks(n_frames: int, fps: float, rng: np.random.Generator, rate_hz: float = 0.25,
                  duration_s: float = 0.25, min_gap_s: float = 1.0, peak: float = 2.0) -> np.ndarray:
    """(n_frames,) blink curve with blinks at random times (a Poisson process, thinned so
    blinks are at least ``min_gap_s`` apart).

    ``rate_hz`` is the mean blink rate (people blink ~15 times a minute), ``duration_s``
    the ramp length ``d``, and ``peak`` scales the ramp (the raw ramp tops out at 0.5;
    the default 2.0 closes the eye fully). The result is clipped to [0, 1].
    """
    if n_frames < 0 or fps <= 0 or rate_hz < 0 or duration_s <= 0 or min_gap_s < 0:
        raise AnyTalkError("random_blinks needs n_frames >= 0, fps > 0, rate_hz >= 0, "
                           "duration_s > 0 and min_gap_s >= 0")
    t = np.arange(n_frames) / float(fps)
    out = np.zeros(n_frames)
    total = n_frames / float(fps)
    start = float(rng.exponential(1.0 / rate_hz)) if rate_hz > 0 else total
    while start < total:
        out = np.maximum(out, blink_ramp(t, start, duration_s))
        start += max(min_gap_s, duration_s) + float(rng.exponential(1.0 / rate_hz))
    return np.clip(out * peak, 0.0, 1.0)
