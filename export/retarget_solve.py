"""Retarget steps 2-3: solve a teacher set's features on a new rig and report what the rig can do.

Every clip's teacher features are solved with the core solver
(:func:`anytalk_rt.solver.solve_features`) over the rig's speech shapes only. The solver's
unit is scaled with the rig's mouth (:func:`solver_config`) so that the paper's loss weights
mean the same on a face that fills the frame and on a full-body mesh where the mouth is tiny.
:func:`solve_report` lists unused shapes, landmark residuals and the phonetic checks, and
flags a rig whose lips cannot close or open. Overview: :mod:`anytalk_rt.export.retarget`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from anytalk_rt.landmarks import TALK_LANDMARKS, RigLandmarks
from anytalk_rt.rig import Rig
from anytalk_rt.train_distill.teacher.rig_checks import measurement_rig
from anytalk_rt.train_distill.teacher.speech.phones import BILABIAL

#: A solved rig whose bilabial closure rate is below this is flagged "lips do not close".
CLOSURE_FLAG = 0.90
#: ... and one whose open-vowel opening rate is below this "mouth does not open".
OPENING_FLAG = 0.90
#: A solved shape whose weight never exceeds this is reported as unused.
UNUSED_BELOW = 0.02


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
    """Phonetic reports of the set's own ``weights_resolved`` on its (built-in) rig."""
    pred_feats: list[np.ndarray] = field(default_factory=list)
    """Audio2Feat's features of each clip's audio (empty without the audio pass)."""
    pred_gates: list[np.ndarray] = field(default_factory=list)
    """Audio2Feat's speech gate (F,) of each clip's audio (empty without the audio pass)."""
    aug_feats: list[list[np.ndarray]] = field(default_factory=list)
    """Per augmented pass, Audio2Feat's features of each clip's audio through the run's own
    augmentation (empty without augmented passes)."""
    aug_gates: list[list[np.ndarray]] = field(default_factory=list)
    """Per augmented pass, the speech gate of each clip (empty without them)."""
    pred_targets: list[np.ndarray] = field(default_factory=list)
    """Imitation targets of the audio pass (:attr:`RetargetConfig.imitate_run`): the run's
    own output on each clip's audio, as talk-landmark motion of the run's rig, solved on
    this rig (empty without imitation)."""
    aug_targets: list[list[np.ndarray]] = field(default_factory=list)
    """The same per augmented pass (empty without imitation)."""



def solver_config(rl: RigLandmarks):
    """Paper solver options with the unit scaled to this rig's mouth (see module doc)."""
    from anytalk_rt.builtin import builtin_rig
    from anytalk_rt.solver_config import SolverConfig

    ref = RigLandmarks(builtin_rig())
    ref_mouth = ref.width_px / float(max(ref.camera.width, ref.camera.height))
    # unit_px = pixels per unit such that the mouth spans as many units as facecap's does.
    return SolverConfig(unit_px=rl.width_px / ref_mouth, sigma=0.0)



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


def run_rig_landmarks(source) -> RigLandmarks | None:
    """The landmark model of the rig the run was trained on, when this installation has it
    (the built-in head, with the run's shapes in its order); else None."""
    from anytalk_rt.builtin import builtin_rig

    rig = builtin_rig()
    if source.cfg.rig_id != rig.rig_id or list(source.cfg.shape_names) != list(rig.names):
        return None
    return RigLandmarks(rig)


def imitation_targets(run_rl: RigLandmarks, rl: RigLandmarks, mask: np.ndarray,
                      run_weights: Sequence[np.ndarray]) -> list[np.ndarray]:
    """The run's output weights per clip (on its rig ``run_rl``) as talk-landmark motion,
    solved on the new rig ``rl`` (speech shapes ``mask``) like the teacher's features."""
    from anytalk_rt.solver import solve_features

    cfg = solver_config(rl)
    return [solve_features(rl, run_rl.features(np.asarray(w, np.float64)), cfg, mask=mask)
            .raw_weights.astype(np.float32) for w in run_weights]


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
            if p in BILABIAL:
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

