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

import numpy as np

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.landmarks import N_TALK
from anytalk_rt.solver_active_set import solve_fast_numpy
from anytalk_rt.solver_config import SolveResult, SolverConfig
from anytalk_rt.solver_kernel import select_kernel, solve_fast_kernel
from anytalk_rt.solver_model import (SolverModel, check_target, clip_gradient, model_for,
                                     projected_gradient, reduced_objective, resolve_mask)


def _solve_fast(m: SolverModel, r, d, cfg: SolverConfig):
    """The fast method: the compiled kernel when ``cfg.kernel`` selects it, else numpy."""
    q = 2 * m.kt * r @ m.A.T
    kern = select_kernel(cfg.kernel)
    if kern is not None:
        return solve_fast_kernel(kern, m, q, d, cfg)
    return solve_fast_numpy(m, q, d, cfg)


# ---------------------------------------------------------------------- Adam
def _solve_adam(m: SolverModel, r, d, cfg: SolverConfig):
    """The paper's reference: Adam from zero, projected onto [0,1] after each step."""
    q = 2 * m.kt * r @ m.A.T
    w = np.zeros((len(r), m.n))
    mom = np.zeros_like(w)
    vel = np.zeros_like(w)
    b1, b2, eps = 0.9, 0.999, 1e-8
    for t in range(1, cfg.adam_iters + 1):
        # Like torch.abs, the L1 subgradient at exactly 0 is 0.
        g = clip_gradient(m, w, q, d) - m.c + m.c * np.sign(w)
        mom = b1 * mom + (1 - b1) * g
        vel = b2 * vel + (1 - b2) * g * g
        mh = mom / (1 - b1 ** t)
        vh = vel / (1 - b2 ** t)
        w = np.clip(w - cfg.adam_lr * mh / (np.sqrt(vh) + eps), 0.0, 1.0)
    g = clip_gradient(m, w, q, d)
    conv = float((projected_gradient(w, g) <= cfg.tol).mean()) if len(w) else 1.0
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
    target = check_target(target_talk_px)
    msk = resolve_mask(rl, cfg, mask)
    m = model_for(rl, cfg, msk)
    r, d = m.targets(target)
    F = len(target)
    if m.n == 0 or F == 0:
        w = np.zeros((F, m.n))
        conv, its = 1.0, 0
    elif cfg.method == "adam":
        w, conv, its = _solve_adam(m, r, d, cfg)
    else:
        w, conv, its = _solve_fast(m, r, d, cfg)
    obj = reduced_objective(m, w, r, d)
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
    target = check_target(target_talk_px)
    msk = resolve_mask(rl, cfg, mask)
    m = model_for(rl, cfg, msk)
    r, d = m.targets(target)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (len(target), m.n_all):
        raise AnyTalkError(f"weights must be ({len(target)}, {m.n_all}), got {w.shape}")
    return reduced_objective(m, w[:, m.idx], r, d)


def kkt_residual(rl, target_talk_px: np.ndarray, weights: np.ndarray,
                 config: SolverConfig | None = None, mask: np.ndarray | None = None) -> np.ndarray:
    """(F,) largest projected-gradient entry of ``weights`` (0 at an exact minimiser)."""
    cfg = config or SolverConfig()
    target = check_target(target_talk_px)
    msk = resolve_mask(rl, cfg, mask)
    m = model_for(rl, cfg, msk)
    r, d = m.targets(target)
    w = np.asarray(weights, dtype=np.float64)[:, m.idx]
    q = 2 * m.kt * r @ m.A.T
    return projected_gradient(w, clip_gradient(m, w, q, d))
