"""Distillation training: teacher set -> student run directory.

``train(config) -> run_dir``, the loss of :mod:`losses` on crops of the teacher set.
Optimiser: AdamW with a one-cycle schedule (cosine warm-up over ``pct_start`` of training
to ``lr_max``, then cosine annealing; Adam's beta1 cycles 0.95 -> 0.85 -> 0.95), the same
shape as ``torch.optim.lr_scheduler.OneCycleLR``. The schedule is driven by training
*progress* = max(step / total_steps, elapsed / max_minutes), so a wall-clock budget
compresses the whole cycle instead of cutting it off. Runs with only ``epochs`` are
exactly reproducible for a seed; a ``max_minutes`` budget depends on machine speed.

Run directory: ``config.json`` (resolved train + student + augmentation config, recipe,
commit), ``checkpoint.pt`` (:func:`checkpoint.save_checkpoint`, rewritten every epoch),
``train_state.pt`` (optimiser, progress, history: for ``resume``), ``history.json``,
``loss.png`` and ``metrics.json`` (validation on the held-out voices).
"""
from __future__ import annotations

import json
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from anytalk_rt.atomic import atomic_target, atomic_write_text
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.timebase import FPS, SAMPLE_RATE
from anytalk_rt.train_distill.student.augment import AugmentConfig, Augmenter
from anytalk_rt.train_distill.student.losses import SealCue, distill_losses, val_losses
from anytalk_rt.train_distill.student.train_config import TrainConfig, TrainError
from anytalk_rt.train_distill.student.val_report import evaluate, headline, plot_history

CONFIG_FILE = "config.json"
CHECKPOINT = "checkpoint.pt"
STATE_FILE = "train_state.pt"
METRICS_FILE = "metrics.json"
HISTORY_FILE = "history.json"
LOSS_PNG = "loss.png"


def one_cycle(progress: float, cfg: TrainConfig) -> tuple[float, float]:
    """(learning rate, Adam beta1) at training ``progress`` in [0, 1] (OneCycleLR's cosine shape)."""
    p = min(max(progress, 0.0), 1.0)
    lo = cfg.lr_max / cfg.div_factor
    end = lo / cfg.final_div_factor

    def cos(a: float, b: float, t: float) -> float:
        return b + (a - b) * 0.5 * (1.0 + math.cos(math.pi * t))

    if p < cfg.pct_start:
        t = p / cfg.pct_start
        return cos(lo, cfg.lr_max, t), cos(0.95, 0.85, t)
    t = (p - cfg.pct_start) / (1.0 - cfg.pct_start)
    return cos(cfg.lr_max, end, t), cos(0.85, 0.95, t)



def _seed_all(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def _atomic_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=False) + "\n")


def _atomic_torch(path: Path, obj: Any) -> None:
    import torch

    with atomic_target(path) as tmp:
        torch.save(obj, tmp)


def load_rig_for(rig_id: str):
    """The rig a set's weights are for: the built-in head for ``facecap``, else None."""
    if rig_id not in ("facecap", "builtin"):
        return None
    try:
        from anytalk_rt.rig_io import load_rig

        return load_rig("builtin")
    except (AnyTalkError, ImportError, OSError):
        return None


def student_config(data, cfg: TrainConfig):
    """Resolve the :class:`config.StudentConfig` for a data set and the training config."""
    from anytalk_rt.errors import ModelError
    from anytalk_rt.train_distill.student.config import StudentConfig

    d = dict(cfg.model)
    for k in ("n_shapes", "shape_names", "rig_id", "feat_std", "mel_mean", "mel_std"):
        if k in d:
            raise TrainError(f"training config: model.{k} comes from the teacher set / training "
                             "data and cannot be overridden")
    d.update(lookahead_ms=int(cfg.lookahead_ms), n_shapes=len(data.shape_names),
             shape_names=list(data.shape_names), rig_id=data.rig_id)
    try:
        return StudentConfig.from_dict(d)
    except ModelError as exc:
        raise TrainError(str(exc)) from None


def mel_stats(model, clips, seconds: float = 600.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-band mean and std of the model's log-mel over up to ``seconds`` of training audio."""
    import torch

    rng = np.random.default_rng([seed, 31337])
    order = rng.permutation(len(clips))
    acc, n_s = [], 0.0
    with torch.no_grad():
        for i in order:
            x = torch.from_numpy(clips[i].audio.astype(np.float32))[None]
            fr = model.frames(x)
            acc.append(model.frontend.log_mel(fr)[0].numpy().astype(np.float64))
            n_s += x.shape[1] / SAMPLE_RATE
            if n_s >= seconds:
                break
    allm = np.concatenate(acc, axis=0)
    return allm.mean(axis=0), np.maximum(allm.std(axis=0), 1e-3)


# ------------------------------------------------------------------------ run dir
def _resolved(cfg: TrainConfig, scfg, aug: AugmentConfig, commit: str) -> dict:
    return {"format": "anytalk-train-run", "version": 1, "commit": commit,
            "train": cfg.to_dict(), "student": scfg.to_dict(), "augment": aug.to_dict()}


_RUNTIME_KEYS = ("progress", "threads", "out", "batch_workers")  # may differ when resuming


def _check_resume(run_dir: Path, cfg: TrainConfig) -> None:
    saved = TrainConfig.load(run_dir / CONFIG_FILE)
    a, b = saved.to_dict(), cfg.to_dict()
    diff = [k for k in a if k not in _RUNTIME_KEYS and a[k] != b[k]]
    if diff:
        k = diff[0]
        raise TrainError(f"{run_dir}: cannot resume with {k}={b[k]!r}, the run was started with "
                         f"{a[k]!r} (drop the option or use a new --out)")


def train(config: TrainConfig, resume: bool = False,
          on_epoch: Callable[[dict], None] | None = None) -> Path:
    """Train a student on ``config.data`` into ``config.out``; returns the run directory.

    With ``resume`` an interrupted run continues from its ``train_state.pt`` (same
    config required) and, for epoch-only runs, ends bit-identical to an uninterrupted
    one; a finished run is re-validated only. ``on_epoch(entry)`` is called with each
    history entry after the epoch's checkpoint is saved (it may raise to stop).
    Raises :class:`TrainError` or :class:`store.DatasetError` with a one-line message
    on bad input.
    """
    from anytalk_rt.errors import require

    torch = require("torch", "train")
    from tqdm import tqdm

    from anytalk_rt.train_distill.student.dataset import CropSampler, fixed_val_batches, load_teacher_data
    from anytalk_rt.train_distill.student.checkpoint import git_commit, save_checkpoint
    from anytalk_rt.train_distill.student.model import Student
    from anytalk_rt.train_distill.student.prefetch import BatchPrefetcher, BatchWorkerError, prefetch_supported

    config.validate()
    if not config.data:
        raise TrainError("no teacher set given (--data DIR)")
    if not config.out:
        raise TrainError("no run directory given (--out RUN)")
    run_dir = Path(config.out)
    state_path = run_dir / STATE_FILE
    if resume:
        if not state_path.is_file():
            raise TrainError(f"{run_dir}: nothing to resume (no {STATE_FILE}); start without --resume")
        _check_resume(run_dir, config)
    elif run_dir.exists() and any(run_dir.iterdir()):
        raise TrainError(f"{run_dir}: run directory exists and is not empty; use --resume to continue "
                         "it or choose a new --out")

    torch.set_num_threads(int(config.threads))
    _seed_all(config.seed)
    aug_cfg = AugmentConfig.from_dict(config.augment)
    phone_tracks = (config.phone_weight > 0 or config.focus_weight > 0 or config.vowel_open_weight > 0
                    or config.settle_weight > 0)
    data = load_teacher_data(config.data, audio_dtype=config.audio_dtype, progress=config.progress,
                             max_clips=config.max_clips, phone_tracks=phone_tracks)
    if not data.val:
        print(f"warning: {config.data} has no 'val' clips; validating on training voices", file=sys.stderr)
    val_clips = data.val or data.train
    scfg = student_config(data, config)
    model = Student(scfg)
    rig = load_rig_for(data.rig_id)
    needs_rig = (config.seal_weight > 0 or config.open_weight > 0 or config.vowel_open_weight > 0
                 or config.close_weight > 0 or config.jerk_weight > 0)
    seal = SealCue(rig, data.shape_names) if (needs_rig and rig is not None) else None
    if needs_rig and rig is None:
        raise TrainError("seal/open/vowel_open/close/jerk weights > 0 need the rig of the set "
                         f"(rig_id {data.rig_id!r}); only the built-in 'facecap' rig is known to training")

    crop = int(round(config.crop_s * FPS))
    ctx = int(round(config.context_s * FPS))
    la = scfg.lookahead_frames
    pool = [c.audio for c in data.train]
    sampler = CropSampler(data.train, crop, ctx, la, Augmenter(aug_cfg, pool))
    val_batches = fixed_val_batches(val_clips, crop, ctx, la, config.val_crops, config.batch, config.seed)
    steps_per_epoch = max(1, math.ceil(sampler.epoch_crops() / config.batch))
    total_steps = steps_per_epoch * config.epochs
    # The phone head is training-only: optimised with the student, kept in the resumable
    # state, never in the checkpoint or the export.
    phone_head = None
    if config.phone_weight > 0:
        from anytalk_rt.train_distill.student.dataset import PHONE_CLASSES

        phone_head = torch.nn.Conv1d(scfg.channels, len(PHONE_CLASSES), 1)
    params = [p for p in model.parameters() if p.requires_grad]
    params += list(phone_head.parameters()) if phone_head is not None else []
    opt = torch.optim.AdamW(params, lr=config.lr_max / config.div_factor,
                            weight_decay=config.weight_decay, betas=(0.95, 0.999))
    commit = git_commit()

    state: dict[str, Any] = {"step": 0, "elapsed_s": 0.0, "history": [], "done": False,
                             "acc": [0.0, 0.0, 0.0, 0], "samples_per_s": None}
    if resume:
        try:
            saved = torch.load(state_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for corrupt files
            raise TrainError(f"{state_path}: unreadable training state ({type(exc).__name__}); "
                             "start a new run") from None
        model.set_normalisation(mel_mean=saved["mel_mean"], mel_std=saved["mel_std"], feat_std=saved["feat_std"])
        model.load_state_dict(saved["model"])
        if phone_head is not None:
            phone_head.load_state_dict(saved["phone_head"])
        opt.load_state_dict(saved["optimizer"])
        state = saved["state"]
        norm_stats = {k: saved[k] for k in ("mel_mean", "mel_std", "feat_std")}
    else:
        _, fstd = data.feature_stats()
        mm, ms = mel_stats(model, data.train, seed=config.seed)
        model.set_normalisation(mel_mean=mm, mel_std=ms, feat_std=fstd.ravel())
        run_dir.mkdir(parents=True, exist_ok=True)  # after the checks above: no empty run left
        norm_stats = {"mel_mean": list(model.cfg.mel_mean), "mel_std": list(model.cfg.mel_std),
                      "feat_std": list(model.cfg.feat_std)}
        _atomic_json(run_dir / CONFIG_FILE, _resolved(config, model.cfg, aug_cfg, commit))

    def save_state() -> None:
        extra_heads = {"phone_head": phone_head.state_dict()} if phone_head is not None else {}
        _atomic_torch(state_path, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                   "state": state, **norm_stats, **extra_heads})

    def extra() -> dict:
        return {"train_config": config.to_dict(), "epoch": state["step"] // steps_per_epoch,
                "step": state["step"], "history": state["history"], "commit": commit}

    def make_batch(step: int):
        """Batch ``step`` of the run: a function of the seed and the step alone."""
        return sampler.batch(config.batch, np.random.default_rng([config.seed, step]))

    prefetch = None  # batches made ahead in child processes (the run is the same without)
    if config.batch_workers > 0 and not state["done"] and prefetch_supported():
        prefetch = BatchPrefetcher(make_batch, state["step"], workers=config.batch_workers)
    budget_s = config.max_minutes * 60.0 if config.max_minutes else None
    bar = tqdm(total=total_steps, initial=state["step"], desc=f"train {run_dir.name}", unit="step",
               disable=not config.progress, dynamic_ncols=True)
    last_save = time.monotonic()
    t_step = time.monotonic()
    try:
        while not state["done"]:
            progress = state["step"] / total_steps
            if budget_s:
                progress = max(progress, state["elapsed_s"] / budget_s)
            if progress >= 1.0:
                state["done"] = True
                break
            lr, beta1 = one_cycle(progress, config)
            for g in opt.param_groups:
                g["lr"] = lr
                g["betas"] = (beta1, g["betas"][1])
            torch.manual_seed(config.seed * 1_000_003 + state["step"])
            if prefetch is None:
                batch = make_batch(state["step"])
            else:
                try:
                    batch = prefetch.get(state["step"])
                except BatchWorkerError as exc:
                    raise TrainError(f"{run_dir}: {exc}; the run is saved: continue it with --resume "
                                     "(--batch-workers 0 makes the batches in this process)") from None
            model.train()
            warm = config.prior_warmup_epochs * steps_per_epoch
            prior = 1.0 if warm <= 0 else min(1.0, state["step"] / warm)
            total, lf, lrc, _ = distill_losses(model, batch, config, seal, phone_head, prior_scale=prior)
            opt.zero_grad(set_to_none=True)
            total.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            opt.step()
            total, lf, lrc = float(total.detach()), float(lf.detach()), float(lrc.detach())
            if not all(math.isfinite(v) for v in (total, lf, lrc)):
                raise TrainError(f"{run_dir}: loss became NaN/inf at step {state['step']}; lower lr_max "
                                 "(training config) and start a new run")
            now = time.monotonic()
            state["elapsed_s"] += now - t_step
            t_step = now
            a = state["acc"]
            a[0] += total
            a[1] += lf
            a[2] += lrc
            a[3] += 1
            state["step"] += 1
            bar.update(1)
            bar.set_postfix(loss=f"{total:.4f}", lr=f"{lr:.2e}")
            end_of_epoch = state["step"] % steps_per_epoch == 0
            out_of_time = bool(budget_s) and state["elapsed_s"] >= budget_s
            if end_of_epoch or out_of_time or state["step"] >= total_steps:
                ep = {"epoch": math.ceil(state["step"] / steps_per_epoch), "step": state["step"],
                      "elapsed_s": round(state["elapsed_s"], 2), "lr": lr,
                      "train": {"loss": a[0] / a[3], "feat": a[1] / a[3], "recon": a[2] / a[3]}}
                ep["val"] = val_losses(model, val_batches, config, seal, phone_head)
                state["history"].append(ep)
                state["acc"] = [0.0, 0.0, 0.0, 0]
                state["samples_per_s"] = state["step"] * config.batch / max(state["elapsed_s"], 1e-9)
                save_checkpoint(run_dir / CHECKPOINT, model, extra())
                save_state()
                _atomic_json(run_dir / HISTORY_FILE, state["history"])
                _log_epoch(ep, steps_per_epoch, total_steps, config.progress)
                if on_epoch is not None:
                    on_epoch(ep)
                last_save = time.monotonic()
                t_step = time.monotonic()  # validation and saving are not training time
            elif (time.monotonic() - last_save) / 60.0 >= config.checkpoint_minutes:
                save_state()
                last_save = time.monotonic()
                t_step = time.monotonic()
    finally:
        if prefetch is not None:
            prefetch.close()
    bar.close()
    save_checkpoint(run_dir / CHECKPOINT, model, extra())
    save_state()
    if state["history"]:
        plot_history(state["history"], run_dir / LOSS_PNG)
        _atomic_json(run_dir / HISTORY_FILE, state["history"])
    report = evaluate(model, val_clips, data.shape_names, rig, progress=config.progress)
    report["split"] = "val" if data.val else "train (set has no val clips)"
    report["headline"] = headline(report)
    report["training"] = {"steps": state["step"], "epochs": state["step"] / steps_per_epoch,
                          "steps_per_epoch": steps_per_epoch, "elapsed_s": round(state["elapsed_s"], 1),
                          "samples_per_s": state["samples_per_s"], "batch": config.batch,
                          "crop_s": config.crop_s, "threads": config.threads,
                          "train_clips": len(data.train), "train_hours": data.train_seconds() / 3600,
                          "n_parameters": model.n_parameters(), "commit": commit}
    _atomic_json(run_dir / METRICS_FILE, report)
    return run_dir


def _log_epoch(ep: dict, steps_per_epoch: int, total_steps: int, progress: bool) -> None:
    """One line per epoch (through tqdm when a bar is shown), for logs of long runs."""
    from tqdm import tqdm

    tr, va = ep["train"], ep.get("val")
    line = (f"epoch {ep['epoch']}/{math.ceil(total_steps / steps_per_epoch)} step {ep['step']} "
            f"{ep['elapsed_s']:.0f}s lr {ep['lr']:.2e} train {tr['loss']:.4f} "
            f"(feat {tr['feat']:.4f} recon {tr['recon']:.5f})")
    if va:
        line += f" val {va['loss']:.4f} (feat {va['feat']:.4f} recon {va['recon']:.5f})"
    if progress:
        tqdm.write(line, file=sys.stderr)
    elif os.environ.get("ANYTALK_QUIET") != "1":
        print(line, file=sys.stderr, flush=True)


