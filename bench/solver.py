"""``anytalk-rt bench solver``: synthetic round trip through homography + solver.

Each clip: random sparse, temporally smooth speech-shape weights -> the rig's 68
projected landmarks -> a random small homography applied to all 68 points (head
motion) -> Gaussian pixel noise. Recovery: homography from the expression-invariant
landmarks back to the neutral view, talk landmarks warped back, then both solver
methods (fast and the paper's Adam) on the same targets, in one run.

Timing uses CPU time of this process (``time.process_time``), so with one BLAS thread
it is the one-core rate; BLAS is limited to one thread while timing when
``threadpoolctl`` is installed. Each clip is one ``solve`` call, timed whole (target
checks, model look-up, solve, objective, Gaussian filter). The fast method's compiled
kernel (numba, when installed) is loaded -- or compiled and cached, the first time on a
machine -- before timing; that one-off cost is reported apart as ``kernel_load_s``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from anytalk_rt.landmarks import INNER_LIP, N_TALK, TALK_LANDMARKS, RigLandmarks

#: Inner-lip centre landmarks used for the lip gap (upper 62, lower 66).
_GAP_PAIR = (INNER_LIP[2], INNER_LIP[6])


def synthetic_weights(n_frames: int, mask: np.ndarray, rng: np.random.Generator,
                      p_active: float = 0.35, sigma_frames: float = 6.0,
                      max_weight: float = 0.7) -> np.ndarray:
    """(F, N) random sparse, temporally smooth weights on the shapes in ``mask``.

    Each masked shape is used in the clip with probability ``p_active``; a used shape
    follows smoothed Gaussian noise, shifted and rectified so it rests at 0 part of the
    time, scaled to at most ``max_weight``. At least one shape is always used.
    """
    from scipy.ndimage import gaussian_filter1d

    cand = np.flatnonzero(mask)
    w = np.zeros((n_frames, len(mask)))
    use = cand[rng.random(len(cand)) < p_active]
    if not len(use) and len(cand):
        use = cand[rng.integers(len(cand), size=1)]
    for i in use:
        z = gaussian_filter1d(rng.normal(size=n_frames), sigma_frames, mode="nearest")
        z /= z.std() + 1e-12
        w[:, i] = np.clip(rng.uniform(0.3, 1.0) * max_weight * (z - rng.uniform(0.0, 0.8)) / 2.0,
                          0.0, max_weight)
    return w


def random_homography(rng: np.random.Generator, size: float = 512.0, strength: float = 1.0) -> np.ndarray:
    """A small random head-motion homography about the image centre: rotation ~2 deg,
    scale ~3 %, shift ~6 px, a little perspective (all times ``strength``)."""
    c = size / 2
    ang = np.radians(rng.normal() * 2.0 * strength)
    sc = 1 + rng.normal() * 0.03 * strength
    A = sc * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    A = A + rng.normal(size=(2, 2)) * 0.01 * strength  # a little shear
    t = rng.normal(size=2) * 6.0 * strength
    persp = rng.normal(size=2) * 2e-5 * strength
    T = np.array([[1, 0, -c], [0, 1, -c], [0, 0, 1.0]])
    M = np.eye(3)
    M[:2, :2] = A
    M[:2, 2] = t
    M[2, :2] = persp
    return np.linalg.inv(T) @ M @ T


@dataclass
class Clip:
    """One synthetic clip: truth, what the 'video' shows, and the head motion."""

    weights: np.ndarray  # (F, N) true weights
    clean: np.ndarray  # (F, 68, 2) true landmarks in the neutral view
    observed: np.ndarray  # (F, 68, 2) landmarks after head motion and noise
    H_true: np.ndarray  # (3, 3) neutral view -> frame


def make_clip(rl: RigLandmarks, n_frames: int, rng: np.random.Generator, noise_px: float,
              mask: np.ndarray, motion: float = 1.0) -> Clip:
    """Synthesise one clip (see the module docstring)."""
    from anytalk_rt.homography import warp_points

    # Truth only on shapes that move a talk landmark (others cannot be seen at all).
    moves = np.abs(rl.basis[:, list(TALK_LANDMARKS)]).reshape(len(mask), -1).max(axis=1) > 0
    w = synthetic_weights(n_frames, mask & moves, rng)
    clean = rl.landmarks_px(w)
    H = random_homography(rng, float(max(rl.camera.width, rl.camera.height)), motion)
    obs = warp_points(H, clean) + rng.normal(size=clean.shape) * noise_px
    return Clip(weights=w, clean=clean, observed=obs, H_true=H)


def _inner_gap_px(rl: RigLandmarks, w: np.ndarray) -> np.ndarray:
    p = rl.landmarks_px(w)
    return p[:, _GAP_PAIR[1], 1] - p[:, _GAP_PAIR[0], 1]


def identifiability(rl: RigLandmarks, mask: np.ndarray, corr_threshold: float = 0.95,
                    min_px: float = 1.0) -> dict[str, Any]:
    """Which solved shapes 2D talk landmarks cannot tell apart.

    Reports shape pairs whose talk-landmark basis columns correlate above
    ``corr_threshold`` (cosine similarity of the 28-vectors), shapes that move no talk
    landmark more than ``min_px`` at weight 1, and the condition number of the basis.
    """
    names = rl.rig.names
    idx = np.flatnonzero(mask)
    B = rl.basis[idx][:, list(TALK_LANDMARKS)].reshape(len(idx), 2 * N_TALK)
    norm = np.linalg.norm(B, axis=1)
    weak = [names[i] for i, b in zip(idx, B) if np.abs(b).max() < min_px]
    ok = norm > 0
    Bn = B[ok] / norm[ok, None]
    C = Bn @ Bn.T
    ids = idx[ok]
    pairs = []
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            if abs(C[a, b]) >= corr_threshold:
                pairs.append([names[ids[a]], names[ids[b]], round(float(C[a, b]), 3)])
    pairs.sort(key=lambda p: -abs(p[2]))
    sv = np.linalg.svd(B[ok], compute_uv=False) if ok.any() else np.array([1.0])
    return {"similar_pairs": pairs, "weak_shapes": weak,
            "basis_condition": float(sv[0] / max(sv[-1], 1e-300))}


def _cpu_one_thread():
    try:
        from threadpoolctl import threadpool_limits

        return threadpool_limits(limits=1)
    except ImportError:  # pragma: no cover - optional
        import contextlib

        return contextlib.nullcontext()


def run_bench(rig, clips: int = 8, frames: int = 1000, noise_px: float = 0.5, seed: int = 0,
              motion: float = 1.0, config=None) -> dict[str, Any]:
    """Run the round trip on ``rig`` and return the JSON-ready results."""
    from anytalk_rt import solver
    from anytalk_rt.solver_config import SolverConfig
    from anytalk_rt.solver_kernel import prepare_kernel
    from anytalk_rt.solver_model import clear_cache
    from anytalk_rt.homography import estimate_homographies, stable_landmarks, warp_points

    cfg = config or SolverConfig()
    rl = RigLandmarks(rig)
    mask = rig.speech_mask()
    ids = stable_landmarks(rl)
    rng = np.random.default_rng(seed)
    talk = list(TALK_LANDMARKS)
    cfg_fast = SolverConfig.from_dict({**cfg.to_dict(), "method": "fast"})
    cfg_adam = SolverConfig.from_dict({**cfg.to_dict(), "method": "adam"})
    clear_cache()
    kernel = prepare_kernel(cfg_fast)  # one-off load/compile, not timed
    t_fast = t_adam = t_h = 0.0
    ratios, frame_ratio_max, maes, maes_raw, maes_adam = [], [], [], [], []
    rmse_obs, rmse_true, rmse_true_adam, gap_err, n_interp, h_err = [], [], [], [], 0, []
    conv_fast, per_shape_err = [], []
    n_total = 0
    with _cpu_one_thread():
        for _ in range(clips):
            clip = make_clip(rl, frames, rng, noise_px, mask, motion)
            t0 = time.process_time()
            hr = estimate_homographies(clip.observed, rl.base, ids)
            target = warp_points(hr.H, clip.observed[:, talk])
            t_h += time.process_time() - t0
            n_interp += hr.n_interpolated
            h_err.append(float(np.sqrt(((warp_points(hr.H, warp_points(clip.H_true, clip.clean))
                                         - clip.clean) ** 2).sum(-1).mean())))
            t0 = time.process_time()
            rf = solver.solve(rl, target, cfg_fast)
            t_fast += time.process_time() - t0
            t0 = time.process_time()
            ra = solver.solve(rl, target, cfg_adam)
            t_adam += time.process_time() - t0
            n_total += frames
            ratios.append(float(rf.objective.sum() / ra.objective.sum()))
            frame_ratio_max.append(float(np.max(rf.objective / ra.objective)))
            conv_fast.append(rf.converged)
            err = np.abs(rf.weights - clip.weights)[:, mask]
            maes.append(float(err.mean()))
            per_shape_err.append(err.mean(axis=0))
            maes_raw.append(float(np.abs(rf.raw_weights - clip.weights)[:, mask].mean()))
            maes_adam.append(float(np.abs(ra.weights - clip.weights)[:, mask].mean()))
            model = rl.talk_px(rf.weights)
            rmse_obs.append(float(np.sqrt(((model - target) ** 2).mean())))
            rmse_true.append(float(np.sqrt(((model - clip.clean[:, talk]) ** 2).mean())))
            rmse_true_adam.append(float(np.sqrt(((rl.talk_px(ra.weights) - clip.clean[:, talk]) ** 2).mean())))
            gap_err.append(float(np.abs(_inner_gap_px(rl, rf.weights) - _inner_gap_px(rl, clip.weights)).mean()))
    names = [rig.names[i] for i in np.flatnonzero(mask)]
    shape_err = np.mean(per_shape_err, axis=0)
    worst = sorted(zip(names, shape_err), key=lambda x: -x[1])[:6]
    gap_open = float(np.abs(_inner_gap_px(rl, np.eye(rig.n_shapes)[[rig.index("jawOpen")]]))[0]) \
        if "jawOpen" in rig.arkit_coverage() else float("nan")
    ident = identifiability(rl, mask)
    return {
        "rig": rig.rig_id, "clips": clips, "frames": frames, "noise_px": noise_px, "seed": seed,
        "n_shapes_solved": int(mask.sum()), "homography_landmarks": len(ids),
        "frames_per_s_fast": n_total / max(t_fast, 1e-9),
        "frames_per_s_adam": n_total / max(t_adam, 1e-9),
        "frames_per_s_homography": n_total / max(t_h, 1e-9),
        "objective_ratio": float(np.median(ratios)),
        "objective_ratio_max_clip": float(np.max(ratios)),
        "objective_ratio_max_frame": float(np.max(frame_ratio_max)),
        "fast_converged": float(np.mean(conv_fast)),
        "weight_mae": float(np.mean(maes)),
        "weight_mae_raw": float(np.mean(maes_raw)),
        "weight_mae_adam": float(np.mean(maes_adam)),
        "landmark_rmse_px": float(np.mean(rmse_obs)),
        "landmark_rmse_true_px": float(np.mean(rmse_true)),
        "landmark_rmse_true_px_adam": float(np.mean(rmse_true_adam)),
        "lip_gap_err_px": float(np.mean(gap_err)),
        "lip_gap_err_rel_jaw": float(np.mean(gap_err) / gap_open) if gap_open == gap_open and gap_open else None,
        "homography_err_px": float(np.mean(h_err)),
        "homography_interpolated": int(n_interp),
        "worst_shapes_mae": [[n, round(float(e), 4)] for n, e in worst],
        "identifiability": ident,
        "fast_kernel": kernel["kernel"],
        "kernel_load_s": kernel["seconds"],
        "kernel_compiled": kernel["compiled"],
        "solver_config": cfg.to_dict(),
        "timer": "process_time",
    }


TABLE_ROWS = [
    ("frames_per_s_fast", "fast solver, frames/s (one core)", "{:,.0f}", ">= 50,000"),
    ("frames_per_s_adam", "Adam (paper), frames/s", "{:,.0f}", ""),
    ("objective_ratio", "objective fast/Adam (median clip)", "{:.4f}", "<= 1.0"),
    ("objective_ratio_max_frame", "objective fast/Adam (worst frame)", "{:.4f}", "<= 1.0"),
    ("fast_converged", "fast: frames passing KKT test", "{:.3f}", ""),
    ("weight_mae", "weight MAE, speech shapes", "{:.4f}", "<= 0.05"),
    ("weight_mae_adam", "weight MAE, Adam", "{:.4f}", ""),
    ("landmark_rmse_px", "talk landmark RMSE vs targets, px", "{:.3f}", "~ noise_px"),
    ("landmark_rmse_true_px", "talk landmark RMSE vs truth, px", "{:.3f}", ""),
    ("noise_px", "injected noise (per coordinate), px", "{:.3f}", ""),
    ("lip_gap_err_px", "inner lip gap error, px", "{:.3f}", ""),
    ("homography_err_px", "homography residual, px", "{:.3f}", ""),
    ("homography_interpolated", "homography frames interpolated", "{:d}", ""),
]


def format_table(res: dict[str, Any]) -> str:
    """A plain-text table of the main results."""
    lines = [f"solver bench: rig {res['rig']}, {res['clips']} clips x {res['frames']} frames, "
             f"{res['n_shapes_solved']} shapes solved, seed {res['seed']}", ""]
    w = max(len(r[1]) for r in TABLE_ROWS)
    lines.append(f"{'metric':<{w}}  {'value':>12}  target")
    for key, label, fmt, target in TABLE_ROWS:
        lines.append(f"{label:<{w}}  {fmt.format(res[key]):>12}  {target}")
    ident = res["identifiability"]
    lines.append("")
    lines.append("worst-recovered shapes (MAE): " + ", ".join(f"{n} {e:.3f}" for n, e in res["worst_shapes_mae"]))
    if ident["similar_pairs"]:
        lines.append("look alike in 2D (cosine >= 0.95): " + ", ".join(
            f"{a}~{b} ({c:+.2f})" for a, b, c in ident["similar_pairs"][:8]))
    if ident["weak_shapes"]:
        lines.append("move talk landmarks < 1 px: " + ", ".join(ident["weak_shapes"]))
    lines.append(f"talk-landmark basis condition number: {ident['basis_condition']:.3g}")
    lines.append(f"fast kernel: {res['fast_kernel']} (load {res['kernel_load_s']:.2f} s, "
                 f"{'compiled now' if res['kernel_compiled'] else 'from cache'}, not in frames/s)"
                 if res["fast_kernel"] == "numba" else "fast kernel: numpy (numba not installed)")
    return "\n".join(lines)
