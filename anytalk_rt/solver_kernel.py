"""The solver's ``fast`` method as a compiled kernel (numba, optional, imported lazily):
frames solved one after another, each from its predecessor's minimiser (see
:mod:`anytalk_rt.solver`)."""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from anytalk_rt.solver_config import SolverConfig
from anytalk_rt.solver_model import SolverModel, clip_gradient, neighbour_sum, projected_gradient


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


def select_kernel(choice: str):
    """The compiled kernel for ``SolverConfig.kernel``, or None for the numpy path."""
    if choice == "numpy":
        return None
    fn = _compiled_kernel()
    if fn is None and choice == "numba":
        from anytalk_rt.errors import MissingDependency

        raise MissingDependency(f"solver kernel 'numba' is unavailable: {_KERNEL.get('error')}; "
                                "pip install numba (or use kernel='auto' / 'numpy')")
    return fn


def _call_kernel(kern, m: SolverModel, q, d, shift, w0, chain: bool, cfg: SolverConfig):
    """Run the compiled kernel; returns (w (R,n), converged (R,), iterations)."""
    R = len(q)
    w = np.zeros((R, m.n))
    conv = np.zeros(R, dtype=np.bool_)
    f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731 - one compiled signature
    its = kern(m.Pc, m.oc, float(m.c), float(m.wo), float(m.asym), float(m.ridge), f64(q), f64(d),
               f64(shift), f64(w0), bool(chain), float(cfg.tol), int(cfg.max_iter), w, conv)
    return w, conv, int(its)


def solve_fast_kernel(kern, m: SolverModel, q, d, cfg: SolverConfig):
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
            nb = neighbour_sum(w)[rows]
            sub, _, it = _call_kernel(kern, m, q[rows] + 2 * m.lam * nb, d[rows],
                                      2 * m.lam * k[rows], w[rows], False, cfg)
            w[rows] = sub
            its += it
        if projected_gradient(w, clip_gradient(m, w, q, d)).max() <= cfg.tol * 10:
            break
    pg = projected_gradient(w, clip_gradient(m, w, q, d))
    return w, float((pg <= cfg.tol * 10).mean()), its


def kernel_name(config: SolverConfig | None = None) -> str:
    """``"numba"`` or ``"numpy"``: which implementation the fast method uses."""
    cfg = config or SolverConfig()
    return "numpy" if select_kernel(cfg.kernel) is None else "numba"


def prepare_kernel(config: SolverConfig | None = None) -> dict[str, Any]:
    """Load (or, the first time on a machine, compile and cache) the compiled kernel now,
    so that a timed solve does not pay for it. Only the first call in a process costs.

    Returns ``{"kernel": "numba"|"numpy", "seconds": s, "compiled": bool}`` where
    ``compiled`` is True when numba had to compile (no usable on-disk cache).
    """
    cfg = config or SolverConfig()
    t0 = time.perf_counter()
    kern = select_kernel(cfg.kernel)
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
