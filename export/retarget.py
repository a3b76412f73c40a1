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
   Audio2Feat predicts from the same clips' audio, clean and through the run's own
   training augmentation (``augmented_passes``), each paired with the same solved weights
   and (``imitate_run``) once more with the run's own output moved onto the rig. Weight
   loss plus a landmark loss through the rig's linear landmark model and the cues of
   :class:`RetargetConfig`, under a time budget, with a progress bar.
5. **Export.** The run's Audio2Feat (frozen, unchanged) plus the new Feat2BS is saved as
   a run (``MODEL_DIR/run/checkpoint.pt``) and exported with
   :func:`anytalk_rt.export.onnx_export.export_run` to ``MODEL_DIR/model.onnx`` +
   ``model.json`` (card with the rig's own shape names and ``rig_id``), verified by its
   streaming parity check. ``MODEL_DIR/retarget_report.json`` holds the report.

Steps 2-3 live in :mod:`~anytalk_rt.export.retarget_solve`, step 4 in
:mod:`~anytalk_rt.export.retarget_fit`, the options in
:mod:`~anytalk_rt.export.retarget_config`; this module checks the inputs, runs the steps
and writes the model folder.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from anytalk_rt.errors import ModelError, RigError
from anytalk_rt.export.retarget_config import RetargetConfig
from anytalk_rt.export.retarget_fit import fit_feat2bs, predict_features, run_augmenter
from anytalk_rt.export.retarget_solve import imitation_targets, run_rig_landmarks, solve_report, solve_set
from anytalk_rt.landmarks import RigLandmarks
from anytalk_rt.rig import Rig
from anytalk_rt.train_distill.teacher.rig_checks import check_rig, ensure_landmarks, solve_mask


@dataclass
class RetargetResult:
    """What :func:`retarget` wrote and measured."""

    out_dir: Path
    onnx_path: Path
    report: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)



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
    source, source_extra = load_source_run(run)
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

    report["imitates_run"] = False
    if cfg.audio_pass:
        t0 = time.perf_counter()
        run_rl = run_rig_landmarks(source) if cfg.imitate_run else None
        solved.pred_feats, solved.pred_gates, run_w = predict_features(source, ts, solved.ids, progress)
        if run_rl is not None:
            solved.pred_targets = imitation_targets(run_rl, rl, mask, run_w)
        augment = run_augmenter(source_extra.get("train_config")) if cfg.augmented_passes else None
        for k in range(cfg.augmented_passes if augment is not None else 0):
            feats, gates, run_w = predict_features(source, ts, solved.ids, progress, augment, seed=(cfg.seed, k))
            solved.aug_feats.append(feats)
            solved.aug_gates.append(gates)
            if run_rl is not None:
                solved.aug_targets.append(imitation_targets(run_rl, rl, mask, run_w))
        report["imitates_run"] = run_rl is not None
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
                    {"retargeted_from": str(run), "source_commit": source_extra.get("commit", "unknown"),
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
