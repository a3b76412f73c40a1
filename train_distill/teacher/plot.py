"""A one-page picture of a teacher clip: waveform, phones, main mouth weights, inner-lip gap."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from anytalk_rt.errors import AnyTalkError, require

#: Mouth weights drawn (those the set's rig has).
MAIN_WEIGHTS = ("jawOpen", "mouthClose", "mouthPucker", "mouthFunnel", "mouthPressLeft",
                "mouthRollLower", "mouthStretchLeft", "mouthLowerDownLeft")


def plot_clip(ts, clip_id: str, out: str | os.PathLike) -> Path:
    """Write a PNG of clip ``clip_id`` of teacher set ``ts``; returns the output path."""
    from anytalk_rt.arkit import arkit_name
    from anytalk_rt.train_distill.teacher import metrics
    from anytalk_rt.train_distill.teacher.speech import phones as ph

    mpl = require("matplotlib", "teacher")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    if out.suffix.lower() not in (".png", ".svg", ".pdf", ".jpg"):
        raise AnyTalkError(f"{out}: output must be .png, .svg, .pdf or .jpg")
    c = ts.clip(clip_id)
    names = [arkit_name(n) or n for n in ts.shape_names]
    t_a = np.arange(len(c.audio)) / c.sample_rate
    t_f = np.arange(c.n_frames) / c.fps
    gap = None
    try:
        from anytalk_rt.rig_io import load_rig

        if ts.rig_id == "facecap":
            rig = load_rig("builtin")
            rl = metrics.rig_landmarks(rig)
            jg = metrics.jaw_gap(rig)
            gap = [metrics.inner_lip_gap(rl, metrics.to_rig_weights(w, ts.shape_names, rig)) / jg
                   for w in (c.weights, c.weights_resolved)]
    except AnyTalkError:
        gap = None
    fig, ax = plt.subplots(3 if gap is not None else 2, 1, figsize=(14, 8), sharex=True,
                           gridspec_kw={"height_ratios": [1, 2, 1] if gap is not None else [1, 2]})
    ax[0].plot(t_a, c.audio, lw=0.4, color="0.3")
    ax[0].set_ylabel("audio")
    ax[0].set_title(f"{clip_id}  ({c.meta.get('voice', '')})\n{c.meta.get('text', '')[:140]}", fontsize=9)
    for a in ax:
        for p, s, e in c.phones:
            if p != "sil":
                a.axvspan(s, e, color="tab:orange" if p in ph.BILABIAL else
                          ("tab:blue" if p in ph.SCORED_OPEN_VOWELS else "0.9"),
                          alpha=0.15 if p in ph.BILABIAL | ph.SCORED_OPEN_VOWELS else 0.08, lw=0)
    top = float(np.abs(c.audio).max() or 1.0)
    for p, s, e in c.phones:
        if p != "sil":
            ax[0].text(0.5 * (s + e), top * 0.9, p, ha="center", va="top", fontsize=6)
    for n in MAIN_WEIGHTS:
        if n in names:
            ax[1].plot(t_f, c.weights[:, names.index(n)], lw=1.0, label=n)
    ax[1].set_ylabel("weight")
    ax[1].set_ylim(-0.02, 1.0)
    ax[1].legend(fontsize=7, ncol=4, loc="upper right")
    if gap is not None:
        ax[2].plot(t_f, gap[0], lw=1.0, label="teacher")
        ax[2].plot(t_f, gap[1], lw=0.8, ls="--", label="re-solved")
        ax[2].axhline(metrics.CLOSED_FRACTION, color="tab:red", lw=0.5)
        ax[2].axhline(metrics.OPEN_FRACTION, color="tab:green", lw=0.5)
        ax[2].set_ylabel("inner-lip gap\n(x jawOpen=1)")
        ax[2].legend(fontsize=7, loc="upper right")
    ax[-1].set_xlabel("time (s)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{out.suffix}")
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, out)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return out
