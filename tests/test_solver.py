"""The AnyTalk solver: round trips, optimality, masks, options, filters and blinks."""
from __future__ import annotations

import json

import numpy as np
import pytest

from anytalk_rt import solver, solver_kernel, solver_model
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.filters import blink_ramp, gaussian_filter_time, random_blinks
from anytalk_rt.homography import estimate_homographies, stable_landmarks, warp_points
from anytalk_rt.landmarks import TALK_LANDMARKS, RigLandmarks
from anytalk_rt.solver import kkt_residual, solve, solve_features
from anytalk_rt.solver_config import SolverConfig

pytest.importorskip("cv2")
from anytalk_rt.bench.solver import make_clip, run_bench  # noqa: E402

TALK = list(TALK_LANDMARKS)


def _round_trip(rig, seed: int, clips: int = 2, frames: int = 150, noise_px: float = 0.5):
    """Synthetic clips -> homography -> both solvers; returns per-clip figures."""
    rl = RigLandmarks(rig)
    mask = rig.speech_mask()
    ids = stable_landmarks(rl)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(clips):
        clip = make_clip(rl, frames, rng, noise_px, mask)
        hr = estimate_homographies(clip.observed, rl.base, ids)
        target = warp_points(hr.H, clip.observed[:, TALK])
        cfg = SolverConfig(sigma=0.0)
        rf = solve(rl, target, cfg)
        ra = solve(rl, target, SolverConfig(sigma=0.0, method="adam"))
        out.append(dict(
            fast=rf, adam=ra, target=target, clip=clip, interp=hr.n_interpolated,
            mae=float(np.abs(rf.weights - clip.weights)[:, mask].mean()),
            rmse_obs=float(np.sqrt(((rl.talk_px(rf.weights) - target) ** 2).mean())),
            rmse_true=float(np.sqrt(((rl.talk_px(rf.weights) - clip.clean[:, TALK]) ** 2).mean())),
        ))
    return rl, mask, out


def _check_round_trip(rig, seed, noise_px=0.5):
    rl, mask, res = _round_trip(rig, seed, noise_px=noise_px)
    for r in res:
        # The exact method is never worse than the paper's Adam, on every frame.
        assert np.all(r["fast"].objective <= r["adam"].objective * (1 + 1e-6) + 1e-12)
        assert r["fast"].converged == 1.0
        assert r["interp"] == 0
        assert r["mae"] <= 0.05, r["mae"]
        # The fit explains everything but the noise (and a little head-motion error).
        assert r["rmse_obs"] <= 1.5 * noise_px
        assert r["rmse_true"] <= 2.0 * noise_px
        assert np.all(r["fast"].weights[:, ~mask] == 0)
    return res


def test_round_trip_builtin(builtin_rig):
    _check_round_trip(builtin_rig, seed=1)


def test_round_trip_second_rig(second_rig):
    assert second_rig.n_vertices != 2694  # really a different topology
    _check_round_trip(second_rig, seed=2)


def test_noise_free_recovers_landmarks(builtin_rig):
    rl = RigLandmarks(builtin_rig)
    rng = np.random.default_rng(4)
    clip = make_clip(rl, 60, rng, 0.0, builtin_rig.speech_mask(), motion=0.0)
    res = solve(rl, clip.clean[:, TALK], SolverConfig(sigma=0.0))
    err = np.abs(rl.talk_px(res.weights) - clip.clean[:, TALK]).max()
    assert err < 1.0  # only the L1 shrinkage remains, under a pixel


def _tiny_problem(rig, seed, n_frames=6, n_shapes=6):
    rl = RigLandmarks(rig)
    rng = np.random.default_rng(seed)
    speech = np.flatnonzero(rig.speech_mask())
    pick = rng.choice(speech, size=n_shapes, replace=False)
    mask = np.zeros(rig.n_shapes, dtype=bool)
    mask[pick] = True
    w = np.zeros((n_frames, rig.n_shapes))
    w[:, pick] = rng.uniform(-0.3, 1.2, size=(n_frames, n_shapes))  # some beyond the box
    target = rl.talk_px(w) + rng.normal(size=(n_frames, 14, 2)) * 1.0
    return rl, mask, target


KERNELS = ["numpy", "auto"]  # "auto" is the compiled kernel where numba is installed


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_is_optimal_against_lbfgsb(synth_rig, seed, kernel):
    """KKT check and a brute-force reference (L-BFGS-B per frame) on tiny problems."""
    from scipy.optimize import minimize

    rl, mask, target = _tiny_problem(synth_rig, seed)
    cfg = SolverConfig(sigma=0.0, tol=1e-9, kernel=kernel)
    res = solve(rl, target, cfg, mask=mask)
    assert res.converged == 1.0
    assert kkt_residual(rl, target, res.raw_weights.astype(np.float64), cfg, mask).max() < 1e-3
    idx = np.flatnonzero(mask)
    for f in range(len(target)):
        def fun(x, f=f):
            w = np.zeros((1, synth_rig.n_shapes))
            w[0, idx] = x
            return float(solver.objective(rl, target[f:f + 1], w, cfg, mask)[0])

        best = min((minimize(fun, x0, method="L-BFGS-B", bounds=[(0, 1)] * len(idx),
                             options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 5000}).fun
                    for x0 in (np.zeros(len(idx)), np.full(len(idx), 0.5))))
        assert res.objective[f] <= best + 1e-8 * max(1.0, abs(best))


def _bench_targets(rig, seed, frames):
    rl = RigLandmarks(rig)
    clip = make_clip(rl, frames, np.random.default_rng(seed), 0.5, rig.speech_mask())
    hr = estimate_homographies(clip.observed, rl.base, stable_landmarks(rl))
    return rl, warp_points(hr.H, clip.observed[:, TALK])


@pytest.mark.parametrize("kernel", KERNELS)
def test_kkt_at_default_tolerance(builtin_rig, kernel):
    """Every frame of a bench-like clip meets the KKT test at tol = 1e-7 (float64 minimiser)."""
    rl, target = _bench_targets(builtin_rig, 11, 400)
    cfg = SolverConfig(sigma=0.0, kernel=kernel)
    m = solver_model.model_for(rl, cfg, builtin_rig.speech_mask())
    r, d = m.targets(target)
    w, conv, _ = solver._solve_fast(m, r, d, cfg)
    assert conv == 1.0
    full = np.zeros((len(target), builtin_rig.n_shapes))
    full[:, m.idx] = w
    assert kkt_residual(rl, target, full, cfg).max() <= 1e-7


@pytest.mark.parametrize("smooth", [0.0, 1.0])
def test_compiled_kernel_matches_numpy(builtin_rig, smooth):
    """The numba kernel and the numpy path return the same minimiser."""
    pytest.importorskip("numba")
    assert solver_kernel.kernel_name() == "numba"
    rl, target = _bench_targets(builtin_rig, 12, 300 if smooth == 0 else 80)
    a = solve(rl, target, SolverConfig(sigma=0.0, smooth=smooth, kernel="numpy"))
    b = solve(rl, target, SolverConfig(sigma=0.0, smooth=smooth, kernel="numba"))
    assert a.converged == b.converged == 1.0
    # Coupled frames (smooth > 0) stop at a looser joint KKT test (10 tol).
    np.testing.assert_allclose(b.objective, a.objective, rtol=1e-9 if smooth == 0 else 1e-6)
    np.testing.assert_allclose(b.raw_weights, a.raw_weights, atol=1e-5)


def test_kernel_fallback_without_numba(synth_rig, monkeypatch):
    """Without numba, "auto" uses numpy and "numba" is a clear error."""
    from anytalk_rt.errors import MissingDependency

    monkeypatch.setitem(solver_kernel._KERNEL, "fn", None)  # as if numba did not import
    rl = RigLandmarks(synth_rig)
    target = rl.talk_px(np.zeros((3, synth_rig.n_shapes)))
    assert solver_kernel.kernel_name() == "numpy"
    assert solver_kernel.prepare_kernel()["kernel"] == "numpy"
    assert solve(rl, target).converged == 1.0
    monkeypatch.setitem(solver_kernel._KERNEL, "error", "numba is not installed")
    with pytest.raises(MissingDependency, match="pip install numba"):
        solve(rl, target, SolverConfig(kernel="numba"))
    with pytest.raises(AnyTalkError, match="kernel"):
        solve(rl, target, SolverConfig(kernel="cuda"))


def test_asymmetric_opening_term(synth_rig):
    """Too-closed mouths cost w_asym times more than too-open ones."""
    rl = RigLandmarks(synth_rig)
    j = synth_rig.index("jawOpen")
    w = np.zeros((2, synth_rig.n_shapes))
    w[:, j] = 0.5
    target = rl.talk_px(w)
    cfg = SolverConfig(sigma=0.0, w_talk=0.0, w_reg=0.0)
    lo, hi = w.copy(), w.copy()
    lo[:, j], hi[:, j] = 0.4, 0.6
    f_lo = solver.objective(rl, target, lo, cfg)
    f_hi = solver.objective(rl, target, hi, cfg)
    np.testing.assert_allclose(f_lo / f_hi, 3.0, rtol=1e-9)


def test_mask_respected(synth_rig):
    rl = RigLandmarks(synth_rig)
    rng = np.random.default_rng(5)
    clip = make_clip(rl, 40, rng, 0.5, synth_rig.speech_mask())
    names = ["jawOpen", "mouthClose", "mouthSmileLeft"]
    res = solve(rl, clip.clean[:, TALK], SolverConfig(shapes=names))
    keep = [synth_rig.index(n) for n in names]
    off = np.ones(synth_rig.n_shapes, dtype=bool)
    off[keep] = False
    assert np.all(res.weights[:, off] == 0) and res.weights[:, keep].max() > 0
    # Default mask: speech shapes only; eyes and brows never move.
    res = solve(rl, clip.clean[:, TALK])
    eyes = [synth_rig.index(n) for n in ("eyeBlinkLeft", "browInnerUp")]
    assert np.all(res.weights[:, eyes] == 0)
    with pytest.raises(AnyTalkError):
        solve(rl, clip.clean[:, TALK], mask=np.ones(3, dtype=bool))


@pytest.mark.parametrize("method", ["fast", "adam"])
def test_weights_in_box_and_dtype(synth_rig, method):
    rl = RigLandmarks(synth_rig)
    rng = np.random.default_rng(6)
    target = rl.talk_px(np.zeros((1, synth_rig.n_shapes)))[0] + rng.normal(size=(30, 14, 2)) * 40
    res = solve(rl, target, SolverConfig(method=method))
    assert res.weights.dtype == np.float32 and res.weights.shape == (30, synth_rig.n_shapes)
    assert res.objective.shape == (30,) and res.objective.dtype == np.float64
    assert res.weights.min() >= 0 and res.weights.max() <= 1
    assert res.raw_weights.max() == 1.0  # large targets push some weights to the top


def test_temporal_smoothness(synth_rig):
    rl = RigLandmarks(synth_rig)
    rng = np.random.default_rng(7)
    clip = make_clip(rl, 50, rng, 2.0, synth_rig.speech_mask())
    target = clip.clean[:, TALK] + rng.normal(size=(50, 14, 2)) * 2.0
    cfg = SolverConfig(sigma=0.0, smooth=2.0)
    rf = solve(rl, target, cfg)
    ra = solve(rl, target, SolverConfig(sigma=0.0, smooth=2.0, method="adam"))
    r0 = solve(rl, target, SolverConfig(sigma=0.0))
    assert rf.converged == 1.0
    assert rf.objective.sum() <= ra.objective.sum() * (1 + 1e-6)
    assert kkt_residual(rl, target, rf.raw_weights, cfg).max() < 1e-2  # float32 rounding
    jerk = lambda w: np.abs(np.diff(w, axis=0)).sum()  # noqa: E731
    assert jerk(rf.weights) < 0.8 * jerk(r0.weights)


def test_gaussian_filter_applied(synth_rig):
    rl = RigLandmarks(synth_rig)
    rng = np.random.default_rng(8)
    clip = make_clip(rl, 40, rng, 0.5, synth_rig.speech_mask())
    res = solve(rl, clip.observed[:, TALK], SolverConfig(sigma=2.0))
    np.testing.assert_allclose(res.weights, gaussian_filter_time(res.raw_weights, 2.0), atol=1e-6)
    res0 = solve(rl, clip.observed[:, TALK], SolverConfig(sigma=0.0))
    np.testing.assert_array_equal(res0.weights, res0.raw_weights)


def test_solve_features_matches_pixels(builtin_rig):
    rl = RigLandmarks(builtin_rig)
    rng = np.random.default_rng(9)
    clip = make_clip(rl, 30, rng, 0.0, builtin_rig.speech_mask(), motion=0.0)
    a = solve_features(rl, rl.features(clip.weights))
    b = solve(rl, rl.talk_px(clip.weights))
    np.testing.assert_allclose(a.weights, b.weights, atol=1e-5)
    with pytest.raises(AnyTalkError):
        solve_features(rl, np.zeros((4, 13, 2)))


def test_bad_input(synth_rig):
    rl = RigLandmarks(synth_rig)
    with pytest.raises(AnyTalkError, match="14, 2"):
        solve(rl, np.zeros((3, 68, 2)))
    bad = rl.talk_px(np.zeros((2, synth_rig.n_shapes)))
    bad[1, 3, 0] = np.nan
    with pytest.raises(AnyTalkError, match="NaN"):
        solve(rl, bad)
    with pytest.raises(AnyTalkError, match="method"):
        solve(rl, bad[:1], SolverConfig(method="sgd"))
    with pytest.raises(AnyTalkError):
        solve(rl, bad[:1], SolverConfig(shapes=["noSuchShape"]))
    empty = solve(rl, np.zeros((0, 14, 2)))
    assert empty.weights.shape == (0, synth_rig.n_shapes)


def test_config_round_trip():
    cfg = SolverConfig(method="adam", smooth=0.5, shapes=["jawOpen"], sigma=0.0)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert SolverConfig.from_dict(d) == cfg
    with pytest.raises(AnyTalkError, match="unknown"):
        SolverConfig.from_dict({**d, "lr": 1})
    with pytest.raises(AnyTalkError):
        SolverConfig.from_dict({**d, "w_reg": -1})
    assert SolverConfig().w_talk == 1e5 and SolverConfig().w_open == 8e3
    assert SolverConfig().w_reg == 10 and SolverConfig().w_asym == 3


def test_bench_json(builtin_rig):
    res = run_bench(builtin_rig, clips=1, frames=80, noise_px=0.5, seed=0)
    for k in ("frames_per_s_fast", "frames_per_s_adam", "objective_ratio", "weight_mae",
              "landmark_rmse_px", "noise_px", "lip_gap_err_px"):
        assert k in res
    assert res["objective_ratio"] <= 1.0
    assert res["fast_kernel"] in ("numba", "numpy") and res["kernel_load_s"] >= 0
    json.dumps(res)


def test_bench_cli(capsys):
    from anytalk_rt.cli import main

    assert main(["bench", "solver", "--json", "--clips", "1", "--frames", "40", "--kernel", "numpy"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 40 and res["objective_ratio"] <= 1.0
    assert res["fast_kernel"] == "numpy" and res["solver_config"]["kernel"] == "numpy"
    assert main(["bench", "solver", "--clips", "0"]) == 2
    assert "error:" in capsys.readouterr().err


# ------------------------------------------------------------------ filters and blinks
def test_blink_ramp_shape():
    s, d = 1.0, 0.4
    t = np.array([0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5])
    w = blink_ramp(t, s, d)
    np.testing.assert_allclose(w, [0, 0, 0.25, 0.5, 0.25, 0, 0], atol=1e-12)
    tt = np.linspace(0, 3, 3001)
    ww = blink_ramp(tt, s, d)
    assert ww.max() <= 0.5 + 1e-12 and np.argmax(ww) == np.searchsorted(tt, s + d / 2)
    with pytest.raises(AnyTalkError):
        blink_ramp(t, s, 0.0)


def test_random_blinks():
    b = random_blinks(3000, 100.0, np.random.default_rng(0), rate_hz=0.5)
    b2 = random_blinks(3000, 100.0, np.random.default_rng(0), rate_hz=0.5)
    np.testing.assert_array_equal(b, b2)
    assert b.min() == 0 and b.max() == pytest.approx(1.0, abs=0.05)
    starts = np.flatnonzero((b[1:] > 0) & (b[:-1] == 0))
    assert 5 <= len(starts) <= 25  # ~15 blinks in 30 s at 0.5 Hz
    assert np.diff(starts).min() >= 100  # at least min_gap_s apart


def test_gaussian_filter_time():
    w = np.zeros((50, 3))
    w[25, 1] = 1.0
    out = gaussian_filter_time(w, 2.0)
    assert out[:, 1].sum() == pytest.approx(1.0, rel=1e-6) and out[25, 1] < 0.3
    np.testing.assert_array_equal(gaussian_filter_time(w, 0.0), w)
    assert gaussian_filter_time(np.full((5, 2), 1.5), 1.0).max() == 1.0
    with pytest.raises(AnyTalkError):
        gaussian_filter_time(w, -1.0)
