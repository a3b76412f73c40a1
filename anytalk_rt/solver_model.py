"""The solver's objective for one rig: per-rig constants (:class:`SolverModel`, cached
per rig), the objective and its gradients over the solved shapes (see :mod:`anytalk_rt.solver`
for the objective)."""
from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.landmarks import N_TALK, OPEN_PAIR_TALK, TALK_LANDMARKS
from anytalk_rt.solver_config import SolverConfig


# --------------------------------------------------------------------------- model
class SolverModel:
    """Per-rig, per-option constants of the objective over the solved shapes."""

    def __init__(self, rl, cfg: SolverConfig, mask: np.ndarray) -> None:
        unit = cfg.unit_px or float(max(rl.camera.width, rl.camera.height))
        talk = list(TALK_LANDMARKS)
        basis = rl.basis[:, talk, :] / unit  # (N,14,2)
        # Shapes that do not move any talk landmark have optimum 0 (L1 >= 0): drop them.
        moves = np.abs(basis).reshape(len(basis), -1).max(axis=1) > 0
        self.n_all = int(len(basis))
        self.n_reg = max(int(mask.sum()), 1)
        self.idx = np.flatnonzero(mask & moves)
        self.unit = unit
        n = len(self.idx)
        self.n = n
        self.base = rl.base[talk] / unit  # (14,2)
        self.A = basis[self.idx].reshape(n, 2 * N_TALK)  # (n,28)
        i51, i57 = OPEN_PAIR_TALK
        self.o = basis[self.idx, i57, 1] - basis[self.idx, i51, 1]  # (n,)
        self.open0 = float(self.base[i57, 1] - self.base[i51, 1])
        self.kt = cfg.w_talk / (2 * N_TALK)
        self.wo = cfg.w_open
        self.asym = cfg.w_asym
        self.c = cfg.w_reg / self.n_reg
        self.lam = cfg.smooth
        self.P = 2 * self.kt * self.A @ self.A.T  # Hessian of the talk term
        self.Pc = np.ascontiguousarray(self.P)  # for the compiled kernel
        self.oc = np.ascontiguousarray(self.o)
        # A tiny ridge keeps reduced Hessians invertible when shapes look alike in 2D;
        # it moves the objective by < 1e-9 (weights are <= 1).
        self.ridge = 1e-12 * max(float(np.trace(self.P)), 1.0) / max(n, 1)
        self.Ppad = np.zeros((n + 1, n + 1))
        self.Ppad[:n, :n] = self.P
        self.opad = np.r_[self.o, 0.0]
        self.cpad = np.r_[np.full(n, self.c), 0.0]

    def targets(self, target_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residual targets r (F,28) and opening offsets d (F,) in units."""
        t = target_px / self.unit
        r = (t - self.base).reshape(len(t), 2 * N_TALK)
        i51, i57 = OPEN_PAIR_TALK
        d = (t[:, i57, 1] - t[:, i51, 1]) - self.open0
        return r, d


def check_target(target: np.ndarray) -> np.ndarray:
    """Target talk landmarks as float64 (F, 14, 2); bad shape or NaN -> :class:`AnyTalkError`."""
    t = np.asarray(target, dtype=np.float64)
    if t.ndim != 3 or t.shape[1:] != (N_TALK, 2):
        raise AnyTalkError(f"target talk landmarks must be (frames, {N_TALK}, 2), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise AnyTalkError("target talk landmarks contain NaN/inf: fill or drop those frames first")
    return t


def resolve_mask(rl, cfg: SolverConfig, mask: np.ndarray | None) -> np.ndarray:
    """The solved shapes: ``mask``, else ``cfg.shapes``, else the rig's (cached) speech mask."""
    n = rl.basis.shape[0]
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (n,) or m.dtype != bool:
            raise AnyTalkError(f"shape mask must be a boolean array of length {n}, got {m.dtype} {m.shape}")
        return m.copy()
    if cfg.shapes is not None:
        m = np.zeros(n, dtype=bool)
        for name in cfg.shapes:
            m[rl.rig.index(name)] = True
        return m
    # The rig's speech mask is cached with the rig's models (name matching costs ~1 ms).
    try:
        per_rl = _MODELS.setdefault(rl, {})
    except TypeError:  # not weak-referenceable: no cache
        return rl.rig.speech_mask()
    if "speech_mask" not in per_rl:
        per_rl["speech_mask"] = rl.rig.speech_mask()
    return per_rl["speech_mask"].copy()


# Per-RigLandmarks cache of models so repeated solves (one per clip) share the reduced
# inverses; keyed weakly so a dropped rig frees its cache.
_MODELS: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


def model_for(rl, cfg: SolverConfig, mask: np.ndarray) -> SolverModel:
    """The (cached) :class:`SolverModel` of ``rl`` for these options and mask."""
    key = (cfg.w_talk, cfg.w_open, cfg.w_asym, cfg.w_reg, cfg.smooth, cfg.unit_px, mask.tobytes())
    try:
        per_rl = _MODELS.setdefault(rl, {})
    except TypeError:  # not weak-referenceable: no cache
        return SolverModel(rl, cfg, mask)
    m = per_rl.get(key)
    if m is None:
        if len(per_rl) > 8:
            mask_ = per_rl.get("speech_mask")
            per_rl.clear()
            if mask_ is not None:
                per_rl["speech_mask"] = mask_
        m = per_rl[key] = SolverModel(rl, cfg, mask)
    return m


def clear_cache() -> None:
    """Forget cached per-rig solver models (for timing cold starts)."""
    _MODELS.clear()


# ---------------------------------------------------------------------- objective
def reduced_objective(m: SolverModel, w: np.ndarray, r: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(F,) objective of reduced weights w (F,n), computed from residuals (no cancellation)."""
    res = w @ m.A - r
    s = w @ m.o - d
    a = np.where(s < 0, m.asym, 1.0)
    f = m.kt * np.einsum("ij,ij->i", res, res) + m.wo * a * s * s + m.c * w.sum(axis=1)
    if m.lam > 0 and len(w) > 1:
        dw = np.diff(w, axis=0)
        f[1:] += m.lam * np.einsum("ij,ij->i", dw, dw)
    return f


def neighbour_sum(w: np.ndarray) -> np.ndarray:
    """Per frame, the sum of the previous and next frame's weights (0 past the ends)."""
    nb = np.zeros_like(w)
    nb[1:] += w[:-1]
    nb[:-1] += w[1:]
    return nb


def frame_gradient(m: SolverModel, w, q, d, nb=None, k=None):
    """Gradient of the per-frame objective; ``q`` = 2 kt r A^T, ``nb``/``k`` the temporal
    neighbour sum and count (the coupled term, frames' neighbours held fixed)."""
    s = w @ m.o - d
    a = np.where(s < 0, m.asym, 1.0)
    g = w @ m.P - q + m.c + (2 * m.wo * a * s)[:, None] * m.o
    if nb is not None:
        g += 2 * m.lam * (k[:, None] * w - nb)
    return g


def projected_gradient(w, g):
    """(F,) largest gradient entry that can still decrease the objective inside [0, 1]."""
    pg = g.copy()
    at0 = w <= 0
    at1 = w >= 1
    pg[at0] = np.minimum(g[at0], 0)
    pg[at1] = np.maximum(g[at1], 0)
    return np.abs(pg).max(axis=1) if w.shape[1] else np.zeros(len(w))


def clip_gradient(m: SolverModel, w, q, d):
    """Gradient of the whole clip's objective including the temporal term."""
    g = frame_gradient(m, w, q, d)
    if m.lam > 0 and len(w) > 1:
        dw = np.diff(w, axis=0)
        g[1:] += 2 * m.lam * dw
        g[:-1] -= 2 * m.lam * dw
    return g
