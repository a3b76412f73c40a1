"""What a run reports on its validation clips: the held-out report, its headline figures
and the loss curves (``metrics.json`` and ``loss.png`` of a run directory)."""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from anytalk_rt.timebase import FPS


def predict_clip(model, audio: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Run the student over a whole clip -> (feat (F,14,2), weights (F,N)) numpy."""
    import torch

    with torch.no_grad():
        f, w = model(torch.from_numpy(audio.astype(np.float32))[None], n_frames)
    return f[0].numpy(), w[0].numpy()


def evaluate(model, clips, shape_names: list[str], rig, progress: bool = False) -> dict[str, Any]:
    """Validation report of a student over whole clips (held-out voices).

    ``feat_error``: mean Euclidean talk-landmark error in neutral mouth widths;
    ``feat_rmse``: RMS per coordinate; ``weight_mae``: mean absolute weight error;
    ``phonetic`` / ``teacher_phonetic``: :func:`metrics.phonetic_report` of the student
    and of the teacher on the same clips (jerk relative to the teacher included).
    """
    from tqdm import tqdm

    from anytalk_rt.train_distill.teacher import metrics as M

    model.eval()
    fe, fs, wm, n = 0.0, 0.0, 0.0, 0
    reps, trep = [], []
    for c in tqdm(clips, desc="validating", unit="clip", disable=not progress, leave=False):
        pf, pw = predict_clip(model, c.audio, c.n_frames)
        d = pf - c.feat
        fe += float(np.sqrt((d ** 2).sum(-1)).sum())
        fs += float((d ** 2).sum())
        wm += float(np.abs(pw - c.weights).sum())
        n += c.n_frames
        if rig is not None:
            reps.append(M.phonetic_report(pw, shape_names, c.phones, float(FPS), rig, reference=c.weights))
            trep.append(M.phonetic_report(c.weights, shape_names, c.phones, float(FPS), rig))
    out: dict[str, Any] = {"n_clips": len(clips), "n_frames": n,
                           "voices": sorted({c.voice for c in clips}),
                           "feat_error": fe / max(n * 14, 1), "feat_rmse": math.sqrt(fs / max(n * 28, 1)),
                           "weight_mae": wm / max(n * len(shape_names), 1)}
    if rig is not None and clips:
        out["phonetic"] = M.merge_reports(reps)
        out["teacher_phonetic"] = M.merge_reports(trep)
        out["summary"] = M.summary_lines(out["phonetic"])
    else:
        out["phonetic"] = None
        out["phonetic_note"] = "no rig for this set's rig_id: phonetic checks skipped"
    return out


def headline(metrics: dict) -> dict[str, Any]:
    """The figures the acceptance criteria name, from an :func:`evaluate` report."""
    p = metrics.get("phonetic") or {}

    def frac(k):
        return (p.get(k) or {}).get("fraction")

    return {"feat_error": metrics.get("feat_error"), "weight_mae": metrics.get("weight_mae"),
            "closure": frac("closure"), "opening": frac("opening"), "silence_still": frac("silence"),
            "jerk_vs_teacher": (p.get("jerk") or {}).get("relative_to_reference")}


def plot_history(history: list[dict], path: Path) -> None:
    """Train/val loss curves (total, L_feat, L_recon) as a PNG (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, title in zip(axes, ("loss", "feat", "recon"), ("L_distill", "L_feat", "L_recon")):
        ax.plot(ep, [h["train"][key] for h in history], label="train")
        if history and history[0].get("val"):
            ax.plot(ep, [h["val"][key] for h in history], label="val")
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=90)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
