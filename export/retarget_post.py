"""The stages after Feat2BS in the student's graph, as the Feat2BS refit must see them.

In the exported model Feat2BS's per-frame weights are not the output: with
``gate_weights`` they are multiplied by the speech gate, then the causal weight FIR
(``smooth_weights_sigma``, group delay ``smooth_weights_half_width`` frames) averages the
last ``K`` frames (:class:`~anytalk_rt.train_distill.student.model.Student`). The run's
Audio2Feat was trained end to end through both, so its features lead the teacher's by the
FIR's delay, and the jointly trained Feat2BS closes the lips *after* the FIR. A refit that
pairs each audio-pass frame with its solved weights, per frame, learns the lead as an
error and the FIR then smears the short P/B/M closures open (docs/RETARGET.md,
"Where closure was lost").

The refit therefore predicts every training frame as the graph does: ``y[t] = sum_j
coef[t, j] * out(feat2bs(x[index[t, j]]))`` (``out``: the sigmoid of
:func:`~anytalk_rt.train_distill.student.model.weights_from_logits`). :func:`graph_windows` gives ``index`` and
``coef`` for one audio-pass clip; :func:`frame_windows` gives the identity windows of the
teacher-feature frames (``y[t] = feat2bs(x[t])``, which the runtime never sees and which
keep the map itself anchored to the solve). Overview: :mod:`anytalk_rt.export.retarget`.
"""
from __future__ import annotations

import numpy as np


def post_taps(source) -> np.ndarray:
    """Taps (K,) of the run's weight FIR, oldest frame first (``[1.0]`` without one)."""
    from anytalk_rt.train_distill.student.model import smoothing_taps

    return smoothing_taps(source.cfg.smooth_weights_sigma, source.cfg.smooth_weights_half_width)


def gates_weights(source) -> bool:
    """True when the run's graph multiplies Feat2BS's weights by its speech gate."""
    return bool(source.cfg.gate_weights and source.gate_head is not None)


def frame_windows(n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Identity windows of ``n`` frames: ``index (n, k)`` all ``t``, ``coef`` one-hot on the last column."""
    index = np.repeat(np.arange(n, dtype=np.int64)[:, None], k, axis=1)
    coef = np.zeros((n, k), np.float32)
    coef[:, -1] = 1.0
    return index, coef


def graph_windows(n: int, taps: np.ndarray, gate: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Windows of one clip's ``n`` frames as the graph combines them after Feat2BS.

    ``index[t, j] = t - K + 1 + j`` (clamped at 0) and ``coef[t, j] = taps[j] * gate[t - K + 1 + j]``,
    0 before the first frame (there the graph has its lead-in frames of the padded audio,
    near rest). ``gate`` (n,) in [0, 1], or ``None`` when the graph does not gate the weights.
    """
    k = len(taps)
    src = np.arange(n, dtype=np.int64)[:, None] - (k - 1) + np.arange(k, dtype=np.int64)[None, :]
    valid = src >= 0
    index = np.where(valid, src, 0)
    g = np.ones(n, np.float32) if gate is None else np.asarray(gate, np.float32).reshape(n)
    coef = np.where(valid, np.asarray(taps, np.float32)[None, :] * g[index], 0.0).astype(np.float32)
    return index, coef


def combine(frame_weights, coef):
    """Graph output (B, N) from per-frame weights (B, K, N) and ``coef`` (B, K) (torch or numpy)."""
    return (frame_weights * coef[..., None]).sum(-2)
