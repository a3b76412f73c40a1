"""Retarget a trained student to a new rig on a CPU: re-solve the teacher features, refit Feat2BS.

Audio2Feat predicts character-agnostic talk-landmark features (see
:mod:`anytalk_rt.landmarks`), so a new character needs only a new Feat2BS:

1. **Rig checks.** The rig needs 68 landmark vertices (its own, ``--landmark-vertices``
   or the automatic dlib assignment) and at least one solved shape that opens the lips
   (moves inner-lip landmark 66 away from 62); otherwise :class:`RigError` says why.
2. **Solve.** Every clip's teacher features are solved on the new rig with the core
   solver (:func:`anytalk_rt.solver.solve_features`) over its speech shapes only
   (``rig.speech_mask()``; VRM rigs: the A/I/U/E/O expressions). The solver's unit is
   scaled with the rig's mouth so that the paper's loss weights mean the same on a
   face that fills the frame and on a full-body mesh where the mouth is tiny.
3. **Report.** Shapes the solution never uses, landmark residuals (RMS per talk
   landmark, in mouth widths) and the phonetic checks of the solved weights on the rig.
   A rig whose lips cannot close (bilabial closure below :data:`CLOSURE_FLAG`) or open
   is *flagged* in the report and on the console, never silently mis-fit.
4. **Fit.** A new Feat2BS (same MLP layout as the run's) is fitted on features -> solved
   weights: the teacher's features, plus (``audio_pass``, default) the features the run's
   Audio2Feat predicts from the same clips' audio, paired with the same solved weights.
   Weight loss plus a landmark loss through the rig's linear landmark model, under a time
   budget, with a progress bar.
5. **Export.** The run's Audio2Feat (frozen, unchanged) plus the new Feat2BS is saved as
   a run (``MODEL_DIR/run/checkpoint.pt``) and exported with
   :func:`anytalk_rt.export.onnx_export.export_run` to ``MODEL_DIR/model.onnx`` +
   ``model.json`` (card with the rig's own shape names and ``rig_id``), verified by its
   streaming parity check. ``MODEL_DIR/retarget_report.json`` holds the report.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.errors import ModelError, RigError
from anytalk_rt.landmarks import N_TALK, TALK_LANDMARKS, RigLandmarks
from anytalk_rt.rig import Rig
from anytalk_rt.train_distill.teacher.rig_checks import (check_rig, ensure_landmarks,
                                                       measurement_rig, opening_per_shape, solve_mask)

#: A solved rig whose bilabial closure rate is below this is flagged "lips do not close".
CLOSURE_FLAG = 0.90
#: ... and one whose open-vowel opening rate is below this "mouth does not open".
OPENING_FLAG = 0.90
#: A solved shape whose weight never exceeds this is reported as unused.
UNUSED_BELOW = 0.02


@dataclass
class RetargetConfig:
    """Options of :func:`retarget`."""

    minutes: float = 4.0
    """Wall-clock budget for fitting Feat2BS (solving and export come on top)."""
    max_steps: int = 20000
    """Most optimiser steps of the fit."""
    min_steps: int = 300
    """Fewest optimiser steps, whatever the budget."""
    batch: int = 2048
    """Frames per optimiser step."""
    lr: float = 3e-3
    """Peak learning rate (AdamW, cosine decay)."""
    landmark_weight: float = 4.0
    """Weight of the landmark loss (MSE of the rig's talk + inner-lip landmarks, mouth
    widths) next to the weight MSE."""
    max_frames: int = 600_000
    """Most training frames kept (a seeded random subset of the train split)."""
    seed: int = 0
    """Seed of the frame subset and the initialisation."""
    threads: int = 1
    """torch threads."""
    max_clips: int | None = None
    """Use only the first N clips of the teacher set (quick tests)."""
    seal_weight: float = 16.0
    """Weight of the lip-sealing cue: on P/B/M frames, the squared inner-lip gap above the
    "closed" bound (0.05 of the rig's jaw gap), in mouth widths (0 = off)."""
    open_weight: float = 0.1
    """Weight of the opening cue: where the solved weights open the lips to at least
    ``open_min`` of the rig's jaw gap, the squared under-opening of the fit in jaw-gap
    units (0 = off). MSE alone undershoots vowel peaks on a new rig as it did in
    training. On the retarget check (scripts/retarget_check.py) opening went from 90.8%
    (off) to 92.9% at 0.02 and 95.3% at 0.1, closure staying >= 95%; a weight of 8 in
    mouth-width units pulled every frame open (closure 67%, no silence closed)."""
    open_min: float = 0.3
    """Solved inner-lip gap (jaw-gap units) above which the opening cue applies."""
    still_weight: float = 1.0
    """Weight of the stillness cue (needs the audio pass; 0 = off): on pairs of consecutive
    audio-pass frames where the teacher's mouth rests, the L1 change of the fitted weights
    between them. The jointly trained Feat2BS learned to ignore the small gated features
    Audio2Feat leaves in silence; a per-frame refit does not unless asked."""
    rest_eps: float = 0.004
    """Largest teacher talk-landmark displacement (mouth widths) counted as "at rest"."""
    rest_dilate: int = 3
    """Frames of motion-free margin around a rest frame (as the training's gate target)."""
    audio_pass: bool = True
    """Also fit on the features the run's Audio2Feat predicts from each clip's audio (paired
    with the weights solved from the teacher's features), so Feat2BS learns to read the
    student's own, imperfect features, as the jointly trained one did (it keeps bilabial
    closures closed). False: teacher features only (no audio pass)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of every field."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Any) -> "RetargetConfig":
        """Build from :meth:`to_dict` output; unknown keys are an error."""
        return cls(**check_config_keys(cls, data, "retarget config", ModelError))


@dataclass
class SolvedSet:
    """The teacher set solved on a rig: per clip features, weights and phones."""

    ids: list[str]
    splits: list[str]
    feats: list[np.ndarray]
    weights: list[np.ndarray]
    phones: list[list[tuple[str, float, float]]]
    fps: float
    seconds: float
    teacher_reports: list[dict] = field(default_factory=list)
    pred_feats: list[np.ndarray] = field(default_factory=list)
    """Audio2Feat's features of each clip's audio (empty without the audio pass)."""
    """Phonetic reports of the set's own ``weights_resolved`` on its (built-in) rig."""


@dataclass
class RetargetResult:
    """What :func:`retarget` wrote and measured."""

    out_dir: Path
    onnx_path: Path
    report: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)


def solver_config(rl: RigLandmarks):
    """Paper solver options with the unit scaled to this rig's mouth (see module doc)."""
    from anytalk_rt.builtin import builtin_rig
    from anytalk_rt.solver_config import SolverConfig

    ref = RigLandmarks(builtin_rig())
    ref_mouth = ref.width_px / float(max(ref.camera.width, ref.camera.height))
    # unit_px = pixels per unit such that the mouth spans as many units as facecap's does.
    return SolverConfig(unit_px=rl.width_px / ref_mouth, sigma=0.0)


# ----------------------------------------------------------------------- solving
def _read_clip_arrays(ts, cid: str) -> tuple[np.ndarray, np.ndarray, list[tuple[str, float, float]]]:
    """feat, weights_resolved and phones of one clip without loading its audio."""
    path = ts.dir / ts.entry(cid)["file"]
    from anytalk_rt.train_distill.teacher.store import DatasetError

    try:
        with np.load(path, allow_pickle=False) as z:
            feat = z["feat"].astype(np.float32)
            resolved = z["weights_resolved"].astype(np.float32)
            phones = [(str(a), float(b), float(c))
                      for a, b, c in zip(z["phone_labels"], z["phone_start"], z["phone_end"])]
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise DatasetError(f"{path}: cannot read clip ({exc}); rebuild it") from None
    return feat, resolved, phones


def solve_set(rl: RigLandmarks, ts, mask: np.ndarray, ids: Sequence[str], progress: bool = True
              ) -> SolvedSet:
    """Solve every clip's teacher features on ``rl``'s rig (speech shapes ``mask`` only)."""
    from tqdm import tqdm

    from anytalk_rt.solver import solve_features
    from anytalk_rt.train_distill.teacher.metrics import phonetic_report

    cfg = solver_config(rl)
    t0 = time.perf_counter()
    out = SolvedSet([], [], [], [], [], float(ts.fps), 0.0)
    base = None
    if ts.rig_id == "facecap":  # the teacher's own rates on its rig, to judge the new rig's
        from anytalk_rt.builtin import builtin_rig

        base = builtin_rig()
    for cid in tqdm(list(ids), desc="solve", unit="clip", disable=not progress, leave=False):
        feat, resolved, phones = _read_clip_arrays(ts, cid)
        res = solve_features(rl, feat, cfg, mask=mask)
        if base is not None:
            out.teacher_reports.append(phonetic_report(resolved, ts.shape_names, phones, float(ts.fps), base))
        out.ids.append(cid)
        out.splits.append(str(ts.entry(cid).get("split", "train")))
        out.feats.append(feat)
        out.weights.append(res.raw_weights.astype(np.float32))
        out.phones.append(phones)
    out.seconds = time.perf_counter() - t0
    return out


def solve_report(rig: Rig, rl: RigLandmarks, solved: SolvedSet, mask: np.ndarray) -> dict[str, Any]:
    """Shapes never used, landmark residuals and phonetic checks of the solved weights."""
    from anytalk_rt.train_distill.teacher.metrics import merge_reports, phonetic_report

    W = np.concatenate(solved.weights)
    F = np.concatenate(solved.feats)
    peak = W.max(axis=0) if len(W) else np.zeros(rig.n_shapes)
    fitted = rl.features(W)  # (M,14,2) mouth widths
    res = np.linalg.norm(fitted - F, axis=2)  # (M,14)
    talk_names = [f"lm{k}" for k in TALK_LANDMARKS]
    i51, i57 = TALK_LANDMARKS.index(51), TALK_LANDMARKS.index(57)
    # outer lip gap error (model - target, mouth widths): < 0 = mouth more closed than asked
    gap_err = (F[:, i51, 1] - F[:, i57, 1]) - (fitted[:, i51, 1] - fitted[:, i57, 1])
    mrig = measurement_rig(rig)
    reports = [phonetic_report(w, rig.names, ph, solved.fps, mrig)
               for w, ph in zip(solved.weights, solved.phones)]
    phon = merge_reports(reports)
    bil_err = []
    for w, f, ph in zip(solved.weights, solved.feats, solved.phones):
        for p, s, e in ph:
            if p in ("P", "B", "M"):
                k = min(max(int(round(0.5 * (s + e) * solved.fps)), 0), len(w) - 1)
                g_fit = rl.features(w[k:k + 1])[0]
                bil_err.append(float((g_fit[i51, 1] - g_fit[i57, 1]) - (f[k, i51, 1] - f[k, i57, 1])))
    ref = _teacher_phonetic(solved)
    flags = []
    clo, opn = phon["closure"].get("fraction"), phon["opening"].get("fraction")
    # Flag what the rig cannot do, not what the teacher did not do: compare with the teacher's
    # own rate on its rig where that is known.
    ref_clo = ref.get("closure") if ref else None
    ref_opn = ref.get("opening") if ref else None
    if clo is not None and clo < min(CLOSURE_FLAG, (ref_clo or 1.0) - 0.05):
        flags.append(f"lips do not close: only {100 * clo:.1f}% of P/B/M frames reach a closed inner-lip "
                     f"gap on this rig (need >= {100 * CLOSURE_FLAG:.0f}%); add a mouthClose/lips-together "
                     "shape or check the inner-lip landmark vertices 60-67")
    if opn is not None and opn < min(OPENING_FLAG, (ref_opn or 1.0) - 0.05):
        flags.append(f"mouth opens too little: only {100 * opn:.1f}% of open vowels reach a quarter of "
                     "the jaw's opening on this rig")
    solved_names = [n for n, m in zip(rig.names, mask) if m]
    return {
        "n_clips": len(solved.ids), "n_frames": int(len(W)), "solve_seconds": round(solved.seconds, 2),
        "solved_shapes": solved_names,
        "not_solved_shapes": [n for n, m in zip(rig.names, mask) if not m],
        "unused_shapes": [n for n, m, p in zip(rig.names, mask, peak) if m and p < UNUSED_BELOW],
        "shape_peak": {n: round(float(p), 4) for n, p, m in zip(rig.names, peak, mask) if m},
        "landmark_rms": {n: round(float(np.sqrt(np.mean(res[:, k] ** 2))), 5) for k, n in enumerate(talk_names)},
        "landmark_rms_all": round(float(np.sqrt(np.mean(res ** 2))), 5),
        "landmark_p95": round(float(np.percentile(res, 95)), 5),
        "lip_gap_error_mean": round(float(np.mean(gap_err)), 5),
        "bilabial_lip_gap_residual": round(float(np.mean(bil_err)), 5) if bil_err else None,
        "phonetic": _phon_summary(phon),
        "teacher_phonetic": ref,
        "flags": flags,
    }


def _teacher_phonetic(solved: SolvedSet) -> dict[str, Any] | None:
    """Phonetic checks of the set's own re-solved weights on its rig (built-in sets only)."""
    from anytalk_rt.train_distill.teacher.metrics import merge_reports

    return _phon_summary(merge_reports(solved.teacher_reports)) if solved.teacher_reports else None


def _phon_summary(r: dict) -> dict[str, Any]:
    out = {k: r[k].get("fraction") for k in ("closure", "opening", "silence")}
    out["n"] = {k: r[k]["n"] for k in ("closure", "opening", "silence")}
    out["jerk_lip_gap"] = r["jerk"].get("lip_gap")
    return out


# ----------------------------------------------------------------------- fitting
def _landmark_basis(rl: RigLandmarks) -> np.ndarray:
    """(N, L*2) basis of the talk + inner-lip landmarks in mouth widths (for the fit loss)."""
    ids = list(TALK_LANDMARKS) + list(range(60, 68))
    return (rl.basis[:, ids, :] / rl.width_px).reshape(rl.basis.shape[0], -1)


def fit_feat2bs(source, solved: SolvedSet, rl: RigLandmarks, cfg: RetargetConfig,
                progress: bool = True) -> tuple[Any, dict[str, Any]]:
    """Fit a new Feat2BS MLP (source's layout) on (teacher features -> solved weights).

    ``source`` is the run's :class:`~anytalk_rt.train_distill.student.model.Student`; its
    ``feat_std`` normalises the features exactly as its Audio2Feat head does.
    Returns ``(feat2bs nn.Sequential, fit stats)``.
    """
    import torch
    from torch import nn
    from tqdm import tqdm

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(max(int(cfg.threads), 1))
    rng = np.random.default_rng(cfg.seed)
    std = source.feat_std.detach().cpu().numpy().astype(np.float32).reshape(-1)
    train = [i for i, s in enumerate(solved.splits) if s != "val"] or list(range(len(solved.ids)))
    val = [i for i, s in enumerate(solved.splits) if s == "val"]
    sources = [solved.feats] + ([solved.pred_feats] if solved.pred_feats else [])
    X = np.concatenate([f[i].reshape(len(f[i]), -1) for f in sources for i in train]) / std
    Y = np.concatenate([solved.weights[i] for _f in sources for i in train])
    S = np.concatenate([_bilabial_frames(solved.phones[i], len(solved.weights[i]), solved.fps)
                        for _f in sources for i in train])
    if len(X) > cfg.max_frames:
        keep = np.sort(rng.choice(len(X), cfg.max_frames, replace=False))
        X, Y, S = X[keep], Y[keep], S[keep]
    Xt, Yt = torch.from_numpy(X.astype(np.float32)), torch.from_numpy(Y.astype(np.float32))
    St = torch.from_numpy(S.astype(np.float32))
    still_a, still_b = _rest_pairs(solved, train, cfg)
    Ra, Rb = torch.from_numpy(still_a / std), torch.from_numpy(still_b / std)
    opening = opening_per_shape(rl)
    gap0 = float(rl.inner_lip_gap(np.zeros((1, len(opening))))[0])
    jaw = float(max(opening.max(), 1e-6))
    Ot = torch.from_numpy(opening.astype(np.float32))
    B = torch.from_numpy(_landmark_basis(rl).astype(np.float32))  # (N, L*2)
    n = Y.shape[1]
    hidden = source.cfg.feat2bs_hidden
    net = nn.Sequential(nn.Linear(Xt.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, n))
    with torch.no_grad():
        # Start where the run's Feat2BS reads the features; outputs start at the mean pose.
        net[0].load_state_dict(source.feat2bs[0].state_dict())
        net[2].weight.mul_(0.1)
        mean = Yt.mean(0).clamp(1e-3, 1 - 1e-3)
        net[2].bias.copy_(torch.log(mean / (1 - mean)))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)

    def loss_fn(xb, yb, sb, pair):
        pred = torch.sigmoid(net(xb))
        lw = torch.mean((pred - yb) ** 2)
        ll = torch.mean(((pred - yb) @ B) ** 2)
        gap_p = gap0 + pred @ Ot
        seal = torch.mean(sb * torch.relu(gap_p - 0.05 * jaw) ** 2)
        total = lw + cfg.landmark_weight * ll + cfg.seal_weight * seal
        if cfg.open_weight > 0:
            gap_t = gap0 + yb @ Ot
            m = (gap_t >= cfg.open_min * jaw).to(gap_t.dtype)
            under = torch.relu(gap_t - gap_p) / jaw
            total = total + cfg.open_weight * (m * under ** 2).sum() / m.sum().clamp_min(1.0)
        if pair is not None:
            still = (torch.sigmoid(net(Rb[pair])) - torch.sigmoid(net(Ra[pair]))).abs().sum(-1).mean()
            total = total + cfg.still_weight * still
        return total, lw, ll

    budget = max(cfg.minutes, 0.0) * 60.0
    t0 = time.perf_counter()
    steps, probe = cfg.max_steps, 20
    bar = tqdm(total=steps, desc="fit Feat2BS", unit="step", disable=not progress, leave=False)
    step, last = 0, (0.0, 0.0, 0.0)
    while step < steps:
        lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / max(steps, 1)))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.from_numpy(rng.integers(0, len(Xt), cfg.batch))
        pair = (torch.from_numpy(rng.integers(0, len(Ra), max(cfg.batch // 4, 1)))
                if cfg.still_weight > 0 and len(Ra) else None)
        loss, lw, ll = loss_fn(Xt[idx], Yt[idx], St[idx], pair)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        last = (loss.item(), lw.item(), ll.item())
        if step == probe:  # size the schedule to the budget from the measured step time
            per = (time.perf_counter() - t0) / probe
            steps = int(min(cfg.max_steps, max(cfg.min_steps, budget / max(per, 1e-6))))
            bar.total = steps
            bar.refresh()
        bar.update(1)
        if step % 50 == 0:
            bar.set_postfix(loss=f"{last[0]:.2e}", refresh=False)
    bar.close()
    stats: dict[str, Any] = {"steps": step, "train_frames": int(len(Xt)), "fit_seconds":
                             round(time.perf_counter() - t0, 2), "final_loss": last[0],
                             "final_weight_mse": last[1], "final_landmark_mse": last[2]}
    stats["audio_pass"] = bool(solved.pred_feats)
    with torch.no_grad():  # what the two cues act on, measured on the training frames
        if len(Ra):
            stats["rest_pairs"] = int(len(Ra))
            stats["rest_motion"] = float((torch.sigmoid(net(Rb)) - torch.sigmoid(net(Ra))).abs().sum(-1).mean())
        gap_t = gap0 + Yt @ Ot
        m = gap_t >= cfg.open_min * jaw
        if bool(m.any()):
            gap_p = gap0 + torch.sigmoid(net(Xt[m])) @ Ot
            stats["under_opening_rel"] = float(torch.relu(gap_t[m] - gap_p).mean() / jaw)
    for label, feats in (("", solved.feats), ("audio_", solved.pred_feats)):
        if not val or not feats:
            continue
        Xv = np.concatenate([feats[i].reshape(len(feats[i]), -1) for i in val]) / std
        Yv = np.concatenate([solved.weights[i] for i in val])
        with torch.no_grad():
            pv = torch.sigmoid(net(torch.from_numpy(Xv.astype(np.float32)))).numpy()
        # held-out clips: weights from (teacher | predicted) features vs the solve of the teacher's
        stats[f"val_{label}weight_mse"] = float(np.mean((pv - Yv) ** 2))
        stats[f"val_{label}lip_gap_corr"] = _corr(rl.inner_lip_gap(pv), rl.inner_lip_gap(Yv))
    return net, stats


def _rest_pairs(solved: SolvedSet, clips: Sequence[int], cfg: RetargetConfig) -> tuple[np.ndarray, np.ndarray]:
    """Audio-pass features (flattened) of consecutive frames (t, t+1) where the teacher rests.

    A frame rests when no teacher talk landmark is displaced by more than ``rest_eps`` within
    ``rest_dilate`` frames of it: the training's speech-gate target
    (:func:`train.gate_target`) is 0. Empty arrays without the audio pass.
    """
    from anytalk_rt.train_distill.student.loss_masks import gate_target

    empty = np.zeros((0, N_TALK * 2), np.float32)
    if not solved.pred_feats:
        return empty, empty
    a, b = [], []
    for i in clips:
        f, pred = solved.feats[i], solved.pred_feats[i]
        rest = gate_target(np.asarray(f)[None], cfg.rest_eps, cfg.rest_dilate)[0] < 0.5
        both = np.flatnonzero(rest[:-1] & rest[1:])
        flat = pred.reshape(len(pred), -1)
        a.append(flat[both])
        b.append(flat[both + 1])
    if not a:
        return empty, empty
    return np.concatenate(a).astype(np.float32), np.concatenate(b).astype(np.float32)


def _bilabial_frames(phones, n: int, fps: float) -> np.ndarray:
    """(n,) 1.0 on frames inside the middle half of P/B/M segments (the closure), else 0."""
    out = np.zeros(n, np.float32)
    for p, s, e in phones:
        if p in ("P", "B", "M"):
            q = 0.25 * (e - s)
            out[max(int(np.ceil((s + q) * fps)), 0):max(int(np.floor((e - q) * fps)) + 1, 0)] = 1.0
    return out


def predict_features(source, ts, ids: Sequence[str], progress: bool = True) -> list[np.ndarray]:
    """The run's Audio2Feat features (F,14,2) of each clip's audio, F = the teacher's frames."""
    import torch
    from tqdm import tqdm

    out = []
    with torch.no_grad():
        for cid in tqdm(list(ids), desc="audio", unit="clip", disable=not progress, leave=False):
            clip = ts.clip(cid)
            if clip.sample_rate != source.cfg.sample_rate:
                raise ModelError(f"{ts.dir}: clip {cid} is {clip.sample_rate} Hz but the student takes "
                                 f"{source.cfg.sample_rate} Hz")
            pcm = torch.from_numpy(np.ascontiguousarray(clip.audio, np.float32))[None]
            feat, _ = source(pcm, n_frames=len(clip.feat))
            out.append(feat[0].numpy().astype(np.float32))
    return out


def _corr(a: np.ndarray, b: np.ndarray) -> float | None:
    if np.std(a) < 1e-12 or np.std(b) < 1e-12:
        return None
    return float(np.corrcoef(a, b)[0, 1])


# ----------------------------------------------------------------------- assembling
def retargeted_student(source, feat2bs, rig: Rig):
    """A Student with ``source``'s Audio2Feat and ``feat2bs`` for ``rig``'s shapes."""
    from anytalk_rt.train_distill.student.config import StudentConfig
    from anytalk_rt.train_distill.student.model import Student

    d = source.cfg.to_dict()
    d.update(n_shapes=rig.n_shapes, shape_names=list(rig.names), rig_id=rig.rig_id)
    model = Student(StudentConfig.from_dict(d))
    state = {k: v for k, v in source.state_dict().items() if not k.startswith("feat2bs.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("feat2bs.") for k in missing):
        raise ModelError(f"retarget: run weights do not fit the student layout ({missing[:3]} {unexpected[:3]})")
    model.feat2bs.load_state_dict(feat2bs.state_dict())
    return model.eval()


def load_source_run(run: str | os.PathLike | None):
    """The run's student (checkpoint.pt in a run directory, or the file itself)."""
    from anytalk_rt.train_distill.student.checkpoint import load_checkpoint

    if run is None:
        # The package ships the checkpoint the built-in default model was exported from.
        from importlib import resources

        run = Path(str(resources.files("anytalk_rt") / "models" / "default.checkpoint.pt"))
        if not run.is_file():
            raise ModelError("retarget needs the trained student's checkpoint for Audio2Feat and "
                             "this installation has no built-in one: pass --run RUN (a folder made "
                             "by 'anytalk-rt train --out RUN')")
    p = Path(run)
    ckpt = p if p.is_file() else p / "checkpoint.pt"
    model, cfg, extra = load_checkpoint(ckpt)
    if cfg.feat2bs_skip:
        raise ModelError(f"{ckpt}: this student's Feat2BS also reads Audio2Feat's hidden state "
                         "(feat2bs_skip=true), so it cannot be refitted from features; retrain with "
                         "feat2bs_skip=false")
    return model, extra


def retarget(rig: Rig, data_dir: str | os.PathLike, out_dir: str | os.PathLike,
             run: str | os.PathLike | None, config: RetargetConfig | None = None,
             progress: bool = True, log: Callable[[str], None] | None = None) -> RetargetResult:
    """Retarget ``run``'s student to ``rig`` using the teacher set ``data_dir`` (module doc)."""
    from anytalk_rt.export.onnx_export import export_run
    from anytalk_rt.train_distill.student.checkpoint import save_checkpoint
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    cfg = config or RetargetConfig()
    say = log or (lambda s: None)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    if len(set(rig.names)) != len(rig.names):
        dup = sorted({n for n in rig.names if rig.names.count(n) > 1})
        raise RigError(f"{rig.source or rig.rig_id}: shape names must be distinct for a model card "
                       f"(duplicates: {', '.join(dup[:5])}); rename them in the rig")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ModelError(f"{out}: exists and is not a folder; give a new or existing folder for the model")
    source, extra = load_source_run(run)
    ts = TeacherSet(data_dir)
    ids = ts.ids()[: cfg.max_clips] if cfg.max_clips else ts.ids()
    if not ids:
        raise ModelError(f"{data_dir}: teacher set has no clips")
    rig, lm_how = ensure_landmarks(rig)
    rl = RigLandmarks(rig)
    mask = solve_mask(rig)
    check_rig(rig, rl, mask)

    t0 = time.perf_counter()
    solved = solve_set(rl, ts, mask, ids, progress)
    timings["solve_s"] = time.perf_counter() - t0
    report = solve_report(rig, rl, solved, mask)
    report.update(rig_id=rig.rig_id, rig_source=rig.source, n_shapes=rig.n_shapes,
                  shape_names=list(rig.names), landmarks=lm_how, teacher_set=str(data_dir),
                  run=str(run), config=cfg.to_dict())
    say(f"solved {report['n_clips']} clips ({report['n_frames']} frames) in {timings['solve_s']:.1f} s; "
        f"landmark RMS {report['landmark_rms_all']:.4f} mouth widths")
    for f in report["flags"]:
        say(f"warning: {f}")
    if report["unused_shapes"]:
        say(f"shapes never used: {', '.join(report['unused_shapes'])}")

    if cfg.audio_pass:
        t0 = time.perf_counter()
        solved.pred_feats = predict_features(source, ts, solved.ids, progress)
        timings["audio_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    feat2bs, fit = fit_feat2bs(source, solved, rl, cfg, progress)
    timings["fit_s"] = time.perf_counter() - t0
    report["fit"] = fit
    model = retargeted_student(source, feat2bs, rig)

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    run_dir.mkdir(exist_ok=True)
    save_checkpoint(run_dir / "checkpoint.pt", model,
                    {"retargeted_from": str(run), "source_commit": extra.get("commit", "unknown"),
                     "teacher_set": str(data_dir)})
    _write_json(run_dir / "config.json", model.cfg.to_dict())
    summary = {"retarget": {"rig_id": rig.rig_id, "flags": report["flags"],
                            "solved_phonetic": report["phonetic"],
                            "landmark_rms_all": report["landmark_rms_all"],
                            "val_lip_gap_corr": fit.get("val_lip_gap_corr"),
                            "source_run": str(run)}}
    _write_json(run_dir / "metrics.json", summary)
    exp = export_run(run_dir, out / "model.onnx")
    timings["export_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all
    report["export"] = {"onnx": str(exp.onnx_path), "card": str(exp.card_path),
                        "parity_max_abs": exp.parity_max_abs, "size_bytes": exp.size_bytes}
    report["timings"] = {k: round(v, 2) for k, v in timings.items()}
    _write_json(out / "retarget_report.json", report)
    return RetargetResult(out, exp.onnx_path, report, timings)


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")
    os.replace(tmp, path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)
