"""Measure an exported student (ONNX) on a teacher set through the runtime path users run.

The model is run by :class:`anytalk_rt.runtime.engine.StreamingEngine` (onnxruntime, no
torch) offline on each clip's stored audio, and its output is taken at the set's frame
rate with :meth:`~anytalk_rt.runtime.engine.StreamingEngine.convert`: ``ceil(duration *
fps)`` frames, frame ``i`` at ``t = i / fps`` s, exactly the teacher's frame grid
(``docs/ARCHITECTURE.md``). The figures are the training validation's
(:func:`anytalk_rt.train_distill.student.train.evaluate`), so a shipped ``metrics.json`` and an
``anytalk-rt eval`` report can be compared directly:

* ``student`` / ``teacher``: :func:`metrics.phonetic_report` merged over the clips
  (student jerk relative to the teacher's);
* ``lip_gap``: Pearson correlation of the inner-lip gap, student vs teacher, over all
  frames concatenated; mean absolute gap error relative to the jaw gap; the lag (frames,
  positive = student late) in ``-MAX_LAG..MAX_LAG`` with the best correlation, a check of
  the frame alignment (the arithmetic and the table: :mod:`~anytalk_rt.train_distill.student.eval_report`);
* ``features``: mean Euclidean talk-landmark error and RMS per coordinate (mouth widths);
* ``weights``: mean absolute weight error on the shapes the model and the set share.

Weights are compared by shape name (ARKit spelling ignored, :func:`arkit.reorder_to`). A
model made for another rig (retargeted, its own shape names) shares no names with an
ARKit set: then its weights, phonetic checks and lip gap cannot be measured on the set's
rig and the report says so in ``not_measured``; the features still can.

**The model's own rig** (``model_rig``, ``anytalk-rt eval --model-rig CHAR``): the
student's phonetic checks are measured on the rig its weights are for (loaded like
``anytalk-rt retarget`` loads it: :func:`anytalk_rt.rig_io.load_rig`, its landmark ids or
``--landmark-vertices``, else the automatic dlib assignment; unnamed shapes get the
geometric mouth opening of :func:`retarget.measurement_rig`), while the teacher's report
stays on the set's rig. Every shape of the model must be a shape of that rig (exact name
or ARKit spelling), else :class:`EvalError`. Comparisons across the two rigs use each
rig's own scale: both inner-lip gaps are divided by their rig's jaw gap
(:func:`metrics.jaw_gap`, the gap at jawOpen = 1) before the lip-gap correlation, error
and lag, and the student's lip-gap jerk relative to the teacher's is the ratio of the two
jerks in those units, ``(jerk_student / jaw_gap_model) / (jerk_teacher / jaw_gap_set)``.
On one rig this is the plain ratio, so reports with and without ``model_rig`` agree there.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anytalk_rt.errors import AnyTalkError, ModelError
from anytalk_rt.timebase import FPS
from anytalk_rt.train_distill.student.eval_report import (best_lag, engine_summary, jerk_in_jaw_gaps,
                                                          match_shapes, pearson, speech_columns)
from anytalk_rt.train_distill.teacher import metrics as M

#: Splits accepted by :func:`evaluate_model` (``all`` = every clip).
SPLITS = ("val", "train", "all")
#: Rig ids whose weights are measured on the built-in head.
BUILTIN_RIG_IDS = ("facecap", "builtin")


class EvalError(AnyTalkError):
    """Bad input to an evaluation (split, clip count, model, rig)."""


def set_rig(rig_id: str, spec: str | os.PathLike | None = None):
    """The rig to measure a set on: ``spec`` if given, the built-in head for ``facecap``, else None.

    ``(rig, note)``: ``note`` says why there is no rig (``None`` when there is one).
    """
    from anytalk_rt.rig_io import load_rig

    if spec is not None:
        return load_rig(spec), None  # the user named it: its errors are theirs to see
    if rig_id not in BUILTIN_RIG_IDS:
        return None, (f"the set's rig '{rig_id}' is not the built-in head; pass --rig RIG to "
                      "measure the phonetic checks and the lip gap")
    try:
        return load_rig("builtin"), None
    except (AnyTalkError, ImportError, OSError) as exc:
        return None, f"the built-in rig could not be loaded ({str(exc).splitlines()[0][:120]})"


@dataclass
class ModelRig:
    """The rig a model's weights are for, ready to measure on (see the module docstring)."""

    rig: Any
    """The loaded rig, as measured (:func:`retarget.measurement_rig`)."""
    landmarks: str
    """Where its 68 landmark vertices came from: ``given``, ``auto (dlib)`` or ``auto (geometric, no face detector)``."""
    names: str
    """How the model's shape names met the rig's: ``exact`` or ``ARKit spelling``."""
    rig_id_matches: bool
    """Whether the model card's ``rig_id`` is the rig's."""

    def to_dict(self) -> dict[str, Any]:
        """JSON summary (id, source, shapes, landmarks, name match, jaw gap)."""
        return {"rig_id": self.rig.rig_id, "source": str(self.rig.source), "n_shapes": self.rig.n_shapes,
                "landmarks": self.landmarks, "names": self.names, "rig_id_matches": self.rig_id_matches,
                "jaw_gap": M.jaw_gap(self.rig)}


def load_model_rig(spec: str | os.PathLike, card, landmark_vertices: str | os.PathLike | None = None
                   ) -> ModelRig:
    """Load the rig ``card``'s model was made for and check that the model's shapes are its shapes.

    Landmarks as ``anytalk-rt retarget`` gets them: ``landmark_vertices`` (a JSON file of 68
    ids), else the rig's own, else the automatic dlib assignment. Raises
    :class:`~anytalk_rt.errors.RigError` for a bad rig and :class:`EvalError` when some of
    the model's shapes are not the rig's (one-line messages).
    """
    from anytalk_rt.arkit import reorder_to
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.train_distill.teacher.rig_checks import ensure_landmarks, measurement_rig

    rig = load_rig(spec, landmark_vertices)
    names = list(card.shape_names)
    if names == list(rig.names):
        how_names = "exact"
    else:
        where = reorder_to(list(rig.names), names)  # rig index of each model shape
        missing = [n for n, i in zip(names, where) if i is None]
        if missing:
            raise EvalError(
                f"{rig.source or spec}: the model's shapes are not this rig's: {len(missing)} of its "
                f"{len(names)} shapes ({', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}) are not "
                f"among the rig's {rig.n_shapes} (model rig '{card.rig_id}', this rig '{rig.rig_id}'); "
                "pass the rig the model was retargeted to")
        how_names = "ARKit spelling"
    rig, how_lm = ensure_landmarks(rig)
    return ModelRig(measurement_rig(rig), how_lm, how_names, card.rig_id == rig.rig_id)


def _clip_ids(ts, split: str, max_clips: int | None) -> list[str]:
    if split not in SPLITS:
        raise EvalError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    if max_clips is not None and max_clips < 1:
        raise EvalError(f"--max-clips must be >= 1, got {max_clips}")
    ids = ts.ids(None if split == "all" else split)
    if not ids:
        have = {}
        for e in ts.manifest:
            have[e.get("split")] = have.get(e.get("split"), 0) + 1
        where = ", ".join(f"{k} {v}" for k, v in sorted(have.items(), key=str)) or "no clips at all"
        raise EvalError(f"{ts.dir}: the set has 0 clips in split '{split}' ({where}); "
                        "choose another --split (e.g. all)")
    return ids[:max_clips] if max_clips else ids


def open_engine(model: str | os.PathLike | None, threads: int = 1):
    """A :class:`StreamingEngine` for a built-in name, ``.onnx`` file or model folder."""
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.models import resolve_model

    path = resolve_model(model)
    if path.suffix.lower() != ".onnx":
        raise ModelError(f"{path}: not an ONNX model (export a training run with "
                         "'anytalk-rt export RUN' and pass the .onnx)")
    return StreamingEngine(path, threads=threads)


def evaluate_model(model: str | os.PathLike | None, data: str | os.PathLike, split: str = "val",
                   max_clips: int | None = None, rig: str | os.PathLike | None = None,
                   threads: int = 1, progress: bool = False,
                   model_rig: str | os.PathLike | None = None,
                   landmark_vertices: str | os.PathLike | None = None) -> dict[str, Any]:
    """Evaluate an exported student on a teacher set; returns the JSON-able report.

    Args:
        model: ``.onnx`` path, a folder holding one, or a built-in name (``default``, ``lowlatency``).
        data: teacher set directory.
        split: ``val``, ``train`` or ``all``.
        max_clips: evaluate only the first N clips of the split (manifest order).
        rig: the set's rig, the teacher is measured on (default: the built-in head for
            ``facecap`` sets); without ``model_rig`` the student is measured there too.
        threads: onnxruntime threads.
        progress: tqdm bar on stderr.
        model_rig: the rig the model's weights are for (retargeted models): the student's
            phonetic checks are measured on it, lip gaps compared in each rig's jaw gaps.
        landmark_vertices: JSON file of ``model_rig``'s 68 landmark vertex ids.

    Raises :class:`EvalError`, :class:`~anytalk_rt.errors.ModelError`,
    :class:`~anytalk_rt.errors.RigError` or the store's ``DatasetError`` (one-line
    messages) on bad input, before any clip is run.
    """
    from tqdm import tqdm

    from anytalk_rt.train_distill.teacher.store import TeacherSet

    if landmark_vertices is not None and model_rig is None:
        raise EvalError("--landmark-vertices gives the landmarks of --model-rig; pass --model-rig CHAR too")
    ts = TeacherSet(data)
    ids = _clip_ids(ts, split, max_clips)
    engine = open_engine(model, threads)
    card = engine.card
    match = match_shapes(card.shape_names, ts.shape_names)
    mr = load_model_rig(model_rig, card, landmark_vertices) if model_rig is not None else None
    rig_obj, rig_note = set_rig(ts.rig_id, rig)
    rl = M.rig_landmarks(rig_obj) if rig_obj is not None else None
    jg_t = M.jaw_gap(rl) if rl is not None else None
    # The student is measured on its own rig (model_rig) or, by shape name, on the set's.
    if mr is not None:
        srl, s_names = M.rig_landmarks(mr.rig), list(card.shape_names)
        jg_s = M.jaw_gap(srl)
    else:
        srl, s_names, jg_s = rl, list(ts.shape_names), jg_t
    weights_ok = match.status != "none"
    student_ok = srl is not None and (mr is not None or weights_ok)
    speech = speech_columns(ts.shape_names)
    shared = np.array([j for j, _ in match.pairs], np.int64)

    engine_of = {e.get("clip_id"): e.get("engine") or e.get("source") or "other" for e in ts.manifest}
    by_engine: dict[str, list[dict]] = {}
    s_reps, t_reps, gaps_s, gaps_t, clips_out = [], [], [], [], []
    fe = fs = 0.0
    nf_feat = 0
    has_feat = False
    w_abs = np.zeros(len(ts.shape_names))
    n_frames = mismatched = 0
    seconds = 0.0
    for cid in tqdm(ids, desc="evaluating", unit="clip", disable=not progress, leave=False):
        c = ts.clip(cid)
        _, w_model, feat = engine.convert(c.audio, c.sample_rate, fps=c.fps)
        n_t = c.weights.shape[0]
        if w_model.shape[0] != n_t:
            mismatched += 1
        n = min(n_t, w_model.shape[0])
        w_t = c.weights[:n]
        w_s = match.to_set_space(w_model[:n])
        n_frames += n
        seconds += c.duration
        row: dict[str, Any] = {"clip_id": cid, "n_frames": n, "duration": round(c.duration, 3)}
        if np.any(c.feat):
            has_feat = True
            d = feat[:n].astype(np.float64) - c.feat[:n]
            fe += float(np.sqrt((d ** 2).sum(-1)).sum())
            fs += float((d ** 2).sum())
            nf_feat += n
        if weights_ok:
            err = np.abs(w_s[:, shared].astype(np.float64) - w_t[:, shared])
            w_abs[shared] += err.sum(0)
            row["weight_mae"] = float(err.mean()) if err.size else None
        t_rep = None
        if rl is not None:
            t_rep = M.phonetic_report(w_t, ts.shape_names, c.phones, c.fps, rl)
            t_reps.append(t_rep)
        if student_ok:
            w_st = w_model[:n] if mr is not None else w_s
            if mr is None and t_rep is not None:  # one rig: the metrics' own relative jerk
                s_rep = M.phonetic_report(w_st, s_names, c.phones, c.fps, srl, reference=w_t)
            else:
                s_rep = M.phonetic_report(w_st, s_names, c.phones, c.fps, srl)
                if t_rep is not None:
                    jerk_in_jaw_gaps(s_rep, t_rep, jg_s, jg_t)
            s_reps.append(s_rep)
            by_engine.setdefault(str(engine_of.get(cid, "other")), []).append(s_rep)
            if t_rep is not None:  # lip gaps in jaw gaps of each rig
                gs = M.inner_lip_gap(srl, M.to_rig_weights(w_st, s_names, srl.rig)) / jg_s
                gt = M.inner_lip_gap(rl, M.to_rig_weights(w_t, ts.shape_names, rl.rig)) / jg_t
                gaps_s.append(gs)
                gaps_t.append(gt)
                row["lip_gap_pearson"] = pearson(gs, gt)
        clips_out.append(row)

    not_measured: list[str] = []
    if rig_note:
        what = ("the teacher's phonetic checks, the jerk ratio and the lip gap" if mr is not None
                else "phonetic checks and lip gap")
        not_measured.append(f"{what}: {rig_note}")
    if not weights_ok and mr is None:
        not_measured.append(
            f"weights, student phonetic checks and lip gap: none of the model's {len(match.model_names)} "
            f"shapes (rig '{card.rig_id}') is among the set's {len(match.set_names)} (rig '{ts.rig_id}'); "
            "pass --model-rig CHAR (the rig the model was made for) to measure them on it, or evaluate "
            "it on a set of its own rig")
    elif not weights_ok:
        not_measured.append(
            f"weights: none of the model's {len(match.model_names)} shapes (rig '{card.rig_id}') is among "
            f"the set's {len(match.set_names)} (rig '{ts.rig_id}'); its phonetic checks and lip gap are "
            f"measured on its own rig '{mr.rig.rig_id}'")
    elif match.status == "partial":
        not_measured.append(f"{len(match.unmatched_model)} of the model's shapes are not in the set and "
                            f"are ignored: {', '.join(match.unmatched_model[:8])}"
                            + (" ..." if len(match.unmatched_model) > 8 else ""))
    if not has_feat:
        not_measured.append("features: the set stores no talk-landmark features (all zero)")

    report: dict[str, Any] = {
        "model": str(engine.model_path), "model_rig_id": card.rig_id, "lookahead_ms": card.lookahead_ms,
        "data": str(ts.dir), "set_rig_id": ts.rig_id, "split": split, "n_clips": len(ids),
        "n_frames": n_frames, "seconds": round(seconds, 3), "fps": ts.fps,
        "frame_alignment": {"grid": f"frame i at i/{ts.fps:g} s (teacher's)",
                            "clips_with_length_mismatch": mismatched},
        "shapes": match.to_dict(),
        "measured_on": {"student": (mr.rig.rig_id if mr is not None else
                                    (rl.rig.rig_id if rl is not None and weights_ok else None)),
                        "teacher": rl.rig.rig_id if rl is not None else None,
                        "lip_gap_unit": "jaw gap of each rig (inner-lip gap at jawOpen = 1)"},
        "model_rig": mr.to_dict() if mr is not None else None,
        "student": None, "teacher": None, "lip_gap": None,
        "features": None, "weights": None, "not_measured": not_measured, "clips": clips_out,
    }
    if t_reps:
        report["teacher"] = M.merge_reports(t_reps)
    if s_reps:
        report["student"] = M.merge_reports(s_reps)
        report["student_by_engine"] = {e: engine_summary(reps) for e, reps in sorted(by_engine.items())}
    if gaps_s:
        gs, gt = np.concatenate(gaps_s), np.concatenate(gaps_t)
        lag, r_lag = best_lag(gaps_s, gaps_t)
        report["lip_gap"] = {"pearson": pearson(gs, gt), "mae_rel": float(np.abs(gs - gt).mean()),
                             "best_lag_frames": lag, "pearson_at_best_lag": r_lag,
                             "student_max_rel": float(gs.max()), "teacher_max_rel": float(gt.max()),
                             "student_jaw_gap": jg_s, "teacher_jaw_gap": jg_t}
    if has_feat:
        report["features"] = {"feat_error": fe / max(nf_feat * 14, 1),
                              "feat_rmse": math.sqrt(fs / max(nf_feat * 28, 1))}
    if weights_ok and n_frames:
        per = w_abs[shared] / n_frames
        sp = speech[shared]
        report["weights"] = {
            "mae": float(per.mean()), "mae_speech": float(per[sp].mean()) if sp.any() else None,
            "per_shape": {ts.shape_names[j]: round(float(v), 5) for j, v in zip(shared, per)}}
    return report


def stillness(model: str | os.PathLike | None, audio: np.ndarray, sample_rate: int,
              rig: str | os.PathLike | None = None, fps: float = float(FPS)) -> dict[str, Any]:
    """How still and closed a model's mouth stays on a clip without speech (noise, silence).

    Returns ``max_gap_rel`` (largest inner-lip gap / jaw gap), ``max_speed`` (fastest weight
    change, units/s), the fraction of frames that pass the silence check of
    :mod:`metrics` (gap <= 0.10 jaw gap and speed <= 0.5 units/s) and the busiest shape.
    """
    engine = open_engine(model)
    names = list(engine.card.shape_names)
    rig_obj, note = set_rig(engine.card.rig_id, rig)
    if rig_obj is None:
        raise EvalError(f"cannot measure the lip gap: {note}")
    rl = M.rig_landmarks(rig_obj)
    _, w, _ = engine.convert(audio, int(sample_rate), fps=fps)
    jg = M.jaw_gap(rl)
    gap = M.inner_lip_gap(rl, M.to_rig_weights(w, names, rl.rig)) / jg
    speed = np.zeros_like(w)
    if w.shape[0] > 1:
        speed[1:] = np.abs(np.diff(w.astype(np.float64), axis=0)) * fps
    per_frame = speed.max(axis=1)
    ok = (gap <= M.CLOSED_FRACTION) & (per_frame <= M.STILL_SPEED)
    return {"n_frames": int(w.shape[0]), "max_gap_rel": float(gap.max()), "mean_gap_rel": float(gap.mean()),
            "max_speed": float(per_frame.max()), "still_fraction": float(ok.mean()),
            "busiest_shape": names[int(speed.max(axis=0).argmax())], "max_weight": float(w.max())}


def path_for_report(out: str | os.PathLike) -> Path:
    """Check an ``--out`` path before the evaluation runs (its folder must exist)."""
    p = Path(out)
    if p.is_dir():
        raise EvalError(f"{p}: --out is a folder; give a file name such as {p / 'report.json'}")
    if not p.parent.is_dir():
        raise EvalError(f"{p.parent}: folder for --out does not exist; create it first")
    return p
