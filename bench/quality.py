"""``anytalk-rt bench quality``: lips on real recorded speech, models beside two baselines.

The clips (:mod:`anytalk_rt.bench.quality_sources`, listed in ``docs/SOURCES.md``) are
written as WAV + TXT pairs and forced-aligned with the project's aligner into a teacher
set (``build_aligned_set``, what ``anytalk-rt teacher build --source align`` runs), cached
under ``--work`` and resumed. Every animator — the shipped models, any ``--model``, the
loudness jaw and pylipsync (:mod:`~anytalk_rt.bench.quality_baselines`) — runs on the
set's stored 16 kHz audio and is scored against the teacher with the project's checks
(:func:`metrics.phonetic_report`, merged with :func:`metrics.merge_reports`):

* closure on P/B/M, opening on open vowels, stillness in silence, jerk relative to the
  teacher's (all as in :mod:`anytalk_rt.train_distill.teacher.metrics`);
* rounding: the fraction of rounded vowels (UW UH OW OY W) where the teacher narrows the
  mouth below neutral and the animator narrows it by at least half as much
  (:func:`rounding_vs_teacher`), beside the metrics' mean narrowing;
* lip-gap correlation: Pearson over all frames of the inner-lip gap in jaw gaps
  (:func:`eval_report.pearson`), animator vs teacher.

``--levels`` reruns every animator with each clip's speech scaled to -42, -24 and -6
dBFS RMS (over the aligned speech phones; samples clipped to +-1). Measuring only: the
clips are never used to train or tune anything.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from anytalk_rt.errors import AnyTalkError

LEVELS_DBFS = (-42.0, -24.0, -6.0)
BUILTIN_MODELS = ("default", "lowlatency")
#: A rounded vowel passes when the animator narrows the mouth by >= this share of the teacher.
ROUNDING_SHARE = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bench quality``."""
    from anytalk_rt.bench.quality_sources import SOURCES

    parser.add_argument("--model", action="append", default=None, metavar="M",
                        help="model to measure (built-in name, .onnx or folder; repeatable; "
                             "default: default and lowlatency)")
    parser.add_argument("--sources", default=",".join(SOURCES),
                        help=f"comma-separated clip sources (default: {','.join(SOURCES)})")
    parser.add_argument("--archives", default=None, metavar="DIR",
                        help="folder holding pip-downloaded sdists (pocketsphinx test speech; "
                             "default: WORK/archives)")
    parser.add_argument("--work", default=None, metavar="DIR",
                        help="cache of the corpus and the aligned teacher set "
                             "(default: $ANYTALK_CACHE/bench-quality, ~/.cache/anytalk-rt/bench-quality)")
    parser.add_argument("--max-clips", type=int, default=None, help="use only the first N clips")
    parser.add_argument("--levels", action="store_true",
                        help="also run with speech at -42, -24 and -6 dBFS")
    parser.add_argument("--under", default="", metavar="NOISES",
                        help="also run with each of these bench noises under the speech, e.g. "
                             "music,babble,fan (bench/noise_sources.py; a noisy room over real voices)")
    parser.add_argument("--snr", type=float, default=10.0,
                        help="speech-to-noise ratio of --under, dB over the speech phones (default 10)")
    parser.add_argument("--level-norm", action="store_true",
                        help="also run each model behind the input level normaliser (NAME+norm)")
    parser.add_argument("--no-baselines", action="store_true", help="skip the loudness jaw and pylipsync")
    parser.add_argument("--no-pylipsync", action="store_true", help="skip the pylipsync baseline")
    parser.add_argument("--workers", type=int, default=1, help="alignment workers (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--out", default=None, help="also write the JSON report to this file")


def _work_dir(arg: str | None) -> Path:
    from anytalk_rt.builtin import cache_dir

    return Path(arg) if arg else cache_dir() / "bench-quality"


def build_set(clips, work: Path, workers: int = 1) -> Path:
    """The aligned teacher set of ``clips`` under ``work`` (built once per clip list, resumed)."""
    from anytalk_rt.bench.quality_sources import write_corpus
    from anytalk_rt.train_distill.teacher.build import build_aligned_set

    h = hashlib.sha256()
    for c in clips:
        h.update(f"{c.name}\t{c.text}\t{c.sample_rate}\n".encode())
        h.update(np.ascontiguousarray(c.audio).tobytes())
    key = h.hexdigest()[:12]
    corpus, set_dir = work / f"corpus-{key}", work / f"set-{key}"
    if not (corpus / ".complete").exists():
        write_corpus(clips, corpus)
        (corpus / ".complete").write_text("ok\n", encoding="utf-8")
    # The build's per-file warnings go to stdout (tqdm.write): keep stdout for the table/JSON.
    with contextlib.redirect_stdout(sys.stderr):
        build_aligned_set(set_dir, corpus, workers=workers, progress=False)
    return set_dir


def scale_to_level(audio: np.ndarray, phones, sample_rate: int, dbfs: float) -> np.ndarray:
    """``audio`` scaled so its RMS over the speech phones is ``dbfs``, clipped to +-1."""
    from anytalk_rt.train_distill.teacher.speech.phones import is_silence_label

    idx = [np.arange(int(s * sample_rate), min(len(audio), int(e * sample_rate)))
           for p, s, e in phones if not is_silence_label(p)]
    x = audio[np.concatenate(idx)] if idx else audio
    rms = float(np.sqrt(np.mean(x.astype(np.float64) ** 2))) if x.size else 0.0
    if rms <= 0:
        return audio.copy()
    return np.clip(audio * (10 ** (dbfs / 20) / rms), -1.0, 1.0).astype(np.float32)


def rounding_vs_teacher(rl, w_rig: np.ndarray, t_rig: np.ndarray, phones, fps: float) -> tuple[int, int]:
    """(passed, counted) rounded vowels: teacher narrows below neutral, animator >= half as much."""
    from anytalk_rt.train_distill.teacher import metrics as M
    from anytalk_rt.train_distill.teacher.speech.phones import SCORED_ROUNDED

    n = min(len(w_rig), len(t_rig))
    if n == 0:
        return 0, 0
    base = float(M.mouth_width(rl, np.zeros((1, w_rig.shape[1])))[0])
    ws, wt = M.mouth_width(rl, w_rig[:n]) / base, M.mouth_width(rl, t_rig[:n]) / base
    passed = counted = 0
    for p, s, e in phones:
        if p not in SCORED_ROUNDED:
            continue
        i = M._midframe(s, e, fps, n)
        nt, ns = 1.0 - wt[i], 1.0 - ws[i]
        if nt > 0:
            counted += 1
            passed += int(ns >= ROUNDING_SHARE * nt)
    return passed, counted


def _animators(args, ts) -> list[tuple[str, Callable[[np.ndarray, int, int], np.ndarray]]]:
    """(name, fn(audio, sample_rate, n_frames) -> (n_frames, set shapes) weights)."""
    from anytalk_rt.bench.quality_baselines import PyLipSync, loudness_jaw
    from anytalk_rt.runtime.level_norm import normalise
    from anytalk_rt.train_distill.student.eval_report import match_shapes
    from anytalk_rt.train_distill.student.evaluate import open_engine

    out = []
    for m in args.model or list(BUILTIN_MODELS):
        engine = open_engine(m)
        match = match_shapes(engine.card.shape_names, ts.shape_names)
        if match.status == "none":
            raise AnyTalkError(f"{m}: none of the model's shapes is an ARKit shape of the benchmark's rig")

        def run_model(x, sr, n, engine=engine, match=match, norm=False):
            if norm:  # the same causal gain as wav2csv/live --level-norm
                x = normalise(np.asarray(x, dtype=np.float32), sr)
            _, w, _ = engine.convert(x, sr, fps=ts.fps)
            w = match.to_set_space(w[:n])
            return np.pad(w, ((0, n - len(w)), (0, 0)), mode="edge") if 0 < len(w) < n else w
        out.append((m, run_model))
        if getattr(args, "level_norm", False):
            out.append((f"{m}+norm", functools.partial(run_model, norm=True)))
    if not args.no_baselines:
        out.append(("loudness-jaw", loudness_jaw))
        if not args.no_pylipsync:
            out.append(("pylipsync", PyLipSync().weights))
    return out


def _summary(reps: list[dict], rnd: tuple[int, int], gaps: list[tuple[np.ndarray, np.ndarray]] | None,
             clipped: float | None = None) -> dict[str, Any]:
    from anytalk_rt.train_distill.student.eval_report import pearson
    from anytalk_rt.train_distill.teacher import metrics as M

    r = M.merge_reports(reps)
    out: dict[str, Any] = {k: {"fraction": r[k]["fraction"], "pass": r[k]["pass"], "n": r[k]["n"]}
                           for k in ("closure", "opening", "silence")}
    out["rounding"] = {"fraction": rnd[0] / rnd[1] if rnd[1] else None, "pass": rnd[0], "n": rnd[1],
                       "mean_narrowing": r["rounding"].get("narrowing")}
    out["jerk"] = {"lip_gap": r["jerk"].get("lip_gap"),
                   "relative_to_teacher": r["jerk"].get("relative_to_reference")}
    if gaps is not None:
        out["lip_gap_pearson"] = pearson(np.concatenate([g for g, _ in gaps]),
                                         np.concatenate([t for _, t in gaps])) if gaps else None
    if clipped is not None:
        out["clipped_sample_fraction"] = clipped
    return out


#: Tag of the clips as recorded (the only condition with per-speaker figures).
AS_RECORDED = "as recorded"


def level_condition(level: float | None):
    """(tag, fn(clip) -> audio): the clip as recorded, or its speech scaled to ``level`` dBFS."""
    if level is None:
        return AS_RECORDED, lambda c: c.audio
    return f"{level:g} dBFS", lambda c: scale_to_level(c.audio, c.phones, c.sample_rate, level)


def noise_condition(name: str, snr_db: float, seed: int = 2026, cache: Path | None = None):
    """(tag, fn(clip) -> audio): the clip with bench noise ``name`` ``snr_db`` under its speech
    phones' power (each clip its own stretch of one seeded noise)."""
    from anytalk_rt.bench.noise_cases import mix_at_snr, speech_power
    from anytalk_rt.bench.noise_sources import make_noise

    def mix(c) -> np.ndarray:
        seconds = float(np.ceil(len(c.audio) / c.sample_rate)) + 1.0
        noise = make_noise(name, seconds, seed + sum(map(ord, c.clip_id)) % 1000, cache)
        return mix_at_snr(c.audio, noise, snr_db, speech_power(c.audio, c.phones, c.sample_rate))

    return f"{name} {snr_db:g} dB", mix


def measure(set_dir: Path, animators, levels: list[float | None], conditions=()) -> dict[str, Any]:
    """Score every animator at every level (and every extra ``(tag, fn(clip) -> audio)``
    condition) on every clip of the set (the JSON report)."""
    from anytalk_rt.bench.quality_sources import PAD_S
    from anytalk_rt.train_distill.teacher import metrics as M
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    from anytalk_rt.builtin import builtin_rig

    ts = TeacherSet(set_dir)
    rl = M.rig_landmarks(builtin_rig())
    jg = M.jaw_gap(rl)
    clips = [ts.clip(cid) for cid in ts.ids()]
    speaker = {e["clip_id"]: e.get("speaker", "?") for e in ts.manifest}
    t_reps = [M.phonetic_report(c.weights, ts.shape_names, c.phones, c.fps, rl) for c in clips]
    t_rig = [M.to_rig_weights(c.weights, ts.shape_names, rl.rig) for c in clips]
    report: dict[str, Any] = {
        "set": str(set_dir), "n_clips": len(clips), "seconds": round(sum(c.duration for c in clips), 2),
        "recorded_seconds": round(sum(c.duration for c in clips) - 2 * PAD_S * len(clips), 2),
        "speakers": sorted(set(speaker.values())),
        "teacher": _summary(t_reps, (0, 0), None), "levels": {}, "by_speaker": {}}
    for tag, audio_of in [level_condition(v) for v in levels] + list(conditions):
        rows: dict[str, Any] = {}
        for name, fn in animators:
            reps, gaps, rp, rn, clip_n, clip_tot = [], [], 0, 0, 0, 0
            per_spk: dict[str, list] = {}
            for c, tr, wt in zip(clips, t_reps, t_rig):
                x = audio_of(c)
                clip_n += int(np.sum(np.abs(x) >= 1.0))
                clip_tot += x.size
                n = c.weights.shape[0]
                w = fn(x, c.sample_rate, n)
                rep = M.phonetic_report(w, ts.shape_names, c.phones, c.fps, rl, reference=c.weights)
                reps.append(rep)
                w_rig = M.to_rig_weights(w, ts.shape_names, rl.rig)
                p, k = rounding_vs_teacher(rl, w_rig, wt, c.phones, c.fps)
                rp, rn = rp + p, rn + k
                gaps.append((M.inner_lip_gap(rl, w_rig) / jg, M.inner_lip_gap(rl, wt[:len(w_rig)]) / jg))
                per_spk.setdefault(speaker.get(c.clip_id, "?"), []).append(rep)
            rows[name] = _summary(reps, (rp, rn), gaps, clip_n / max(clip_tot, 1) if tag != AS_RECORDED else None)
            if tag == AS_RECORDED:
                report["by_speaker"][name] = {s: _summary(v, (0, 0), None) for s, v in sorted(per_spk.items())}
        report["levels"][tag] = rows
    return report


def _pct(sec: dict | None) -> str:
    f = (sec or {}).get("fraction")
    return f"{100 * f:6.1f}%" if f is not None else "    n/a"


def _num(x: float | None, fmt: str) -> str:
    return fmt.format(x) if x is not None else "n/a"


def _short_name(name: str, names) -> str:
    """A model's table label: its file stem, with the folder in front when two stems clash
    (``runs/a/model.onnx`` and ``runs/b/model.onnx`` -> ``a/model``, ``b/model``)."""
    stem = Path(name).stem
    if sum(Path(n).stem == stem for n in names) > 1:
        return f"{Path(name).parent.name}/{stem}"
    return stem


def format_table(rep: dict[str, Any]) -> str:
    """The human-readable table of a :func:`measure` report."""
    head = (f"bench quality: {rep['n_clips']} real clips, {rep['recorded_seconds']:.1f} s recorded, "
            f"speakers: {', '.join(rep['speakers'])}")
    cols = (f"{'level':12s} {'animator':14s} {'closure':>8s} {'opening':>8s} {'silence':>8s} "
            f"{'rounding':>8s} {'narrow':>7s} {'jerk/t':>7s} {'gap r':>6s}")
    lines = [head, cols]
    t = rep["teacher"]
    lines.append(f"{'-':12s} {'teacher':14s} {_pct(t['closure']):>8s} {_pct(t['opening']):>8s} "
                 f"{_pct(t['silence']):>8s} {'':>8s} {_num(t['rounding']['mean_narrowing'], '{:7.3f}'):>7s} "
                 f"{'1.00':>7s} {'1.00':>6s}")
    for tag, rows in rep["levels"].items():
        for name, r in rows.items():
            lines.append(f"{tag:12s} {_short_name(name, rows)[-14:]:14s} {_pct(r['closure']):>8s} "
                         f"{_pct(r['opening']):>8s} {_pct(r['silence']):>8s} {_pct(r['rounding']):>8s} "
                         f"{_num(r['rounding']['mean_narrowing'], '{:7.3f}'):>7s} "
                         f"{_num(r['jerk']['relative_to_teacher'], '{:7.2f}'):>7s} "
                         f"{_num(r['lip_gap_pearson'], '{:6.3f}'):>6s}")
    n = {k: rep["teacher"][k]["n"] for k in ("closure", "opening", "silence")}
    lines.append(f"counts: {n['closure']} P/B/M, {n['opening']} open vowels, {n['silence']} silence frames, "
                 f"rounding over rounded vowels the teacher narrows; jerk/t = lip-gap jerk / teacher's")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Gather the clips, align them (cached), measure every animator, print table or JSON."""
    from anytalk_rt.bench.quality_sources import SOURCES, gather

    from anytalk_rt.atomic import atomic_write_text

    sources = [s.strip() for s in args.sources.split(",") if s.strip()]
    bad = [s for s in sources if s not in SOURCES]
    if bad or not sources:
        raise AnyTalkError(f"--sources: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(SOURCES)}")
    if args.max_clips is not None and args.max_clips < 1:
        raise AnyTalkError("--max-clips must be >= 1")
    from anytalk_rt.bench.noise_sources import NOISES, available

    under = [n.strip() for n in args.under.split(",") if n.strip()]
    for name in under:
        if name not in NOISES:
            raise AnyTalkError(f"--under: unknown noise {name!r}; choose from {', '.join(NOISES)}")
        if available(name):
            raise AnyTalkError(f"--under {name}: {available(name)}")
    from anytalk_rt.train_distill.student.evaluate import open_engine

    for m in args.model or []:  # a missing or broken --model fails before minutes of alignment
        open_engine(m)
    work = _work_dir(args.work)
    archives = Path(args.archives) if args.archives else work / "archives"
    clips = gather(sources, archives)
    if args.max_clips:
        clips = clips[:args.max_clips]
    print(f"[bench quality] {len(clips)} clips; aligning into {work} (cached)", file=sys.stderr)
    work.mkdir(parents=True, exist_ok=True)
    set_dir = build_set(clips, work, workers=args.workers)
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    animators = _animators(args, TeacherSet(set_dir))
    levels: list[float | None] = [None] + (list(LEVELS_DBFS) if args.levels else [])
    conditions = [noise_condition(name, args.snr, cache=work / "noises") for name in under]
    rep = measure(set_dir, animators, levels, conditions)
    rep["sources"] = sources
    text = json.dumps(rep, indent=1)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    print(text if args.json else format_table(rep))
    return 0
