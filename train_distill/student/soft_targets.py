"""Soft targets: the mean output of several trained students on a teacher set's clips.

Students trained from different seeds agree on what the audio says and disagree on
their own frame-to-frame jitter, so the mean of their outputs is a smoother target
than any one of them (four seeds of the default recipe: lip-gap jerk 1.32x the
teacher's each, 1.02x for their mean, closure and opening unchanged). A new student
trained towards a blend of the teacher and that mean (``TrainConfig.soft_targets`` /
``soft_mix``) learns part of that smoothness in one network, at one network's cost.
Measured (``scripts/train_default.sh`` records the runs): at mix 0.5 the held-out jerk
fell from 1.32x to 1.18x and closure rose ~1 point, but opening fell ~1.5 points, and the
recipe needs several trained students first, so the shipped models do not use it.

The file is one ``.npz``: ``<clip_id>/feat`` (F,14,2) and ``<clip_id>/weights`` (F,N)
float32 at the set's 100 fps for every clip of the chosen split, plus ``meta`` (JSON:
the models' names and sha256, the set, the split, the shape names).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anytalk_rt.errors import AnyTalkError


class SoftTargetError(AnyTalkError):
    """A soft-target file that cannot be made or does not fit the set."""


def make_soft_targets(models: Sequence[str | os.PathLike], data: str | os.PathLike,
                      out: str | os.PathLike, split: str = "train", threads: int = 1,
                      progress: bool = False) -> dict[str, Any]:
    """Run every model offline on the set's ``split`` clips and write their mean output to ``out``.

    Every model must output the set's shape names in the set's order (students trained on
    this rig). Returns the ``meta`` dict. Raises :class:`SoftTargetError` on bad input;
    ``out`` is written atomically, so a failure leaves no file behind.
    """
    from tqdm import tqdm

    from anytalk_rt.atomic import atomic_target
    from anytalk_rt.train_distill.student.evaluate import _clip_ids, open_engine
    from anytalk_rt.train_distill.teacher.store import TeacherSet, sha256_file

    if len(models) < 1:
        raise SoftTargetError("soft targets need at least one model (--model M, repeated)")
    out = Path(out)
    if not out.parent.is_dir():
        raise SoftTargetError(f"{out}: folder {out.parent} does not exist; create it first")
    ts = TeacherSet(data)
    ids = _clip_ids(ts, split, None)
    engines = [open_engine(m, threads) for m in models]
    for m, e in zip(models, engines):
        if list(e.card.shape_names) != list(ts.shape_names):
            raise SoftTargetError(f"{m}: its {len(e.card.shape_names)} output shapes are not the set's "
                                  f"{len(ts.shape_names)} shapes in the set's order; use students "
                                  "trained on this set's rig")
    arrays: dict[str, np.ndarray] = {}
    for cid in tqdm(ids, desc="soft targets", unit="clip", disable=not progress, leave=False):
        c = ts.clip(cid)
        n = c.weights.shape[0]
        ws, fs = [], []
        for e in engines:
            _, w, f = e.convert(c.audio, c.sample_rate, fps=c.fps)
            ws.append(_fit_length(w, n))
            fs.append(_fit_length(f, n))
        arrays[f"{cid}/weights"] = np.mean(ws, axis=0).astype(np.float32)
        arrays[f"{cid}/feat"] = np.mean(fs, axis=0).astype(np.float32)
    meta = {"format": "anytalk-rt soft targets", "version": 1, "set": str(Path(data).resolve()),
            "split": split, "n_clips": len(ids), "shape_names": list(ts.shape_names),
            "models": [{"path": str(m), "sha256": sha256_file(e.model_path)} for m, e in zip(models, engines)]}
    arrays["meta"] = np.array(json.dumps(meta))
    with atomic_target(out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return meta


def _fit_length(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` cut or padded (repeating its last frame) to ``n`` frames."""
    if x.shape[0] >= n:
        return x[:n]
    pad = np.repeat(x[-1:], n - x.shape[0], axis=0) if x.shape[0] else np.zeros((n,) + x.shape[1:], x.dtype)
    return np.concatenate([x, pad], axis=0)


def apply_soft_targets(clips: Sequence, path: str | os.PathLike, mix: float,
                       shape_names: Sequence[str], rest_eps: float = 0.004) -> int:
    """Blend each clip's targets in place: ``(1 - mix) * teacher + mix * soft``; returns the count.

    Frames where the teacher is at rest (no talk-landmark displacement above ``rest_eps``,
    the speech gate's bound) keep the teacher's exact neutral targets: the students' small
    motion in silence would otherwise teach the gate and the stillness cue that silence
    moves (a first try without this lost 4 points of silence stillness).
    ``clips`` are :class:`~.dataset.ClipData`. Every clip must be in the file, with the
    clip's frame count and the set's shape names, else :class:`SoftTargetError`.
    """
    p = Path(path)
    try:
        z = np.load(p, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
    except FileNotFoundError:
        raise SoftTargetError(f"{p}: soft-target file not found") from None
    except (OSError, ValueError, KeyError) as exc:
        raise SoftTargetError(f"{p}: not a soft-target file ({exc}); make one with "
                              "'anytalk-rt soft-targets'") from None
    if list(meta.get("shape_names", [])) != list(shape_names):
        raise SoftTargetError(f"{p}: made for other shape names than this set's; remake it on this set")
    with z:
        for c in clips:
            try:
                w, f = z[f"{c.clip_id}/weights"], z[f"{c.clip_id}/feat"]
            except KeyError:
                raise SoftTargetError(f"{p}: no soft targets for clip {c.clip_id}; remake the file "
                                      "on this set") from None
            if w.shape != c.weights.shape or f.shape != c.feat.shape:
                raise SoftTargetError(f"{p}: clip {c.clip_id} has {w.shape[0]} soft frames, the set "
                                      f"{c.weights.shape[0]}; remake the file on this set")
            active = np.abs(c.feat).reshape(len(c.feat), -1).max(axis=1) > rest_eps
            m = (mix * active).astype(np.float32)
            c.weights = ((1.0 - m[:, None]) * c.weights + m[:, None] * w).astype(np.float32)
            c.feat = ((1.0 - m[:, None, None]) * c.feat + m[:, None, None] * f).astype(np.float32)
    return len(clips)
