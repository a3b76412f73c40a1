"""The solver's ``fast`` method in vectorised numpy: an exact primal active-set method
over batches of frames (see :mod:`anytalk_rt.solver`)."""
from __future__ import annotations

import numpy as np

from anytalk_rt.solver_config import SolverConfig
from anytalk_rt.solver_model import SolverModel, clip_gradient, neighbour_sum, projected_gradient


# ---------------------------------------------------------------------- fast method
# A primal active-set method vectorised over frames. Each frame keeps its free weights in
# up to ``kmax`` slots together with the inverse K of the Hessian block of those weights;
# adding or dropping a weight and switching the opening curvature are rank-one updates of
# K, so one iteration costs O(kmax^2) per frame and no per-frame Python work. All arrays
# carry one padding column (index n, always 0) that empty slots point at.


class _Batch:
    """Active-set state of a batch of frames (all arrays padded to n+1 columns)."""

    def __init__(self, m: SolverModel, q: np.ndarray, d: np.ndarray, shift: np.ndarray, kmax: int):
        R = len(q)
        self.q = np.zeros((R, m.n + 1))
        self.q[:, :m.n] = q
        self.d = d
        self.shift = shift
        self.w = np.zeros((R, m.n + 1))
        self.slot = np.full((R, kmax), m.n, dtype=np.intp)
        self.K = np.zeros((R, kmax, kmax))


def _refresh(m: SolverModel, slot, shift, ahi) -> np.ndarray:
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


def _add_weights(m: SolverModel, K, si, j, adding, a, sh) -> None:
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


def _drop_slots(m: SolverModel, K, si, bs, dropping) -> None:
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


def _iterate(m: SolverModel, b: _Batch, rows: np.ndarray, tol: float, max_iter: int):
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


def _switch_curvature(m: SolverModel, K, si, old_hi, new_hi) -> None:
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

    def __init__(self, m: SolverModel, F: int, kmax: int):
        self.w = np.zeros((F, m.n + 1))
        self.slot = np.full((F, kmax), m.n, dtype=np.intp)
        self.K = np.zeros((F, kmax, kmax))
        self.ahi = np.zeros(F, dtype=bool)
        self.ok = np.zeros(F, dtype=bool)  # holds a valid state (not overflowed)
        self.conv = np.zeros(F, dtype=bool)


def _run(m: SolverModel, st: _States, frames, src, q, d, shift, tol, max_iter) -> int:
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


def _solve_independent(m: SolverModel, q, d, shift, tol, max_iter, stride=8, warm_iter=5):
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


def _solve_batch(m: SolverModel, q, d, shift, tol, max_iter):
    """Independent frames from zero, no warm starts (used per half-sweep of the
    temporal coupling). Returns (w (R,n), converged (R,), iterations)."""
    R = len(q)
    st = _States(m, R, m.n)
    ar = np.arange(R)
    its = _run(m, st, ar, np.full(R, -1), q, d, shift, tol, max_iter)
    return st.w[:, :m.n], st.conv, its


def solve_fast_numpy(m: SolverModel, q: np.ndarray, d: np.ndarray, cfg: SolverConfig):
    """The fast method in numpy for linear terms ``q`` (F, n) and opening offsets ``d`` (F,);
    returns (w (F, n), fraction converged, iterations)."""
    F = len(q)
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
            nb = neighbour_sum(w)[rows]
            sub, _, it = _solve_batch(m, q[rows] + 2 * m.lam * nb, d[rows],
                                      2 * m.lam * k[rows], cfg.tol, cfg.max_iter)
            w[rows] = sub
            its += it
        if projected_gradient(w, clip_gradient(m, w, q, d)).max() <= cfg.tol * 10:
            break
    pg = projected_gradient(w, clip_gradient(m, w, q, d))
    return w, float((pg <= cfg.tol * 10).mean()), its
