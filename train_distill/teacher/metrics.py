"""Phonetic checks of a mouth animation: closure on p/b/m, opening on vowels, stillness in silence.

No SyncNet weights exist offline, so lip-sync quality is measured with phonetic proxies
on the rig itself (shared by ``anytalk-rt teacher info`` and training validation).
Everything is measured with the rig's inner-lip landmarks (iBUG 62 upper centre,
66 lower centre) in units of the neutral mouth width, relative to ``jaw_gap`` = the
inner-lip gap at ``jawOpen = 1``, so the same thresholds hold on any rig:

* **closure** — a P/B/M segment passes when the gap at its midpoint frame is
  ``<= CLOSED_FRACTION (0.10) * jaw_gap`` (DESIGN/ARCHITECTURE definition of closed).
* **opening** — an open-vowel segment (AA AE AH AO) at least ``MIN_VOWEL_S`` (50 ms)
  long passes when its midpoint gap is ``>= OPEN_FRACTION (0.25) * jaw_gap``:
  a quarter of the jaw's full range, clearly visible and well above the closed bound.
* **rounding** (report only) — the mouth width (48-54) at the midpoints of rounded
  vowels (UW UH OW OY W) relative to the neutral width, next to the same figure for
  the other vowels; rounding should narrow the mouth.
* **silence stillness** — frames inside silences of at least 200 ms and at least 50 ms
  away from any speech phone pass when the gap is ``<= 0.10 * jaw_gap`` *and* no
  weight moves faster than ``STILL_SPEED`` (0.5 weight units per second).
* **jerk** — mean absolute third difference of the inner-lip gap (mouth widths / s^3)
  and of the mouth weights (units / s^3); given a reference animation (the teacher)
  the ratio to the reference's jerk is reported too.

Weights may be for any rig: they are matched to ``rig``'s shapes by ARKit spelling,
shapes the rig lacks are ignored, and only the rig's landmarks are used.
Every figure comes with its counts so reports over many clips merge exactly
(:func:`merge_reports`).
"""
from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from anytalk_rt.arkit import reorder_to
from anytalk_rt.errors import RigError
from anytalk_rt.train_distill.teacher.speech.phones import (BILABIAL, SCORED_OPEN_VOWELS, SCORED_ROUNDED, VOWELS,
                                                          is_silence_label)

CLOSED_FRACTION = 0.10
OPEN_FRACTION = 0.25
MIN_VOWEL_S = 0.05
MIN_SILENCE_S = 0.20
SILENCE_MARGIN_S = 0.05
#: Fastest weight change (units/s) still counted as "not moving" in silence.
STILL_SPEED = 0.5
INNER_UPPER, INNER_LOWER = 62, 66


def rig_landmarks(rig):
    """RigLandmarks for a Rig (cached on the rig object) or pass a RigLandmarks through."""
    from anytalk_rt.landmarks import RigLandmarks

    if isinstance(rig, RigLandmarks):
        return rig
    rl = getattr(rig, "_anytalk_metrics_rl", None)
    if rl is None:
        rl = RigLandmarks(rig)
        try:
            rig._anytalk_metrics_rl = rl
        except AttributeError:  # pragma: no cover - slotted objects
            pass
    return rl


def to_rig_weights(weights: np.ndarray, shape_names: Sequence[str], rig) -> np.ndarray:
    """(F,N) weights named ``shape_names`` -> (F, rig.n_shapes) columns of ``rig`` (missing = 0)."""
    w = np.asarray(weights, np.float64)
    if w.ndim != 2 or w.shape[1] != len(shape_names):
        raise RigError(f"weights have shape {w.shape} for {len(shape_names)} shape names")
    names = list(rig.names)
    if list(shape_names) == names:
        return w
    idx = reorder_to(list(shape_names), names)
    out = np.zeros((w.shape[0], len(names)))
    for j, i in enumerate(idx):
        if i is not None:
            out[:, j] = w[:, i]
    return out


def inner_lip_gap(rl, w_rig: np.ndarray) -> np.ndarray:
    """(F,) inner-lip gap (62 -> 66, positive = open) in mouth widths for rig-ordered weights."""
    if hasattr(rl, "inner_lip_gap"):
        return np.asarray(rl.inner_lip_gap(w_rig), np.float64)
    p = rl.landmarks_px(w_rig)  # older core without the helper: same definition
    return (p[:, INNER_LOWER, 1] - p[:, INNER_UPPER, 1]) / rl.width_px


def mouth_width(rl, w_rig: np.ndarray) -> np.ndarray:
    """(F,) outer mouth-corner distance (48-54) in neutral mouth widths."""
    p = rl.landmarks_px(w_rig)
    return np.hypot(*(p[:, 54] - p[:, 48]).T) / rl.width_px


def jaw_gap(rig) -> float:
    """Inner-lip gap at jawOpen = 1 (or the first mouth-opening shape when there is no jawOpen)."""
    rl = rig_landmarks(rig)
    r = rl.rig
    cov = r.arkit_coverage()
    idx = cov.get("jawOpen")
    if idx is None:
        opening = r.opening_shapes()
        if not opening:
            raise RigError(f"{r.source or r.rig_id}: rig has no mouth-opening shape; "
                           "phonetic checks need jawOpen or mouthLowerDown*")
        idx = opening[0]
    w = np.zeros((2, r.n_shapes))
    w[1, idx] = 1.0
    g = inner_lip_gap(rl, w)
    return float(g[1] - g[0]) if g[1] - g[0] > 1e-9 else float(abs(g[1]) + 1e-9)


def _frame_labels(phones: Sequence[tuple[str, float, float]], n: int, fps: float) -> np.ndarray:
    """Per-frame phone label; frames not covered by any segment are silence."""
    lab = np.full(n, "sil", dtype=object)
    t = np.arange(n) / fps
    for p, s, e in phones:
        lab[(t >= s) & (t < e)] = "sil" if is_silence_label(p) else p
    return lab


def _midframe(s: float, e: float, fps: float, n: int) -> int:
    return int(min(max(round(0.5 * (s + e) * fps), 0), n - 1))


def _frac(k: int, n: int) -> float | None:
    return (k / n) if n else None


def phonetic_report(weights: np.ndarray, shape_names: Sequence[str],
                    phones: Sequence[tuple[str, float, float]], fps: float, rig,
                    reference: np.ndarray | None = None) -> dict[str, Any]:
    """Phonetic checks of one animation (see the module docstring for definitions).

    Args:
        weights: (F,N) blendshape weights at ``fps``, columns named ``shape_names``.
        phones: phone segments ``(label, start_s, end_s)`` (ARPABET, ``sil`` for silence).
        rig: the :class:`~anytalk_rt.rig.Rig` (or its ``RigLandmarks``) to measure on.
        reference: optional (F',N) teacher weights (same names/fps) for relative jerk.

    Returns a dict with ``closure``, ``opening``, ``rounding``, ``silence`` and ``jerk``
    sections, each holding counts and fractions (``None`` when nothing was measured).
    """
    rl = rig_landmarks(rig)
    w = to_rig_weights(weights, shape_names, rl.rig)
    n = w.shape[0]
    jg = jaw_gap(rl)
    out: dict[str, Any] = {"jaw_gap": jg, "n_frames": n, "fps": fps}
    if n == 0:
        return out | _empty_sections()
    gap = inner_lip_gap(rl, w)
    width = mouth_width(rl, w)
    base_width = float(mouth_width(rl, np.zeros((1, w.shape[1])))[0])
    closed_thr, open_thr = CLOSED_FRACTION * jg, OPEN_FRACTION * jg
    bil = [(s, e) for p, s, e in phones if p in BILABIAL]
    bil_gaps = [gap[_midframe(s, e, fps, n)] for s, e in bil]
    out["closure"] = {"n": len(bil), "pass": int(sum(g <= closed_thr for g in bil_gaps)),
                      "mean_gap_rel": float(np.mean(bil_gaps) / jg) if bil_gaps else None}
    ov = [(s, e) for p, s, e in phones if p in SCORED_OPEN_VOWELS and e - s >= MIN_VOWEL_S]
    ov_gaps = [gap[_midframe(s, e, fps, n)] for s, e in ov]
    out["opening"] = {"n": len(ov), "pass": int(sum(g >= open_thr for g in ov_gaps)),
                      "mean_gap_rel": float(np.mean(ov_gaps) / jg) if ov_gaps else None}
    rw = [width[_midframe(s, e, fps, n)] / base_width for p, s, e in phones if p in SCORED_ROUNDED]
    ow = [width[_midframe(s, e, fps, n)] / base_width for p, s, e in phones
          if p in VOWELS and p not in SCORED_ROUNDED]
    out["rounding"] = {"n": len(rw), "width_sum": float(np.sum(rw)),
                       "n_other": len(ow), "width_other_sum": float(np.sum(ow))}
    out["silence"] = _silence(w, gap, phones, fps, closed_thr)
    out["jerk"] = _jerk(w, gap, rl, fps, reference, shape_names)
    _finish(out)
    return out


def _silence(w: np.ndarray, gap: np.ndarray, phones, fps: float, closed_thr: float) -> dict:
    n = w.shape[0]
    lab = _frame_labels(phones, n, fps)
    sil = np.array([is_silence_label(x) for x in lab])
    # Runs of silence >= MIN_SILENCE_S, trimmed by SILENCE_MARGIN_S on sides that touch speech.
    use = np.zeros(n, bool)
    margin = int(round(SILENCE_MARGIN_S * fps))
    i = 0
    while i < n:
        if not sil[i]:
            i += 1
            continue
        j = i
        while j < n and sil[j]:
            j += 1
        if (j - i) / fps >= MIN_SILENCE_S:
            a = i + (margin if i > 0 else 0)
            b = j - (margin if j < n else 0)
            use[a:max(a, b)] = True
        i = j
    speed = np.zeros(n)
    if n > 1:
        speed[1:] = np.abs(np.diff(w, axis=0)).max(axis=1) * fps
        speed[0] = speed[1]
    ok = (gap <= closed_thr) & (speed <= STILL_SPEED)
    return {"n": int(use.sum()), "pass": int((ok & use).sum()),
            "max_speed": float(speed[use].max()) if use.any() else None}


def _jerk(w: np.ndarray, gap: np.ndarray, rl, fps: float, reference, shape_names) -> dict:
    mask = rl.rig.speech_mask()

    def j3(x: np.ndarray) -> tuple[float, int]:
        if x.shape[0] < 4:
            return 0.0, 0
        d = np.abs(np.diff(x, n=3, axis=0)) * fps ** 3
        return float(d.sum()), int(d.size)

    gs, gn = j3(gap)
    ws, wn = j3(w[:, mask])
    out = {"gap_sum": gs, "gap_n": gn, "weights_sum": ws, "weights_n": wn}
    if reference is not None:
        wr = to_rig_weights(reference, shape_names, rl.rig)
        rs, rn = j3(inner_lip_gap(rl, wr))
        out["ref_gap_sum"], out["ref_gap_n"] = rs, rn
    return out


def _empty_sections() -> dict:
    return {"closure": {"n": 0, "pass": 0}, "opening": {"n": 0, "pass": 0},
            "rounding": {"n": 0, "width_sum": 0.0, "n_other": 0, "width_other_sum": 0.0},
            "silence": {"n": 0, "pass": 0}, "jerk": {"gap_sum": 0.0, "gap_n": 0,
                                                     "weights_sum": 0.0, "weights_n": 0}}


def _finish(r: dict) -> None:
    """Derive fractions/means from the counts (in place)."""
    for k in ("closure", "opening", "silence"):
        r[k]["fraction"] = _frac(r[k]["pass"], r[k]["n"])
    ro = r["rounding"]
    ro["mean_width"] = ro["width_sum"] / ro["n"] if ro["n"] else None
    ro["mean_width_other"] = ro["width_other_sum"] / ro["n_other"] if ro["n_other"] else None
    ro["narrowing"] = (1 - ro["mean_width"] / ro["mean_width_other"]
                       if ro["mean_width"] is not None and ro["mean_width_other"] else None)
    j = r["jerk"]
    j["lip_gap"] = j["gap_sum"] / j["gap_n"] if j["gap_n"] else None
    j["weights"] = j["weights_sum"] / j["weights_n"] if j["weights_n"] else None
    if j.get("ref_gap_n"):
        ref = j["ref_gap_sum"] / j["ref_gap_n"]
        j["relative_to_reference"] = j["lip_gap"] / ref if ref > 0 and j["lip_gap"] is not None else None


def merge_reports(reports: Iterable[dict]) -> dict[str, Any]:
    """Sum the counts of many :func:`phonetic_report` results into one report."""
    reports = list(reports)
    out = _empty_sections()
    out["n_frames"] = 0
    out["jaw_gap"] = reports[0]["jaw_gap"] if reports else None
    has_ref = False
    for r in reports:
        out["n_frames"] += r.get("n_frames", 0)
        for k in ("closure", "opening", "silence"):
            out[k]["n"] += r[k]["n"]
            out[k]["pass"] += r[k]["pass"]
        for k in ("n", "width_sum", "n_other", "width_other_sum"):
            out["rounding"][k] += r["rounding"][k]
        for k in ("gap_sum", "gap_n", "weights_sum", "weights_n"):
            out["jerk"][k] += r["jerk"][k]
        if "ref_gap_n" in r["jerk"]:
            has_ref = True
            out["jerk"]["ref_gap_sum"] = out["jerk"].get("ref_gap_sum", 0.0) + r["jerk"]["ref_gap_sum"]
            out["jerk"]["ref_gap_n"] = out["jerk"].get("ref_gap_n", 0) + r["jerk"]["ref_gap_n"]
    if not has_ref:
        out["jerk"].pop("ref_gap_sum", None)
    out["fps"] = reports[0]["fps"] if reports else None
    _finish(out)
    return out


def summary_lines(r: dict) -> list[str]:
    """Human-readable lines for a (merged) report."""
    def pct(sec: str) -> str:
        f = r[sec].get("fraction")
        return f"{100 * f:.1f}% ({r[sec]['pass']}/{r[sec]['n']})" if f is not None else "n/a (0)"

    lines = [f"closure on P/B/M (gap <= {CLOSED_FRACTION:.2f} jaw gap): {pct('closure')}",
             f"opening on AA/AE/AH/AO >= {int(MIN_VOWEL_S * 1000)} ms (gap >= "
             f"{OPEN_FRACTION:.2f} jaw gap): {pct('opening')}",
             f"silence stillness (closed, < {STILL_SPEED} units/s): {pct('silence')}"]
    ro = r["rounding"]
    if ro.get("mean_width") is not None and ro.get("mean_width_other") is not None:
        lines.append(f"rounding: mouth width {ro['mean_width']:.3f} on rounded vowels vs "
                     f"{ro['mean_width_other']:.3f} on others (narrowing {100 * ro['narrowing']:.1f}%, "
                     f"n={ro['n']})")
    j = r["jerk"]
    if j.get("lip_gap") is not None:
        s = f"jerk: lip gap {j['lip_gap']:.1f} widths/s^3, weights {j['weights']:.1f} units/s^3"
        if j.get("relative_to_reference") is not None:
            s += f", {j['relative_to_reference']:.2f}x the reference"
        lines.append(s)
    return lines
