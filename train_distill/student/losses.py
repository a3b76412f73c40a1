"""The distillation loss: the paper's L_distill = L_feat + 400 L_recon and the extra terms.

L_feat compares features normalised by the training set's per-coordinate std, L_recon
compares blendshape weights. Both use ``norm`` (``mse`` by default: with L1 the prototype
predicted rare channels such as MouthPress as exactly 0 and stopped just short of closing
the lips). The other terms (``TrainConfig`` documents each weight) measure the lips with
the rig's linear landmark model (:class:`SealCue`) and look where the phonetic checks look
(:mod:`loss_masks`). torch is imported inside the functions (the module imports without it).
"""
from __future__ import annotations

import functools

import numpy as np

from anytalk_rt.timebase import SAMPLE_RATE
from anytalk_rt.train_distill.student.loss_masks import (closure_middles, focus_mask, gate_target,
                                                         silence_check_mask, vowel_middle_mask)
from anytalk_rt.train_distill.student.train_config import TrainConfig


def distance(a, b, norm: str):
    """Mean squared (``mse``) or absolute (``l1``) difference of two tensors."""
    d = a - b
    return d.square().mean() if norm == "mse" else d.abs().mean()


class SealCue:
    """Linear inner-lip gap of the rig as a torch function of the set's weights.

    ``gap(w) = g0 + w @ g`` in units of the jaw gap (gap at jawOpen = 1), from the rig's
    linear landmark model. The cue is mean(relu(gap - margin)^2) over P/B/M frames.
    """

    def __init__(self, rig, shape_names: list[str], margin: float = 0.05):
        import torch

        from anytalk_rt.train_distill.teacher.metrics import inner_lip_gap, jaw_gap, rig_landmarks, to_rig_weights

        rl = rig_landmarks(rig)
        n = len(shape_names)
        eye = np.vstack([np.zeros((1, n)), np.eye(n)])
        g = inner_lip_gap(rl, to_rig_weights(eye, shape_names, rl.rig)) / jaw_gap(rl)
        self.g0 = float(g[0])
        self.g = torch.tensor(g[1:] - g[0], dtype=torch.float32)
        self.margin = margin

    def gap(self, weights):
        """Inner-lip gap (jaw-gap units) of weights (..., N) as a torch tensor (...)."""
        return self.g0 + weights @ self.g

    def __call__(self, weights, mask):
        """Cue for weights (B,F,N) and a bool mask (B,F) of bilabial frames."""
        import torch

        if not bool(mask.any()):
            return weights.sum() * 0.0
        gap = self.gap(weights[mask])
        return torch.relu(gap - self.margin).square().mean()


def rest_pose_error(model):
    """Mean square of Feat2BS's weights at the neutral features ``z = 0`` (rest is all zeros)."""
    import torch

    z = torch.zeros(1, model.feat_head.out_channels, 1, device=model.feat_std.device)
    h = torch.zeros(1, model.cfg.channels, 1, device=z.device) if model.cfg.feat2bs_skip else None
    return model.decode(z, h)[1].square().mean()


@functools.lru_cache(maxsize=1)
def silence_inputs(seconds: float = 1.2, seed: int = 0) -> np.ndarray:
    """(4, samples) float32 at 16 kHz: digital silence and white noise at -40, -55 and -70 dBFS
    (made once: read-only)."""
    n = int(round(seconds * SAMPLE_RATE))
    noise = np.random.default_rng(seed).standard_normal((3, n))
    levels = 10.0 ** (np.array([-40.0, -55.0, -70.0]) / 20.0)
    out = np.concatenate([np.zeros((1, n)), noise * levels[:, None]]).astype(np.float32)
    out.flags.writeable = False
    return out


def stream_start_error(model):
    """Sum over shapes of the squared weights a fresh stream gives on :func:`silence_inputs`,
    averaged over frames (rest is all zeros; summed, not averaged, over the N shapes, since
    a twitch of one or two mouth shapes is what must not be diluted)."""
    import torch

    # BatchNorm in eval mode for this pass: batch statistics of four silent clips would
    # both normalise them unlike any real batch and leak into the running statistics the
    # exported graph uses (runs trained so opened only 71-75%: docs/TUNING.md).
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.training]
    for m in norms:
        m.eval()
    try:
        weights = model(torch.from_numpy(silence_inputs().copy()).to(model.feat_std.device))[1]
    finally:
        for m in norms:
            m.train()
    return weights.square().sum(-1).mean()


def distill_losses(model, batch, cfg: TrainConfig, seal: SealCue | None, phone_head=None,
                   prior_scale: float = 1.0):
    """(total, L_feat, L_recon, seal cue or None) of the student on one batch of crops.

    ``prior_scale`` multiplies the rest and motion priors (rest, stream start, jerk,
    stillness, settling): the warm-up ramp of ``TrainConfig.prior_warmup_epochs``."""
    import torch

    x = torch.from_numpy(batch.audio)
    ctx, n = batch.context, batch.feat.shape[1]
    fbs = model.frontend.warped_filterbanks(batch.mel_warp) if batch.mel_warp is not None else None
    use_phones = phone_head is not None and cfg.phone_weight > 0 and batch.phones is not None
    out = model(x, ctx + n, return_gate=True, filterbanks=fbs, return_hidden=use_phones)
    pf, pw, gl = out[:3]
    pf, pw = pf[:, ctx:], pw[:, ctx:]
    tf = torch.from_numpy(batch.feat)
    tw = torch.from_numpy(batch.weights)
    lf = distance(model.normalise_feat(pf), model.normalise_feat(tf), cfg.norm)
    lr = distance(pw, tw, cfg.norm)
    total = cfg.feat_weight * lf + cfg.recon_weight * lr
    if seal is not None and cfg.open_weight > 0:
        gt, gs = seal.gap(tw), seal.gap(pw)
        m = (gt >= cfg.open_min).to(gt.dtype)
        lo = (torch.relu(gt - gs).square() * m).sum() / m.sum().clamp_min(1.0)
        total = total + cfg.open_weight * lo
    if seal is not None and cfg.jerk_weight > 0:
        j_gap = (seal.gap(pw).diff(n=3, dim=1)).abs().mean()
        j_w = pw.diff(n=3, dim=1).abs().mean()
        total = total + prior_scale * cfg.jerk_weight * (j_gap + j_w)
    if seal is not None and cfg.vowel_open_weight > 0 and batch.phones is not None:
        m = torch.from_numpy(vowel_middle_mask(batch.phones))
        want = torch.clamp(seal.gap(tw), max=cfg.vowel_open_target)
        short = torch.relu(want - seal.gap(pw))
        total = total + cfg.vowel_open_weight * (short * m).sum() / m.sum().clamp_min(1.0)
    if seal is not None and cfg.close_weight > 0:
        bil = batch.bilabial
        m = torch.from_numpy(closure_middles(bil))
        allow = torch.clamp(seal.gap(tw), min=cfg.close_target)
        wide = torch.relu(seal.gap(pw) - allow)
        total = total + cfg.close_weight * (wide * m).sum() / m.sum().clamp_min(1.0)
    target = None
    if cfg.still_weight > 0 or cfg.settle_weight > 0:
        target = torch.from_numpy(gate_target(batch.feat, cfg.gate_rest_eps, cfg.gate_dilate))
        rest = 1.0 - target[:, 1:]
        step = (pw[:, 1:] - pw[:, :-1]).abs()
        if cfg.still_weight > 0:
            total = total + prior_scale * cfg.still_weight * (step.sum(-1) * rest).sum() / rest.sum().clamp_min(1.0)
        if cfg.settle_weight > 0:
            where = rest
            if batch.phones is not None:
                where = torch.maximum(rest, torch.from_numpy(silence_check_mask(batch.phones))[:, 1:])
            # Per-frame threshold: settle_speed units/s at the model's output rate.
            limit = cfg.settle_speed * model.cfg.hop / SAMPLE_RATE
            over = torch.relu(step.amax(-1) - limit)
            total = total + prior_scale * cfg.settle_weight * (over * where).sum() / where.sum().clamp_min(1.0)
    if gl is not None and cfg.gate_weight > 0:
        if target is None:
            target = torch.from_numpy(gate_target(batch.feat, cfg.gate_rest_eps, cfg.gate_dilate))
        lg = torch.nn.functional.binary_cross_entropy_with_logits(gl[:, ctx:], target)
        total = total + cfg.gate_weight * lg
    ls = None
    if seal is not None and cfg.seal_weight > 0:
        ls = seal(pw, torch.from_numpy(batch.bilabial))
        total = total + cfg.seal_weight * ls
    if cfg.focus_weight > 0 and batch.phones is not None:
        m = torch.from_numpy(focus_mask(batch.phones, cfg.focus_radius_frames))
        err = (pw - tw).abs() if cfg.norm == "l1" else (pw - tw).square()
        lfoc = (err.mean(-1) * m).sum() / m.sum().clamp_min(1.0)
        total = total + cfg.focus_weight * cfg.recon_weight * lfoc
    if cfg.rest_weight > 0:
        total = total + prior_scale * cfg.rest_weight * cfg.recon_weight * rest_pose_error(model)
    if cfg.start_weight > 0:
        total = total + prior_scale * cfg.start_weight * cfg.recon_weight * stream_start_error(model)
    if use_phones:
        logp = torch.log_softmax(phone_head(out[3][:, :, ctx:]), dim=1)  # (B, P, n)
        target = torch.from_numpy(batch.phones).transpose(1, 2)
        total = total + cfg.phone_weight * -(target * logp).sum(1).mean()
    return total, lf, lr, ls


def val_losses(model, batches, cfg: TrainConfig, seal, phone_head=None) -> dict[str, float] | None:
    """Crop-weighted mean total / L_feat / L_recon over fixed validation batches (eval mode)."""
    import torch

    if not batches:
        return None
    model.eval()
    tot = [0.0, 0.0, 0.0]
    n = 0
    with torch.no_grad():
        for b in batches:
            t, lf, lr, _ = distill_losses(model, b, cfg, seal, phone_head)
            k = b.audio.shape[0]
            tot[0] += float(t) * k
            tot[1] += float(lf) * k
            tot[2] += float(lr) * k
            n += k
    model.train()
    return {"loss": tot[0] / n, "feat": tot[1] / n, "recon": tot[2] / n}
