"""Retarget step 4: fit a new Feat2BS on features -> weights solved on the new rig.

The teacher's features, plus (``audio_pass``) the features the run's Audio2Feat predicts
from the same clips' audio (clean and through the run's augmentation), are paired with the
solved weights and, where the run imitates itself, with the run's own output solved on the
rig; the loss is weight MSE plus a landmark loss through the rig's linear landmark model and
the sealing, closure, opening and stillness cues of
:class:`~anytalk_rt.export.retarget_config.RetargetConfig`, under a time budget. Overview:
:mod:`anytalk_rt.export.retarget`.
"""
from __future__ import annotations

import math
import time
from typing import Any, Sequence

import numpy as np

from anytalk_rt.errors import ModelError
from anytalk_rt.export.retarget_config import RetargetConfig
from anytalk_rt.export.retarget_post import combine, frame_windows, gates_weights, graph_windows, post_taps
from anytalk_rt.export.retarget_solve import SolvedSet
from anytalk_rt.landmarks import N_TALK, TALK_LANDMARKS, RigLandmarks
from anytalk_rt.train_distill.teacher.rig_checks import opening_per_shape
from anytalk_rt.train_distill.teacher.speech.phones import BILABIAL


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
    taps = post_taps(source)
    # Every training row is a window of K frames of X combined as the graph does after
    # Feat2BS (retarget_post): the teacher's features per frame, the audio pass's through
    # the gate and the weight FIR, as the run's own Feat2BS was trained.
    X, I, C, Y, S, M, RI, RC = _training_rows(solved, train, taps, gates_weights(source), cfg)
    X = X / std
    if len(I) > cfg.max_frames:
        keep = np.sort(rng.choice(len(I), cfg.max_frames, replace=False))
        I, C, Y, S, M = I[keep], C[keep], Y[keep], S[keep], M[keep]
    Xt = torch.from_numpy(X.astype(np.float32))
    It, Ct, Yt = torch.from_numpy(I), torch.from_numpy(C), torch.from_numpy(Y.astype(np.float32))
    St, Mt = torch.from_numpy(S.astype(np.float32)), torch.from_numpy(M.astype(np.float32))
    Ri, Rc = torch.from_numpy(RI), torch.from_numpy(RC)  # (P, 2, K) rest pairs (t, t+1)
    opening = opening_per_shape(rl)
    gap0 = float(rl.inner_lip_gap(np.zeros((1, len(opening))))[0])
    jaw = float(max(opening.max(), 1e-6))
    Ot = torch.from_numpy(opening.astype(np.float32))
    B = torch.from_numpy(_landmark_basis(rl).astype(np.float32))  # (N, L*2)
    n = Y.shape[1]
    from anytalk_rt.train_distill.student.model import weights_from_logits

    hidden = source.cfg.feat2bs_hidden
    bound = float(source.cfg.logit_bound)
    net = nn.Sequential(nn.Linear(Xt.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, n))
    with torch.no_grad():
        # Start where the run's Feat2BS reads the features; outputs start at the mean pose.
        net[0].load_state_dict(source.feat2bs[0].state_dict())
        net[2].weight.mul_(0.1)
        mean = Yt.mean(0).clamp(1e-3, 1 - 1e-3)
        net[2].bias.copy_(torch.log(mean / (1 - mean)))
    groups = [{"params": net[2].parameters(), "scale": 1.0}]
    if cfg.hidden_lr_scale > 0:
        groups.append({"params": net[0].parameters(), "scale": float(cfg.hidden_lr_scale)})
    else:
        net[0].requires_grad_(False)
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=1e-4)

    def out(rows_i, rows_c):
        """Graph output (..., N) of windows ``rows_i`` / ``rows_c`` (..., K)."""
        return combine(weights_from_logits(net(Xt[rows_i]), bound), rows_c)

    def loss_fn(ib, cb, yb, sb, mb, pair):
        pred = out(ib, cb)
        lw = torch.mean((pred - yb) ** 2)
        ll = torch.mean(((pred - yb) @ B) ** 2)
        gap_p = gap0 + pred @ Ot
        seal = torch.mean(sb * torch.relu(gap_p - 0.05 * jaw) ** 2)
        total = lw + cfg.landmark_weight * ll + cfg.seal_weight * seal
        if cfg.close_weight > 0:
            # The training's closure hinge (L1, jaw-gap units): the squared sealing cue's
            # gradient fades on the near misses the closure check fails.
            allow = torch.clamp((gap0 + yb @ Ot) / jaw, min=cfg.close_target)
            wide = torch.relu(gap_p / jaw - allow)
            total = total + cfg.close_weight * (wide * mb).sum() / mb.sum().clamp_min(1.0)
        if cfg.open_weight > 0:
            gap_t = gap0 + yb @ Ot
            m = (gap_t >= cfg.open_min * jaw).to(gap_t.dtype)
            under = torch.relu(gap_t - gap_p) / jaw
            total = total + cfg.open_weight * (m * under ** 2).sum() / m.sum().clamp_min(1.0)
        if pair is not None:
            w2 = out(Ri[pair], Rc[pair])
            still = (w2[:, 1] - w2[:, 0]).abs().sum(-1).mean()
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
            g["lr"] = lr * g["scale"]
        idx = torch.from_numpy(rng.integers(0, len(It), cfg.batch))
        pair = (torch.from_numpy(rng.integers(0, len(Ri), max(cfg.batch // 4, 1)))
                if cfg.still_weight > 0 and len(Ri) else None)
        loss, lw, ll = loss_fn(It[idx], Ct[idx], Yt[idx], St[idx], Mt[idx], pair)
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
    stats: dict[str, Any] = {"steps": step, "train_frames": int(len(It)), "fit_seconds":
                             round(time.perf_counter() - t0, 2), "final_loss": last[0],
                             "final_weight_mse": last[1], "final_landmark_mse": last[2]}
    stats["audio_pass"] = bool(solved.pred_feats)
    stats["augmented_passes"] = len(solved.aug_feats)
    with torch.no_grad():  # what the two cues act on, measured on the training frames
        if len(Ri):
            stats["rest_pairs"] = int(len(Ri))
            w2 = out(Ri, Rc)
            stats["rest_motion"] = float((w2[:, 1] - w2[:, 0]).abs().sum(-1).mean())
        gap_t = gap0 + Yt @ Ot
        m = gap_t >= cfg.open_min * jaw
        if bool(m.any()):
            gap_p = gap0 + out(It[m], Ct[m]) @ Ot
            stats["under_opening_rel"] = float(torch.relu(gap_t[m] - gap_p).mean() / jaw)
    for label, feats in (("", solved.feats), ("audio_", solved.pred_feats)):
        if not val or not feats:
            continue
        pv, Yv = [], []
        for i in val:
            f = feats[i].reshape(len(feats[i]), -1) / std
            gate = solved.pred_gates[i] if (label and gates_weights(source) and solved.pred_gates) else None
            wi, wc = graph_windows(len(f), taps, gate) if label else frame_windows(len(f), len(taps))
            with torch.no_grad():
                w = weights_from_logits(net(torch.from_numpy(f.astype(np.float32))), bound)
                pv.append(combine(w[torch.from_numpy(wi)], torch.from_numpy(wc)).numpy())
            Yv.append(solved.weights[i])
        pv, Yv = np.concatenate(pv), np.concatenate(Yv)
        # held-out clips: weights from (teacher | predicted) features vs the solve of the teacher's
        stats[f"val_{label}weight_mse"] = float(np.mean((pv - Yv) ** 2))
        stats[f"val_{label}lip_gap_corr"] = _corr(rl.inner_lip_gap(pv), rl.inner_lip_gap(Yv))
    return net, stats


def _training_rows(solved: SolvedSet, clips: Sequence[int], taps: np.ndarray, gated: bool,
                   cfg: RetargetConfig) -> tuple[np.ndarray, ...]:
    """The fit's frames and windows (:mod:`~anytalk_rt.export.retarget_post`).

    Returns ``X`` (M, 28) every frame's features (teacher's, then the audio pass's, then
    each augmented pass's), ``index``/``coef`` (R, K) one window into ``X`` per training row
    (an audio pass with imitation targets has two rows per frame, one per target), the rows' solved
    weights ``Y`` (R, N), P/B/M mask ``S`` (R,), the closure hinge's mask ``M`` (R,) (the
    middle frames of each P/B/M, :func:`_closure_middles`), and the rest pairs' windows
    ``(P, 2, K)`` (audio-pass rows t and t+1 where the teacher rests, every audio pass).
    """
    k = len(taps)
    X, I, C, Y, S, M, RI, RC = [], [], [], [], [], [], [], []
    base = 0
    sources = [(solved.feats, None, solved.weights)]
    passes = ([(solved.pred_feats, solved.pred_gates, solved.pred_targets)] if solved.pred_feats else [])
    passes += list(zip(solved.aug_feats, solved.aug_gates, solved.aug_targets or [[]] * len(solved.aug_feats)))
    for feats, gates, imitation in passes:  # each audio pass: teacher's targets, then the run's
        sources += [(feats, gates, solved.weights)] + ([(feats, gates, imitation)] if imitation else [])
    at: dict[tuple[int, int], int] = {}  # (features, clip) -> its rows' start in X
    masks = {i: (_bilabial_frames(solved.phones[i], len(solved.weights[i]), solved.fps),
                 _closure_middles(solved.phones[i], len(solved.weights[i]), solved.fps)) for i in clips}
    for feats, gates, targets in sources:
        audio = gates is not None
        for i in clips:
            f = feats[i].reshape(len(feats[i]), -1)
            n = len(f)
            start = at.setdefault((id(feats), i), base)  # an imitation twin reuses its pass's frames
            if audio:
                gate = gates[i] if (gated and gates) else None
                wi, wc = graph_windows(n, taps, gate)
                t = _rest_starts(solved, i, cfg)
                RI.append(np.stack([wi[t], wi[t + 1]], 1) + start)
                RC.append(np.stack([wc[t], wc[t + 1]], 1))
            else:
                wi, wc = frame_windows(n, k)
            if start == base:
                X.append(f)
                base += n
            I.append(wi + start)
            C.append(wc)
            Y.append(targets[i])
            S.append(masks[i][0])
            M.append(masks[i][1])
    RI = np.concatenate(RI) if RI else np.zeros((0, 2, k), np.int64)
    RC = np.concatenate(RC).astype(np.float32) if RC else np.zeros((0, 2, k), np.float32)
    return (np.concatenate(X), np.concatenate(I), np.concatenate(C).astype(np.float32),
            np.concatenate(Y), np.concatenate(S), np.concatenate(M), RI, RC)


def _rest_starts(solved: SolvedSet, i: int, cfg: RetargetConfig) -> np.ndarray:
    """Frames t of clip ``i`` where the teacher rests at t and t+1.

    A frame rests when no teacher talk landmark is displaced by more than ``rest_eps`` within
    ``rest_dilate`` frames of it: the training's speech-gate target
    (:func:`~anytalk_rt.train_distill.student.loss_masks.gate_target`) is 0.
    """
    from anytalk_rt.train_distill.student.loss_masks import gate_target

    rest = gate_target(np.asarray(solved.feats[i])[None], cfg.rest_eps, cfg.rest_dilate)[0] < 0.5
    return np.flatnonzero(rest[:-1] & rest[1:])


def _rest_pairs(solved: SolvedSet, clips: Sequence[int], cfg: RetargetConfig) -> tuple[np.ndarray, np.ndarray]:
    """Audio-pass features (flattened) of consecutive frames (t, t+1) where the teacher rests
    (:func:`_rest_starts`). Empty arrays without the audio pass."""
    empty = np.zeros((0, N_TALK * 2), np.float32)
    if not solved.pred_feats:
        return empty, empty
    a, b = [], []
    for i in clips:
        both = _rest_starts(solved, i, cfg)
        flat = solved.pred_feats[i].reshape(len(solved.pred_feats[i]), -1)
        a.append(flat[both])
        b.append(flat[both + 1])
    if not a:
        return empty, empty
    return np.concatenate(a).astype(np.float32), np.concatenate(b).astype(np.float32)


def _bilabial_frames(phones, n: int, fps: float) -> np.ndarray:
    """(n,) 1.0 on frames inside the middle half of P/B/M segments (the closure), else 0."""
    out = np.zeros(n, np.float32)
    for p, s, e in phones:
        if p in BILABIAL:
            q = 0.25 * (e - s)
            out[max(int(np.ceil((s + q) * fps)), 0):max(int(np.floor((e - q) * fps)) + 1, 0)] = 1.0
    return out


def _closure_middles(phones, n: int, fps: float) -> np.ndarray:
    """(n,) 1.0 where the training's closure hinge looks
    (:func:`~anytalk_rt.train_distill.student.loss_masks.closure_middles`)."""
    from anytalk_rt.train_distill.student.dataset import bilabial_mask
    from anytalk_rt.train_distill.student.loss_masks import closure_middles

    return closure_middles(bilabial_mask(phones, n, fps)[None])[0]


def predict_features(source, ts, ids: Sequence[str], progress: bool = True, augment=None,
                     seed: Sequence[int] = (0,)) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The run's Audio2Feat features (F,14,2) of each clip's audio, F = the teacher's frames,
    its speech gate (F,) in [0, 1] (ones without a gate) and the run's own output weights
    (F, N of the run's rig).

    ``augment`` (an :class:`~anytalk_rt.train_distill.student.augment.Augmenter` whose
    augmentation leaves the targets as they are, see :func:`run_augmenter`) degrades each
    clip's audio first, seeded by ``seed`` (a sequence of ints) and the clip's position."""
    import torch
    from tqdm import tqdm

    feats, gates, weights = [], [], []
    desc = "audio (augmented)" if augment is not None else "audio"
    with torch.no_grad():
        for k, cid in enumerate(tqdm(list(ids), desc=desc, unit="clip", disable=not progress, leave=False)):
            clip = ts.clip(cid)
            if clip.sample_rate != source.cfg.sample_rate:
                raise ModelError(f"{ts.dir}: clip {cid} is {clip.sample_rate} Hz but the student takes "
                                 f"{source.cfg.sample_rate} Hz")
            audio = np.ascontiguousarray(clip.audio, np.float32)
            if augment is not None:
                rng = np.random.default_rng([*seed, k])
                audio = augment(audio, clip.feat, clip.weights, rng)[0]
            pcm = torch.from_numpy(audio)[None]
            feat, w, gate_logit = source(pcm, n_frames=len(clip.feat), return_gate=True)
            feats.append(feat[0].numpy().astype(np.float32))
            weights.append(w[0].numpy().astype(np.float32))
            gates.append(torch.sigmoid(gate_logit[0]).numpy().astype(np.float32) if gate_logit is not None
                         else np.ones(len(clip.feat), np.float32))
    return feats, gates, weights


def run_augmenter(train_config: dict[str, Any] | None):
    """The run's own training augmentation (its ``train_config["augment"]``) without the
    parts that change the targets (non-speech crops, events) or the crop (speed), as an
    :class:`~anytalk_rt.train_distill.student.augment.Augmenter`; None when the run
    recorded no augmentation."""
    from anytalk_rt.train_distill.student.augment import AugmentConfig, Augmenter

    if not train_config or "augment" not in train_config:
        return None
    aug = dict(train_config["augment"] or {})
    aug.update(p_nonspeech=0.0, p_events=0.0, p_speed=0.0, p_vtlp=0.0)
    return Augmenter(AugmentConfig.from_dict(aug))


def _corr(a: np.ndarray, b: np.ndarray) -> float | None:
    if np.std(a) < 1e-12 or np.std(b) < 1e-12:
        return None
    return float(np.corrcoef(a, b)[0, 1])

