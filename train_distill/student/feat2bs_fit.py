"""Fit the student's Feat2BS alone on the teacher's own features, before distillation.

Why: trained jointly with Audio2Feat, Feat2BS co-adapts to the student's imperfect
features. Round 20's default, given the teacher's *own* features of the held-out
clips, opened only 94.0% of the open vowels (the teacher: 99.7%); the same network
fitted alone on the teacher's features of the training clips (MSE, 8 passes, 15 s on
one core) opens 99.7%. The fit is a plain per-frame regression: normalised features
``z = feat / feat_std`` (the student's own normalisation) -> the teacher's weights.

:func:`fit_feat2bs` runs it in place; training may then keep Feat2BS fixed
(``TrainConfig.freeze_feat2bs``) so Audio2Feat learns features that the teacher-exact
decoder turns into the right weights, or go on training it jointly from there.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

#: Frames per fitting step (fewer for small sets: at least 32 steps a pass) and the
#: one-cycle peak learning rate (a 28 -> 128 -> N MLP).
FIT_BATCH = 4096
FIT_LR = 3e-3


def fit_feat2bs(model, clips: Sequence, epochs: int, seed: int = 0,
                log: Callable[[str], None] | None = None) -> float:
    """Fit ``model``'s Feat2BS to map the teacher's features of ``clips`` to their weights.

    Args:
        model: a :class:`~anytalk_rt.train_distill.student.model.Student` whose normalisation
            (``feat_std``) is already set.
        clips: training clips (``ClipData``: ``feat`` (F, 14, 2) and ``weights`` (F, N)).
        epochs: passes over all their frames (one-cycle AdamW, :data:`FIT_LR`).
        seed: seeds the frame order (the fit is deterministic for a given seed).
        log: called with a one-line summary when done.

    Returns the mean squared weight error of the last pass. Only Feat2BS changes;
    the ``requires_grad`` flags of its parameters are restored afterwards.
    """
    import torch

    if epochs <= 0:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    n_feat = model.feat_std.numel()
    xs, ys = [], []
    for c in clips:
        n = min(len(c.feat), len(c.weights))
        xs.append(np.asarray(c.feat[:n], np.float32).reshape(n, -1))
        ys.append(np.asarray(c.weights[:n], np.float32))
    if not xs:
        raise ValueError("no clips to fit Feat2BS on")
    if not any(np.any(v) for v in xs):
        raise ValueError("the teacher set holds no talk-landmark features (all zero): "
                         "Feat2BS cannot be fitted on them; train without feat2bs_fit_epochs")
    with torch.no_grad():
        x = torch.from_numpy(np.concatenate(xs)) / model.feat_std.reshape(1, n_feat)
    y = torch.from_numpy(np.concatenate(ys))
    if model.cfg.feat2bs_skip:
        raise ValueError("Feat2BS also fed the hidden state (feat2bs_skip) cannot be fitted on features alone")
    l0, l2 = model.feat2bs[0], model.feat2bs[2]
    params = list(l0.parameters()) + list(l2.parameters())
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(True)
    batch = max(16, min(FIT_BATCH, len(x) // 32))
    steps_per_epoch = max(1, len(x) // batch)
    opt = torch.optim.AdamW(params, lr=FIT_LR / 25.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, FIT_LR, total_steps=steps_per_epoch * epochs)
    gen = torch.Generator().manual_seed(int(seed))
    last = 0.0
    try:
        for _ in range(epochs):
            order = torch.randperm(len(x), generator=gen)
            total = 0.0
            for i in range(steps_per_epoch):
                idx = order[i * batch:(i + 1) * batch]
                pred = torch.sigmoid(l2(torch.relu(l0(x[idx]))))
                loss = ((pred - y[idx]) ** 2).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += loss.item()
            last = total / steps_per_epoch
    finally:
        for p, f in zip(params, flags):
            p.requires_grad_(f)
            p.grad = None
    if log is not None:
        log(f"Feat2BS fitted on the teacher's features: {len(x)} frames, {epochs} passes, "
            f"weight MSE {last:.2e}")
    return last
