"""The arithmetic and text of an evaluation report: shape matching, correlations, summaries.

:func:`~anytalk_rt.train_distill.student.evaluate.evaluate_model` runs the model over the
set and fills the report with these; :func:`report_lines` prints it as a table.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from anytalk_rt.train_distill.teacher import metrics as M

#: Lags (frames) searched for the best lip-gap correlation.
MAX_LAG = 10


@dataclass
class ShapeMatch:
    """How a model's output columns map onto a teacher set's shapes (by ARKit spelling)."""

    model_names: list[str]
    set_names: list[str]
    pairs: list[tuple[int, int]] = field(default_factory=list)
    """(set column, model column) for every shared shape."""

    @property
    def status(self) -> str:
        """``all`` (every model shape found in the set), ``partial`` or ``none``."""
        if not self.pairs:
            return "none"
        return "all" if len(self.pairs) == len(self.model_names) else "partial"

    @property
    def unmatched_model(self) -> list[str]:
        """Model shapes the set does not have."""
        used = {i for _, i in self.pairs}
        return [n for i, n in enumerate(self.model_names) if i not in used]

    def to_set_space(self, w: np.ndarray) -> np.ndarray:
        """(F, n_model) model weights -> (F, n_set) columns of the set (unshared shapes = 0)."""
        out = np.zeros((w.shape[0], len(self.set_names)), np.float32)
        for j, i in self.pairs:
            out[:, j] = w[:, i]
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON summary (counts, status, model shapes the set lacks)."""
        return {"model": len(self.model_names), "set": len(self.set_names), "shared": len(self.pairs),
                "status": self.status, "unmatched_model": self.unmatched_model}


def match_shapes(model_names: Sequence[str], set_names: Sequence[str]) -> ShapeMatch:
    """Pair the model's shape names with the set's, ignoring ARKit spelling (case, side suffix)."""
    from anytalk_rt.arkit import reorder_to

    idx = reorder_to(list(model_names), list(set_names))
    pairs = [(j, i) for j, i in enumerate(idx) if i is not None]
    return ShapeMatch(list(model_names), list(set_names), pairs)


def pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation of two equal-length series; None when either is constant or short."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.size < 2 or a.size != b.size:
        return None
    da, db = a - a.mean(), b - b.mean()
    den = math.sqrt(float((da * da).sum()) * float((db * db).sum()))
    if not den > 1e-12:
        return None
    return float(min(1.0, max(-1.0, float((da * db).sum()) / den)))


def best_lag(student: Sequence[np.ndarray], teacher: Sequence[np.ndarray],
             max_lag: int = MAX_LAG) -> tuple[int | None, float | None]:
    """Lag k (frames) maximising corr(student[t + k], teacher[t]) within clips; positive = late."""
    best: tuple[int | None, float | None] = (None, None)
    for k in range(-max_lag, max_lag + 1):
        xs, ys = [], []
        for s, t in zip(student, teacher):
            n = min(len(s), len(t))
            if n - abs(k) < 2:
                continue
            xs.append(s[max(k, 0):n + min(k, 0)])
            ys.append(t[max(-k, 0):n - max(k, 0)])
        if not xs:
            continue
        r = pearson(np.concatenate(xs), np.concatenate(ys))
        if r is not None and (best[1] is None or r > best[1] + 1e-12):
            best = (k, r)
    return best


def speech_columns(names: Sequence[str]) -> np.ndarray:
    """Boolean mask of the mouth/jaw/cheek shapes among ``names`` (ARKit spelling ignored)."""
    from anytalk_rt.arkit import SPEECH_SHAPES, canonical_key

    keys = {canonical_key(n) for n in SPEECH_SHAPES}
    return np.array([canonical_key(n) in keys for n in names], bool)


def jerk_in_jaw_gaps(rep: dict, ref: dict, jg: float, jg_ref: float) -> None:
    """Give ``rep`` (a student report on its rig) the teacher's lip-gap jerk of ``ref`` (another
    rig) as its reference, converted so that their ratio is in jaw gaps of each rig (in place)."""
    rep["jerk"]["ref_gap_sum"] = ref["jerk"]["gap_sum"] * jg / jg_ref
    rep["jerk"]["ref_gap_n"] = ref["jerk"]["gap_n"]


def _pct(sec: dict | None) -> str:
    if not sec or sec.get("fraction") is None:
        return "n/a"
    return f"{100 * sec['fraction']:.1f}% ({sec['pass']}/{sec['n']})"


def _frac_txt(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _num(x: float | None, fmt: str = "{:.3f}") -> str:
    return "n/a" if x is None else fmt.format(x)


def engine_summary(reps: list[dict]) -> dict[str, Any]:
    """Clip count and the four phonetic figures of one engine's (TTS or corpus) clips."""
    m = M.merge_reports(reps)
    return {"clips": len(reps), **{k: m[k]["fraction"] for k in ("closure", "opening", "silence")},
            "jerk_vs_teacher": m["jerk"].get("relative_to_reference")}


def report_lines(r: dict[str, Any]) -> list[str]:
    """A readable table of an :func:`evaluate_model` report (student vs teacher)."""
    lines = [f"model {r['model']} (rig {r['model_rig_id']}, lookahead {r['lookahead_ms']:g} ms)",
             f"set   {r['data']} (rig {r['set_rig_id']}), split {r['split']}: {r['n_clips']} clips, "
             f"{r['n_frames']} frames, {r['seconds']:.1f} s at {r['fps']:g} fps",
             f"shapes: {r['shapes']['shared']} of the model's {r['shapes']['model']} shared with the set "
             f"({r['shapes']['status']})"]
    mr = r.get("model_rig")
    if mr:
        lines.append(f"student measured on the model's rig {mr['rig_id']} ({mr['source']}; names {mr['names']}, "
                     f"landmarks {mr['landmarks']}), teacher on the set's rig "
                     f"{(r.get('measured_on') or {}).get('teacher') or 'n/a'}; lip gaps in each rig's jaw gap")
    s, t = r.get("student") or {}, r.get("teacher") or {}
    lg = r.get("lip_gap") or {}

    def narrowing(x: dict) -> str:
        v = (x.get("rounding") or {}).get("narrowing")
        return "n/a" if v is None else f"{100 * v:.1f}%"

    def jerk(x: dict, ref: bool) -> str:
        j = x.get("jerk") or {}
        return "1.00x" if ref and j else _num(j.get("relative_to_reference"), "{:.2f}x")

    rows = [("closure on P/B/M", _pct(s.get("closure")), _pct(t.get("closure"))),
            ("opening on AA/AE/AH/AO", _pct(s.get("opening")), _pct(t.get("opening"))),
            ("silence stillness", _pct(s.get("silence")), _pct(t.get("silence"))),
            ("rounding narrowing", narrowing(s), narrowing(t)),
            ("lip-gap jerk vs teacher", jerk(s, False), jerk(t, True)),
            ("lip-gap correlation", _num(lg.get("pearson")), "1.000" if lg else "n/a")]
    w0 = max(len(a) for a, _, _ in rows)
    w1 = max(12, *(len(b) for _, b, _ in rows))
    lines.append(f"  {'':{w0}}  {'student':>{w1}}  teacher")
    lines += [f"  {a:{w0}}  {b:>{w1}}  {c}" for a, b, c in rows]
    by = r.get("student_by_engine") or {}
    if len(by) > 1 or (by and r["split"] != "val"):  # which voices pass and which do not
        for eng, x in by.items():
            lines.append(f"  {eng}: {x['clips']} clips, closure {_frac_txt(x['closure'])}, opening "
                         f"{_frac_txt(x['opening'])}, silence {_frac_txt(x['silence'])}, jerk "
                         + _num(x["jerk_vs_teacher"], "{:.2f}x"))
    if lg:
        lines.append(f"lip gap: mean error {100 * lg['mae_rel']:.1f}% of the jaw gap, best lag "
                     f"{lg['best_lag_frames']:+d} frames (r {lg['pearson_at_best_lag']:.3f})"
                     if lg.get("best_lag_frames") is not None else
                     f"lip gap: mean error {100 * lg['mae_rel']:.1f}% of the jaw gap")
    f = r.get("features")
    if f:
        lines.append(f"features: error {f['feat_error']:.4f}, RMSE {f['feat_rmse']:.4f} mouth widths")
    w = r.get("weights")
    if w:
        lines.append(f"weights: MAE {w['mae']:.4f} on {r['shapes']['shared']} shared shapes"
                     + (f", {w['mae_speech']:.4f} on the mouth/jaw shapes" if w.get("mae_speech") is not None
                        else ""))
    for note in r.get("not_measured", []):
        lines.append(f"not measured: {note}")
    if r["frame_alignment"]["clips_with_length_mismatch"]:
        lines.append(f"warning: {r['frame_alignment']['clips_with_length_mismatch']} clips had a frame count "
                     "different from the teacher's (compared on the common frames)")
    return lines
