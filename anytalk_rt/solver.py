"""The AnyTalk blendshape solver: per-frame weights whose projected talk landmarks match
target landmarks (from a video, or from features).

Objective, per frame, with coordinates in units of the image size (pixels / 512 for the
default 512x512 camera, so the paper's constants keep their meaning)::

    L_talk = mean over the 14 talk landmarks and 2 coordinates of (model - target)^2
    L_open = w_asym * (open_model - open_target)^2,  open = y57 - y51 (image y down)
             w_asym = 3 when open_model < open_target (mouth too closed) else 1
    L_reg  = mean |w| over the solved (unmasked) shapes
    L      = 1e5 L_talk + 8e3 L_open + 10 L_reg,  0 <= w <= 1

plus an optional temporal term ``smooth * sum_t ||w_t - w_{t-1}||^2`` (default 0) and a
Gaussian filter in time applied after solving (:mod:`anytalk_rt.filters`).

Under the orthographic camera the landmarks are linear in the weights, so per frame
``L`` is a convex, box-constrained quadratic plus a linear term (L1 is linear on w >= 0);
the asymmetric opening term only switches the curvature along one direction, which
makes ``L`` piecewise quadratic and C1. Two minimisers:

* ``method="adam"``: the paper's reference (Adam, 200 iterations, lr 5e-3, projection
  onto [0, 1] after each step), batched over frames in numpy.
* ``method="fast"`` (default): an exact primal active-set method, vectorised over
  frames. The Hessian of the talk term is the same for every frame of a rig and is
  formed once. Each frame keeps the weights that are strictly inside the box ("free")
  together with the inverse of their Hessian block; a Newton step on the free weights,
  a ratio test against the box and an exact line search through the opening kink give
  monotone descent; a weight that hits a bound leaves the free set, and at the minimum
  of the current face the weights whose multipliers have the wrong sign join it.
  Joining, leaving and switching the opening curvature are rank-one updates of the
  inverse (bordering, downdate, Sherman-Morrison), so there is no per-frame Python
  work. Frames 0, 8, 16, ... start from zero; the rest start from the state of an
  already solved neighbour (halving the stride), which saves most of the work. A frame
  is done when the projected gradient is below ``tol`` (the KKT conditions), so the
  result is the exact minimiser up to rounding. A 1e-12 relative ridge keeps the
  reduced Hessians invertible when shapes look alike in 2D. With ``smooth > 0`` the
  frames are coupled; red-black block coordinate descent then solves even and odd
  frames alternately, exactly, with their neighbours held fixed.

  The same method also exists as a compiled kernel (``SolverConfig.kernel``, default
  ``"auto"``): when numba imports (it is optional, imported lazily, never required),
  frames are solved one after another in compiled code, each from its predecessor's
  minimiser and free set, refactorising the free Hessian block (Cholesky) every step.
  Vectorised numpy spends ~5 us of call overhead per frame-iteration; the kernel needs
  ~1 us per frame-iteration and fewer iterations (the previous frame is the nearest
  start), about 5x faster on one core. Both stop on the same KKT test, so they return
  the same minimiser up to ``tol``. :func:`prepare_kernel` loads it ahead of a timed
  run (numba compiles once per machine and caches the result next to this file or in
  its user cache).
"""
from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.landmarks import N_TALK, OPEN_PAIR_TALK, TALK_LANDMARKS

METHODS = ("fast", "adam")
KERNELS = ("auto", "numba", "numpy")


@dataclass
class SolverConfig:
    """Options of :func:`solve`; the defaults are the paper's."""

    method: str = "fast"
    """``"fast"`` (exact active-set method) or ``"adam"`` (the paper's reference)."""
    w_talk: float = 1e5
    """Weight of L_talk (mean squared talk-landmark error, image-size units)."""
    w_open: float = 8e3
    """Weight of L_open (squared error of the 51-57 lip opening)."""
    w_asym: float = 3.0
    """Factor on L_open when the model's mouth is less open than the target's."""
    w_reg: float = 10.0
    """Weight of L_reg, the mean of |w| over solved shapes (L1 sparsity)."""
    smooth: float = 0.0
    """lambda of the optional temporal term lambda * sum ||w_t - w_{t-1}||^2 (0 = off)."""
    sigma: float = 1.0
    """Gaussian filter in time applied after solving, in frames (0 = off)."""
    unit_px: float | None = None
    """Pixels per coordinate unit; None = the camera's image size (512 by default)."""
    shapes: list[str] | None = None
    """Names of the shapes to solve; None = the rig's speech shapes (``rig.speech_mask()``).
    Other shapes stay at 0."""
    adam_iters: int = 200
    """Adam: number of iterations."""
    adam_lr: float = 5e-3
    """Adam: learning rate."""
    max_iter: int = 100
    """fast: most active-set iterations per batch of frames (numpy) or per frame (numba);
    a frame still failing the KKT test then is returned as it is (feasible, better than
    its start) and counted in ``SolveResult.converged``."""
    tol: float = 1e-7
    """fast: KKT tolerance on the projected gradient (objective units per unit weight)."""
    kernel: str = "auto"
    """fast: ``"auto"`` (the compiled numba kernel when numba imports, else numpy),
    ``"numba"`` (error when numba is missing) or ``"numpy"``. Both reach the same
    minimiser (up to ``tol``)."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of every field."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SolverConfig":
        """Build from :meth:`to_dict` output; unknown keys are an error."""
        cfg = cls(**check_config_keys(cls, d, "solver config"))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Raise :class:`AnyTalkError` naming the first bad option."""
        if self.method not in METHODS:
            raise AnyTalkError(f"solver method must be one of {', '.join(METHODS)}, got '{self.method}'")
        for name in ("w_talk", "w_open", "w_asym", "w_reg", "smooth", "sigma", "adam_lr", "tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise AnyTalkError(f"solver option {name} must be a finite number >= 0, got {v}")
        if self.kernel not in KERNELS:
            raise AnyTalkError(f"solver kernel must be one of {', '.join(KERNELS)}, got '{self.kernel}'")
        if self.unit_px is not None and not (np.isfinite(self.unit_px) and self.unit_px > 0):
            raise AnyTalkError(f"solver option unit_px must be > 0, got {self.unit_px}")
        if self.adam_iters < 0 or self.max_iter < 1:
            raise AnyTalkError("solver options adam_iters must be >= 0 and max_iter >= 1")


@dataclass
class SolveResult:
    """Output of :func:`solve`.

    Attributes:
        weights: (F, N) float32 weights for every rig shape (masked shapes are 0), after
            the Gaussian filter when ``config.sigma > 0``.
        objective: (F,) float64 objective of the minimiser, before the filter.
        iterations: iterations run (fast: active-set + fallback steps; adam: Adam steps).
        converged: fraction of frames whose minimiser passed the KKT test.
        raw_weights: (F, N) float32 minimiser before the filter.
        config: the options used (``SolverConfig.to_dict()``).
    """

    weights: np.ndarray
    objective: np.ndarray
    iterations: int
    converged: float
    raw_weights: np.ndarray
    config: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- model
class _Model:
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


def _check_target(target: np.ndarray) -> np.ndarray:
    t = np.asarray(target, dtype=np.float64)
    if t.ndim != 3 or t.shape[1:] != (N_TALK, 2):
        raise AnyTalkError(f"target talk landmarks must be (frames, {N_TALK}, 2), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise AnyTalkError("target talk landmarks contain NaN/inf: fill or drop those frames first")
    return t


def _resolve_mask(rl, cfg: SolverConfig, mask: np.ndarray | None) -> np.ndarray:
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


def _model_for(rl, cfg: SolverConfig, mask: np.ndarray) -> _Model:
    key = (cfg.w_talk, cfg.w_open, cfg.w_asym, cfg.w_reg, cfg.smooth, cfg.unit_px, mask.tobytes())
    try:
        per_rl = _MODELS.setdefault(rl, {})
    except TypeError:  # not weak-referenceable: no cache
        return _Model(rl, cfg, mask)
    m = per_rl.get(key)
    if m is None:
        if len(per_rl) > 8:
            mask_ = per_rl.get("speech_mask")
            per_rl.clear()
            if mask_ is not None:
                per_rl["speech_mask"] = mask_
        m = per_rl[key] = _Model(rl, cfg, mask)
    return m


def clear_cache() -> None:
    """Forget cached per-rig solver models (for timing cold starts)."""
    _MODELS.clear()


# ---------------------------------------------------------------------- objective
def _objective(m: _Model, w: np.ndarray, r: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(F,) objective of reduced weights w (F,n), computed from residuals (no cancellation)."""
    res = w @ m.A - r
    s = w @ m.o - d
    a = np.where(s < 0, m.asym, 1.0)
    f = m.kt * np.einsum("ij,ij->i", res, res) + m.wo * a * s * s + m.c * w.sum(axis=1)
    if m.lam > 0 and len(w) > 1:
        dw = np.diff(w, axis=0)
        f[1:] += m.lam * np.einsum("ij,ij->i", dw, dw)
    return f


def _neighbours(w: np.ndarray) -> np.ndarray:
    nb = np.zeros_like(w)
    nb[1:] += w[:-1]
    nb[:-1] += w[1:]
    return nb


def _gradient(m: _Model, w, q, d, nb=None, k=None):
    """Gradient of the per-frame objective; ``q`` = 2 kt r A^T, ``nb``/``k`` the temporal
    neighbour sum and count (the coupled term, frames' neighbours held fixed)."""
    s = w @ m.o - d
    a = np.where(s < 0, m.asym, 1.0)
    g = w @ m.P - q + m.c + (2 * m.wo * a * s)[:, None] * m.o
    if nb is not None:
        g += 2 * m.lam * (k[:, None] * w - nb)
    return g


def _projected_gradient(w, g):
    pg = g.copy()
    at0 = w <= 0
    at1 = w >= 1
    pg[at0] = np.minimum(g[at0], 0)
    pg[at1] = np.maximum(g[at1], 0)
    return np.abs(pg).max(axis=1) if w.shape[1] else np.zeros(len(w))


def _full_gradient(m: _Model, w, q, d):
    """Gradient of the whole clip's objective including the temporal term."""
    g = _gradient(m, w, q, d)
    if m.lam > 0 and len(w) > 1:
        dw = np.diff(w, axis=0)
        g[1:] += 2 * m.lam * dw
        g[:-1] -= 2 * m.lam * dw
    return g


# ---------------------------------------------------------------------- fast method
# A primal active-set method vectorised over frames. Each frame keeps its free weights in
# up to ``kmax`` slots together with the inverse K of the Hessian block of those weights;
# adding or dropping a weight and switching the opening curvature are rank-one updates of
# K, so one iteration costs O(kmax^2) per frame and no per-frame Python work. All arrays
# carry one padding column (index n, always 0) that empty slots point at.


class _Batch:
    """Active-set state of a batch of frames (all arrays padded to n+1 columns)."""

    def __init__(self, m: _Model, q: np.ndarray, d: np.ndarray, shift: np.ndarray, kmax: int):
        R = len(q)
        self.q = np.zeros((R, m.n + 1))
        self.q[:, :m.n] = q
        self.d = d
        self.shift = shift
        self.w = np.zeros((R, m.n + 1))
        self.slot = np.full((R, kmax), m.n, dtype=np.intp)
        self.K = np.zeros((R, kmax, kmax))


def _refresh(m: _Model, slot, shift, ahi) -> np.ndarray:
    """Recompute K from scratch (after rank-one updates lost accuracy)."""
    n = m.n
    H = m.Ppad[slot[:, :, None], slot[:, None, :]]
    os_ = m.opad[slot]
    a = np.where(ahi, m.asym, 1.0)
    H = H + (2 * m.wo * a)[:, None, None] * os_[:, :, None] * os_[:, None, :]
    empty = slot == n
    diag = np.where(empty, 1.0, shift[:, None] + m.ridge)
    kk = np.arange(slot.shape[1])
    H[:, kk, kk] += diag
    try:
        K = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        K = np.linalg.pinv(H, hermitian=True)
    K[empty[:, :, None] | empty[:, None, :]] = 0.0
    return K


#: Weights freed per iteration at most (more rarely pays: freed weights often bounce back).
_N_ADD = 2


def _add_weights(m: _Model, K, si, j, adding, a, sh) -> None:
    """Bordered-inverse update: weight ``j`` enters the first empty slot of rows ``adding``
    (in place; other rows are left unchanged)."""
    r = np.flatnonzero(adding)
    if not len(r):
        return
    n = m.n
    jj, sr, ar_, Kr = j[r], si[r], a[r], K[r]
    o = m.opad
    h = m.Ppad[sr, jj[:, None]] + (2 * m.wo * ar_)[:, None] * o[sr] * o[jj][:, None]
    u = np.matmul(Kr, h[:, :, None])[:, :, 0]
    hjj = m.Ppad[jj, jj] + sh[r] + m.ridge + 2 * m.wo * ar_ * o[jj] ** 2
    schur = np.maximum(hjj - np.einsum("ij,ij->i", h, u), 1e-15 * hjj)
    e = (sr == n).argmax(axis=1)
    rr = np.arange(len(r))
    u[rr, e] = -1.0
    Kr += u[:, :, None] * (u / schur[:, None])[:, None, :]
    K[r] = Kr
    sr[rr, e] = jj
    si[r] = sr


def _drop_slots(m: _Model, K, si, bs, dropping) -> None:
    """Remove slot ``bs`` of rows ``dropping`` from the free set (in place)."""
    r = np.flatnonzero(dropping)
    if not len(r):
        return
    rr = np.arange(len(r))
    b = bs[r]
    Kr = K[r]
    col = Kr[rr, :, b]
    kbb = col[rr, b]
    Kr -= col[:, :, None] * (col / np.where(kbb > 0, kbb, 1.0)[:, None])[:, None, :]
    Kr[rr, b, :] = 0.0
    Kr[rr, :, b] = 0.0
    K[r] = Kr
    si[r, b] = m.n


def _iterate(m: _Model, b: _Batch, rows: np.ndarray, tol: float, max_iter: int):
    """Active-set iterations on ``rows`` of batch ``b`` (in place).

    Returns (converged (len(rows),), overflow (len(rows),) -- needs more slots, iterations).
    """
    n = m.n
    P, o, c = m.Ppad, m.opad, m.cpad
    wo2 = 2 * m.wo
    conv_out = np.zeros(len(rows), dtype=bool)
    over_out = np.zeros(len(rows), dtype=bool)
    idx = np.asarray(rows)
    pos = np.arange(len(rows))
    w, si, K = b.w[idx], b.slot[idx], b.K[idx]
    q, d, sh = b.q[idx], b.d[idx], b.shift[idx]
    stale = np.zeros(len(idx), dtype=bool)  # last step was a full Newton step
    live = np.ones(len(idx), dtype=bool)
    its = 0

    def write_back(sel):
        b.w[idx[sel]], b.slot[idx[sel]], b.K[idx[sel]] = w[sel], si[sel], K[sel]

    for its in range(1, max_iter + 1):
        if len(idx) and live.mean() < 0.5:  # compact: finished frames leave the arrays
            write_back(~live)
            idx, pos, w, si, K, q, d, sh, stale = (x[live] for x in (idx, pos, w, si, K, q, d, sh, stale))
            live = np.ones(len(idx), dtype=bool)
        if not live.any():
            its -= 1
            break
        R = len(idx)
        ar = np.arange(R)
        s = w @ o - d
        a = np.where(s < 0, m.asym, 1.0)
        g = w @ P + (sh + m.ridge)[:, None] * w - q + c + (wo2 * a * s)[:, None] * o
        gF = np.take_along_axis(g, si, axis=1)
        subopt = np.abs(gF).max(axis=1) <= tol
        bad = stale & ~subopt & live  # a full Newton step missed the face's minimiser
        if bad.any():
            K[bad] = _refresh(m, si[bad], sh[bad], s[bad] < 0)
        free = np.zeros(w.shape, dtype=bool)
        np.put_along_axis(free, si, True, axis=1)
        viol = np.where(free, 0.0, np.where(w <= 0, -g, g))
        viol[:, n] = 0.0
        vmax = viol.max(axis=1)
        done = live & subopt & (vmax <= tol)
        conv_out[pos[done]] = True
        live &= ~done
        adding = live & subopt
        for _ in range(_N_ADD):  # free the most violating weights
            full = adding & (si != n).all(axis=1)
            if full.any():
                over_out[pos[full]] = True
                live &= ~full
                adding &= ~full
            if not adding.any():
                break
            j = viol.argmax(axis=1)
            _add_weights(m, K, si, j, adding, a, sh)
            viol[ar, j] = -np.inf
            adding &= viol.max(axis=1) > max(tol, 0.0)
        if not live.any():
            continue
        gF = np.take_along_axis(g, si, axis=1)
        gF[~live] = 0.0
        pF = -np.matmul(K, gF[:, :, None])[:, :, 0]
        p = np.zeros_like(w)
        np.put_along_axis(p, si, pF, axis=1)
        p[:, n] = 0.0
        wF = np.take_along_axis(w, si, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            tr = np.where(pF < 0, wF / -pF, np.where(pF > 0, (1 - wF) / pF, np.inf))
        tr[si == n] = np.inf
        bs = tr.argmin(axis=1)
        t_ratio = tr[ar, bs]
        # Exact line search along p of the piecewise quadratic (one curvature kink).
        op = p @ o
        G0 = np.einsum("ij,ij->i", g, p)
        Cq = np.einsum("ij,ij->i", p @ P, p) + (sh + m.ridge) * np.einsum("ij,ij->i", p, p)
        neg0 = (s < 0) | ((s == 0) & (op < 0))
        a0 = np.where(neg0, m.asym, 1.0)
        a1 = np.where(neg0, 1.0, m.asym)
        curv0 = np.maximum(Cq + wo2 * a0 * op * op, 1e-300)
        t0 = np.where(G0 < 0, -G0 / curv0, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            tb = np.where(((s < 0) & (op > 0)) | ((s > 0) & (op < 0)), -s / op, np.inf)
        cross = t0 > tb
        dphi = np.where(cross, G0 + np.where(cross, tb, 0.0) * curv0, 0.0)
        curv1 = np.maximum(Cq + wo2 * a1 * op * op, 1e-300)
        tstar = np.where(cross, tb - dphi / curv1, t0)
        blocked = (t_ratio <= tstar) & live
        t = np.maximum(np.minimum(tstar, t_ratio), 0.0)
        t[~live] = 0.0
        wn = np.clip(w + t[:, None] * p, 0.0, 1.0)
        if blocked.any():  # the first weight to hit a bound leaves the free set
            r = ar[blocked]
            vb = si[r, bs[r]]
            wn[r, vb] = np.where(pF[r, bs[r]] < 0, 0.0, 1.0)
            _drop_slots(m, K, si, bs, blocked)
        wn[:, n] = 0.0
        # Curvature of the opening term switched: Sherman-Morrison update of K.
        _switch_curvature(m, K, si, s < 0, (wn @ o - d) < 0)
        w = wn
        stale = live & ~blocked & ~cross
    write_back(np.ones(len(idx), dtype=bool))
    return conv_out, over_out, its


def _switch_curvature(m: _Model, K, si, old_hi, new_hi) -> None:
    """Sherman-Morrison update of K for rows whose opening curvature changed (in place)."""
    ch = np.flatnonzero(old_hi != new_hi)
    if not len(ch):
        return
    delta = 2 * m.wo * (np.where(new_hi[ch], m.asym, 1.0) - np.where(old_hi[ch], m.asym, 1.0))
    oF = m.opad[si[ch]]
    Kc = K[ch]
    ko = np.matmul(Kc, oF[:, :, None])[:, :, 0]
    den = 1.0 + delta * np.einsum("ij,ij->i", oF, ko)
    K[ch] = Kc - ko[:, :, None] * ((delta / den)[:, None] * ko)[:, None, :]


class _States:
    """Active-set state of every frame of a clip, for warm starts between frames."""

    def __init__(self, m: _Model, F: int, kmax: int):
        self.w = np.zeros((F, m.n + 1))
        self.slot = np.full((F, kmax), m.n, dtype=np.intp)
        self.K = np.zeros((F, kmax, kmax))
        self.ahi = np.zeros(F, dtype=bool)
        self.ok = np.zeros(F, dtype=bool)  # holds a valid state (not overflowed)
        self.conv = np.zeros(F, dtype=bool)


def _run(m: _Model, st: _States, frames, src, q, d, shift, tol, max_iter) -> int:
    """Iterate ``frames`` starting from the states of frames ``src`` (-1: from zero)."""
    kmax = st.slot.shape[1]
    b = _Batch(m, q[frames], d[frames], shift[frames], kmax)
    warm = np.flatnonzero((src >= 0) & st.ok[np.maximum(src, 0)])
    if len(warm):
        sw = src[warm]
        b.w[warm], b.slot[warm], b.K[warm] = st.w[sw], st.slot[sw], st.K[sw]
        new_hi = (b.w[warm] @ m.opad - b.d[warm]) < 0
        Kw = b.K[warm]
        _switch_curvature(m, Kw, b.slot[warm], st.ahi[sw], new_hi)
        b.K[warm] = Kw
    conv, over, its = _iterate(m, b, np.arange(len(frames)), tol, max_iter)
    st.w[frames], st.slot[frames], st.K[frames] = b.w, b.slot, b.K
    st.ahi[frames] = (b.w @ m.opad - b.d) < 0
    st.ok[frames] = ~over
    st.conv[frames] = conv
    return its


def _solve_independent(m: _Model, q, d, shift, tol, max_iter, stride=8, warm_iter=5):
    """All frames of a clip, each warm-started from a solved neighbour: frames 0, s, 2s...
    from zero, then the midpoints of solved pairs with the stride halved, each level for at
    most ``warm_iter`` iterations; frames left unsettled finish together at the end.

    Returns (w (F,n), converged (F,), iterations)."""
    F = len(q)
    kmax = min(m.n, 10)
    st = _States(m, F, kmax)
    stride = max(1, min(stride, 1 << int(np.log2(max(F // 64, 1)))))
    f0 = np.arange(0, F, stride)
    its = _run(m, st, f0, np.full(len(f0), -1), q, d, shift, tol, max_iter)
    h = stride // 2
    while h >= 1:
        t = np.arange(h, F, 2 * h)
        left, right = t - h, np.minimum(t + h, F - 1)
        dl = np.abs(q[t] - q[left]).sum(axis=1)
        dr = np.where(t + h < F, np.abs(q[t] - q[right]).sum(axis=1), np.inf)
        its += _run(m, st, t, np.where(dr < dl, right, left), q, d, shift, tol, warm_iter)
        h //= 2
    rest = np.flatnonzero(~st.conv & st.ok)
    if len(rest):
        its += _run(m, st, rest, rest, q, d, shift, tol, max_iter)
    over = np.flatnonzero(~st.ok)
    w = st.w[:, :m.n].copy()
    conv = st.conv.copy()
    if len(over) and kmax < m.n:  # more free weights than slots: redo with every slot
        wide = _States(m, len(over), m.n)
        ar = np.arange(len(over))
        its += _run(m, wide, ar, np.full(len(over), -1), q[over], d[over], shift[over], tol, max_iter)
        w[over] = wide.w[:, :m.n]
        conv[over] = wide.conv
    return w, conv, its


def _solve_batch(m: _Model, q, d, shift, tol, max_iter):
    """Independent frames from zero, no warm starts (used per half-sweep of the
    temporal coupling). Returns (w (R,n), converged (R,), iterations)."""
    R = len(q)
    st = _States(m, R, m.n)
    ar = np.arange(R)
    its = _run(m, st, ar, np.full(R, -1), q, d, shift, tol, max_iter)
    return st.w[:, :m.n], st.conv, its


def _solve_fast(m: _Model, r, d, cfg: SolverConfig):
    F = len(r)
    q = 2 * m.kt * r @ m.A.T
    kern = _select_kernel(cfg.kernel)
    if kern is not None:
        return _solve_fast_kernel(kern, m, q, d, cfg)
    if m.lam <= 0 or F < 2:
        w, conv, its = _solve_independent(m, q, d, np.zeros(F), cfg.tol, cfg.max_iter)
        return w, float(conv.mean()) if F else 1.0, its
    # Temporal coupling: red-black block coordinate descent; each half-sweep solves the
    # even (or odd) frames exactly with their neighbours held fixed.
    w, _, its = _solve_independent(m, q, d, np.zeros(F), cfg.tol, cfg.max_iter)
    k = np.full(F, 2.0)
    k[0] = k[-1] = 1.0
    for _sweep in range(1000):
        for parity in (0, 1):
            rows = np.arange(parity, F, 2)
            nb = _neighbours(w)[rows]
            sub, _, it = _solve_batch(m, q[rows] + 2 * m.lam * nb, d[rows],
                                      2 * m.lam * k[rows], cfg.tol, cfg.max_iter)
            w[rows] = sub
            its += it
        if _projected_gradient(w, _full_gradient(m, w, q, d)).max() <= cfg.tol * 10:
            break
    pg = _projected_gradient(w, _full_gradient(m, w, q, d))
    return w, float((pg <= cfg.tol * 10).mean()), its


# ------------------------------------------------------------------ compiled kernel
# The same active-set method, one frame at a time in compiled code (numba, optional):
# each frame starts from the previous frame's minimiser and free set, so most frames
# need one or two Newton steps, and the free block is simply refactorised (Cholesky)
# every iteration, which is cheap at these sizes and avoids drift of updated inverses.
# Written as one plain function so numba can compile and cache it without helpers;
# used only when numba imports (see :func:`kernel_name`).


def _frames_kernel(P, o, c, wo, asym, ridge, q, d, shift, w0, chain, tol, max_iter,
                   w_out, conv_out):  # pragma: no cover - runs compiled
    """Minimise every frame (rows of ``q``/``d``/``shift``) in place into ``w_out``.

    ``w0`` (R,n) are feasible starts; with ``chain`` frame i > 0 starts from frame i-1's
    minimiser and free set instead. Returns the total number of iterations."""
    R, n = q.shape
    wo2 = 2.0 * wo
    w = np.zeros(n)
    g = np.zeros(n)
    p = np.zeros(n)
    free = np.zeros(n, dtype=np.bool_)
    fidx = np.zeros(n, dtype=np.int64)
    L = np.zeros((n, n))
    y = np.zeros(n)
    its_total = 0
    for f in range(R):
        if not chain or f == 0:
            for j in range(n):
                w[j] = w0[f, j]
                free[j] = False
        for j in range(n):  # weights strictly inside the box start free
            if w[j] > 0.0 and w[j] < 1.0:
                free[j] = True
        sh = shift[f] + ridge
        conv = False
        for _it in range(max_iter):
            its_total += 1
            s = -d[f]
            for j in range(n):
                s += o[j] * w[j]
            a = asym if s < 0.0 else 1.0
            gmax = 0.0
            for i in range(n):
                acc = sh * w[i] - q[f, i] + c + wo2 * a * s * o[i]
                for j in range(n):
                    acc += P[i, j] * w[j]
                g[i] = acc
                if free[i] and abs(acc) > gmax:
                    gmax = abs(acc)
            if gmax <= tol:  # at the minimiser of the face: free the worst multipliers
                added = 0
                for _add in range(2):
                    vmax = tol
                    jmax = -1
                    for j in range(n):
                        if not free[j]:
                            v = -g[j] if w[j] <= 0.0 else g[j]
                            if v > vmax:
                                vmax = v
                                jmax = j
                    if jmax < 0:
                        break
                    free[jmax] = True
                    added += 1
                if added == 0:  # KKT conditions hold: done
                    conv = True
                    break
            # Newton step on the free weights: Cholesky of the free Hessian block.
            k = 0
            for j in range(n):
                if free[j]:
                    fidx[k] = j
                    k += 1
            for ii in range(k):
                i = fidx[ii]
                for jj in range(ii + 1):
                    j = fidx[jj]
                    h = P[i, j] + wo2 * a * o[i] * o[j]
                    if ii == jj:
                        h += sh
                    for m_ in range(jj):
                        h -= L[ii, m_] * L[jj, m_]
                    if ii == jj:
                        floor = 1e-14 * (P[i, i] + sh + wo2 * a * o[i] * o[i])
                        L[ii, ii] = np.sqrt(h if h > floor else floor)
                    else:
                        L[ii, jj] = h / L[jj, jj]
            for ii in range(k):
                acc = -g[fidx[ii]]
                for m_ in range(ii):
                    acc -= L[ii, m_] * y[m_]
                y[ii] = acc / L[ii, ii]
            for ii in range(k - 1, -1, -1):
                acc = y[ii]
                for m_ in range(ii + 1, k):
                    acc -= L[m_, ii] * y[m_]
                y[ii] = acc / L[ii, ii]
            # Ratio test against the box, then the exact line search through the kink.
            t_ratio = np.inf
            bs = -1
            G0 = 0.0
            op = 0.0
            for j in range(n):
                p[j] = 0.0
            for ii in range(k):
                j = fidx[ii]
                pj = y[ii]
                p[j] = pj
                G0 += g[j] * pj
                op += o[j] * pj
                if pj < 0.0:
                    tr = w[j] / -pj
                elif pj > 0.0:
                    tr = (1.0 - w[j]) / pj
                else:
                    tr = np.inf
                if tr < t_ratio:
                    t_ratio = tr
                    bs = j
            Cq = 0.0
            for ii in range(k):
                i = fidx[ii]
                acc = sh * p[i]
                for jj in range(k):
                    acc += P[i, fidx[jj]] * p[fidx[jj]]
                Cq += p[i] * acc
            neg0 = s < 0.0 or (s == 0.0 and op < 0.0)
            a0 = asym if neg0 else 1.0
            a1 = 1.0 if neg0 else asym
            curv0 = max(Cq + wo2 * a0 * op * op, 1e-300)
            t0 = -G0 / curv0 if G0 < 0.0 else 0.0
            tb = np.inf
            if (s < 0.0 and op > 0.0) or (s > 0.0 and op < 0.0):
                tb = -s / op
            if t0 > tb:
                curv1 = max(Cq + wo2 * a1 * op * op, 1e-300)
                tstar = tb - (G0 + tb * curv0) / curv1
            else:
                tstar = t0
            blocked = t_ratio <= tstar
            t = t_ratio if blocked else tstar
            if t < 0.0:
                t = 0.0
            for ii in range(k):
                j = fidx[ii]
                v = w[j] + t * p[j]
                w[j] = 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)
            if blocked and bs >= 0:  # the first weight to hit a bound leaves the free set
                w[bs] = 0.0 if p[bs] < 0.0 else 1.0
                free[bs] = False
        for j in range(n):
            w_out[f, j] = w[j]
        conv_out[f] = conv
    return its_total


_KERNEL: dict[str, Any] = {}


def _select_kernel(choice: str):
    """The compiled kernel for ``SolverConfig.kernel``, or None for the numpy path."""
    if choice == "numpy":
        return None
    fn = _compiled_kernel()
    if fn is None and choice == "numba":
        from anytalk_rt.errors import MissingDependency

        raise MissingDependency(f"solver kernel 'numba' is unavailable: {_KERNEL.get('error')}; "
                                "pip install numba (or use kernel='auto' / 'numpy')")
    return fn


def _call_kernel(kern, m: _Model, q, d, shift, w0, chain: bool, cfg: SolverConfig):
    """Run the compiled kernel; returns (w (R,n), converged (R,), iterations)."""
    R = len(q)
    w = np.zeros((R, m.n))
    conv = np.zeros(R, dtype=np.bool_)
    f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731 - one compiled signature
    its = kern(m.Pc, m.oc, float(m.c), float(m.wo), float(m.asym), float(m.ridge), f64(q), f64(d),
               f64(shift), f64(w0), bool(chain), float(cfg.tol), int(cfg.max_iter), w, conv)
    return w, conv, int(its)


def _solve_fast_kernel(kern, m: _Model, q, d, cfg: SolverConfig):
    """The fast method with the compiled kernel: frames in order, each from its
    predecessor's minimiser; with ``smooth > 0`` red-black sweeps from the last sweep."""
    F = len(q)
    w, conv, its = _call_kernel(kern, m, q, d, np.zeros(F), np.zeros((F, m.n)), True, cfg)
    if m.lam <= 0 or F < 2:
        return w, float(conv.mean()) if F else 1.0, its
    k = np.full(F, 2.0)
    k[0] = k[-1] = 1.0
    for _sweep in range(1000):
        for parity in (0, 1):
            rows = np.arange(parity, F, 2)
            nb = _neighbours(w)[rows]
            sub, _, it = _call_kernel(kern, m, q[rows] + 2 * m.lam * nb, d[rows],
                                      2 * m.lam * k[rows], w[rows], False, cfg)
            w[rows] = sub
            its += it
        if _projected_gradient(w, _full_gradient(m, w, q, d)).max() <= cfg.tol * 10:
            break
    pg = _projected_gradient(w, _full_gradient(m, w, q, d))
    return w, float((pg <= cfg.tol * 10).mean()), its


def kernel_name(config: SolverConfig | None = None) -> str:
    """``"numba"`` or ``"numpy"``: which implementation the fast method uses."""
    cfg = config or SolverConfig()
    return "numpy" if _select_kernel(cfg.kernel) is None else "numba"


def prepare_kernel(config: SolverConfig | None = None) -> dict[str, Any]:
    """Load (or, the first time on a machine, compile and cache) the compiled kernel now,
    so that a timed solve does not pay for it. Only the first call in a process costs.

    Returns ``{"kernel": "numba"|"numpy", "seconds": s, "compiled": bool}`` where
    ``compiled`` is True when numba had to compile (no usable on-disk cache).
    """
    cfg = config or SolverConfig()
    t0 = time.perf_counter()
    kern = _select_kernel(cfg.kernel)
    if kern is None:
        return {"kernel": "numpy", "seconds": time.perf_counter() - t0, "compiled": False}
    misses = sum(kern.stats.cache_misses.values()) if hasattr(kern, "stats") else 0
    return {"kernel": "numba", "seconds": time.perf_counter() - t0, "compiled": bool(misses)}


def _compiled_kernel():
    """The numba-compiled :func:`_frames_kernel`, or None when numba is not importable
    or cannot build it (the reason is kept in ``_KERNEL["error"]``).

    Compiled once per machine (``cache=True``); the first call in a process loads it.
    """
    if "fn" not in _KERNEL:
        fn, error = None, "numba is not installed"
        try:
            import numba
        except Exception:  # ImportError, or a numba broken by its own dependencies
            numba = None
        if numba is not None:
            try:
                fn = numba.njit(cache=True, nogil=True)(_frames_kernel)
                _run_tiny(fn)  # compile (or load from the cache) now, not mid-solve
                error = ""
            except Exception as exc:  # no writable cache, numba/numpy mismatch...
                import warnings

                fn, error = None, f"numba could not build the solver kernel ({exc})"
                warnings.warn(f"{error}; using the numpy solver", RuntimeWarning, stacklevel=2)
        _KERNEL["fn"], _KERNEL["error"] = fn, error
    return _KERNEL["fn"]


def _run_tiny(kern) -> None:
    """Call the kernel on a one-weight problem, with the argument types solves use."""
    z1, z2 = np.zeros(1), np.zeros((1, 1))
    kern(z2, z1, 0.0, 0.0, 1.0, 0.0, z2, z1, z1, z2, True, 1e-7, 1, np.zeros((1, 1)),
         np.zeros(1, dtype=np.bool_))


# ---------------------------------------------------------------------- Adam
def _solve_adam(m: _Model, r, d, cfg: SolverConfig):
    """The paper's reference: Adam from zero, projected onto [0,1] after each step."""
    q = 2 * m.kt * r @ m.A.T
    w = np.zeros((len(r), m.n))
    mom = np.zeros_like(w)
    vel = np.zeros_like(w)
    b1, b2, eps = 0.9, 0.999, 1e-8
    for t in range(1, cfg.adam_iters + 1):
        # Like torch.abs, the L1 subgradient at exactly 0 is 0.
        g = _full_gradient(m, w, q, d) - m.c + m.c * np.sign(w)
        mom = b1 * mom + (1 - b1) * g
        vel = b2 * vel + (1 - b2) * g * g
        mh = mom / (1 - b1 ** t)
        vh = vel / (1 - b2 ** t)
        w = np.clip(w - cfg.adam_lr * mh / (np.sqrt(vh) + eps), 0.0, 1.0)
    g = _full_gradient(m, w, q, d)
    conv = float((_projected_gradient(w, g) <= cfg.tol).mean()) if len(w) else 1.0
    return w, conv, cfg.adam_iters


# ---------------------------------------------------------------------- public API
def solve(rl, target_talk_px: np.ndarray, config: SolverConfig | None = None,
          mask: np.ndarray | None = None) -> SolveResult:
    """Solve blendshape weights for (F, 14, 2) target talk landmarks in ``rl``'s pixels.

    ``rl`` is a :class:`anytalk_rt.landmarks.RigLandmarks`; ``mask`` (N,) bool overrides
    ``config.shapes`` / the rig's speech mask. Masked-out shapes are fixed at 0.
    """
    cfg = config or SolverConfig()
    cfg.validate()
    target = _check_target(target_talk_px)
    msk = _resolve_mask(rl, cfg, mask)
    m = _model_for(rl, cfg, msk)
    r, d = m.targets(target)
    F = len(target)
    if m.n == 0 or F == 0:
        w = np.zeros((F, m.n))
        conv, its = 1.0, 0
    elif cfg.method == "adam":
        w, conv, its = _solve_adam(m, r, d, cfg)
    else:
        w, conv, its = _solve_fast(m, r, d, cfg)
    obj = _objective(m, w, r, d)
    full = np.zeros((F, m.n_all), dtype=np.float32)
    full[:, m.idx] = w
    from anytalk_rt.filters import gaussian_filter_time

    smoothed = gaussian_filter_time(full, cfg.sigma) if cfg.sigma > 0 else full.copy()
    return SolveResult(weights=smoothed.astype(np.float32), objective=obj, iterations=int(its),
                       converged=conv, raw_weights=full, config=cfg.to_dict())


def solve_features(rl, feat: np.ndarray, config: SolverConfig | None = None,
                   mask: np.ndarray | None = None) -> SolveResult:
    """Solve from (F, 14, 2) talk-landmark features (see :mod:`anytalk_rt.landmarks`)."""
    f = np.asarray(feat, dtype=np.float64)
    if f.ndim != 3 or f.shape[1:] != (N_TALK, 2):
        raise AnyTalkError(f"features must be (frames, {N_TALK}, 2), got {f.shape}")
    return solve(rl, rl.features_to_px(f), config, mask)


def objective(rl, target_talk_px: np.ndarray, weights: np.ndarray,
              config: SolverConfig | None = None, mask: np.ndarray | None = None) -> np.ndarray:
    """(F,) objective of (F, N) ``weights`` for the targets (masked shapes are ignored)."""
    cfg = config or SolverConfig()
    cfg.validate()
    target = _check_target(target_talk_px)
    msk = _resolve_mask(rl, cfg, mask)
    m = _model_for(rl, cfg, msk)
    r, d = m.targets(target)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (len(target), m.n_all):
        raise AnyTalkError(f"weights must be ({len(target)}, {m.n_all}), got {w.shape}")
    return _objective(m, w[:, m.idx], r, d)


def kkt_residual(rl, target_talk_px: np.ndarray, weights: np.ndarray,
                 config: SolverConfig | None = None, mask: np.ndarray | None = None) -> np.ndarray:
    """(F,) largest projected-gradient entry of ``weights`` (0 at an exact minimiser)."""
    cfg = config or SolverConfig()
    target = _check_target(target_talk_px)
    msk = _resolve_mask(rl, cfg, mask)
    m = _model_for(rl, cfg, msk)
    r, d = m.targets(target)
    w = np.asarray(weights, dtype=np.float64)[:, m.idx]
    q = 2 * m.kt * r @ m.A.T
    return _projected_gradient(w, _full_gradient(m, w, q, d))
