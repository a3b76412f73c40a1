"""Build teacher sets: TTS (or forced-aligned real speech) -> viseme weights -> features -> re-solve.

The per-clip work is in :mod:`.build_clips`, the plan (``plan.json``, the validation split)
in :mod:`.build_plan`; this module drives a build. A killed build re-run with the same
arguments resumes exactly its plan. Workers are spawned processes (espeak-ng's library is
not thread-safe); only the main process writes to the set, in plan order.

Reproducible: every clip is a function of its plan entry alone (text, voice, clip id), not
of the clips built before it in a worker or of the number of workers, so two builds with
the same arguments (and resumed builds) give byte-identical npz files and manifests on the
same machine and package versions. flite and festival run a fresh process per utterance;
espeak-ng speaks each utterance in a forked child of its untouched library; piper's noise
is drawn from a generator seeded by text and voice (see the engine modules). Each manifest
line says ``reproducible`` and, where an engine cannot promise it, ``not_reproducible``
(why not).
"""
from __future__ import annotations

import os
import random
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from anytalk_rt.timebase import FPS
from anytalk_rt.train_distill.teacher.build_clips import make_aligned_clip, make_phonetic_clip
from anytalk_rt.train_distill.teacher.build_plan import (PLAN_FILE, VAL_FRACTION, BuildError, check_val_speakers,
                                                         generate_texts, load_plan, load_text_file, plan_phonetic,
                                                         save_plan, slug)
from anytalk_rt.train_distill.teacher.store_writer import TeacherSetWriter


def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


# ------------------------------------------------------------------------------- driver
def _run(tasks: list, fn, workers: int) -> Iterator[dict]:
    if workers <= 1 or len(tasks) <= 1:
        for t in tasks:
            yield fn(t)
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(min(workers, len(tasks)), initializer=_init_worker) as pool:
        yield from pool.imap(fn, tasks, chunksize=1)


@dataclass
class BuildSummary:
    """What a build did (also printed as the final summary)."""

    out_dir: str
    clips: int = 0
    new_clips: int = 0
    skipped_existing: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    hours: float = 0.0
    voices: dict[str, int] = field(default_factory=dict)
    val_speakers: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    check: dict = field(default_factory=dict)
    check_resolved: dict = field(default_factory=dict)
    resolve_rmse_px: float | None = None
    resolve_gap_err_rel: float | None = None
    repaired: dict = field(default_factory=dict)

    def lines(self) -> list[str]:
        """Human-readable summary."""
        from anytalk_rt.train_distill.teacher.metrics import summary_lines

        out = [f"teacher set {self.out_dir}: {self.clips} clips ({self.new_clips} new, "
               f"{self.skipped_existing} already done), {self.hours:.3f} h of audio, "
               f"{len(self.voices)} voices, wall time {self.wall_s:.1f} s"
               + (f" ({self.new_clips / self.wall_s:.2f} clips/s)" if self.wall_s > 0 else "")]
        if any(self.repaired.values()):
            out.append("repaired an interrupted build: " + ", ".join(
                f"{k.replace('_', ' ')} {v}" for k, v in self.repaired.items() if v))
        if self.val_speakers:
            out.append("held-out (val) speakers: " + ", ".join(self.val_speakers))
        if self.failed:
            out.append(f"{len(self.failed)} clip(s) failed: " + "; ".join(
                f"{c}: {e}" for c, e in self.failed[:5]) + (" ..." if len(self.failed) > 5 else ""))
        if self.check:
            out.append("phonetic checks (teacher weights, new clips):")
            out += ["  " + s for s in summary_lines(self.check)]
        if self.check_resolved:
            out.append("phonetic checks (re-solved weights):")
            out += ["  " + s for s in summary_lines(self.check_resolved)]
        if self.resolve_rmse_px is not None:
            out.append(f"re-solve error: landmark RMSE {self.resolve_rmse_px:.3f} px, inner-lip gap "
                       f"{100 * self.resolve_gap_err_rel:.2f}% of the jawOpen=1 gap")
        return out


def _write_results(writer: TeacherSetWriter, results: Iterable[dict], total: int, progress: bool,
                   summary: BuildSummary, desc: str) -> None:
    from tqdm import tqdm

    from anytalk_rt.train_distill.teacher.metrics import merge_reports

    reps, reps_r, rmse, gerr = [], [], [], []
    per_voice: Counter = Counter()
    bar = tqdm(total=total, desc=desc, unit="clip", disable=not progress, file=sys.stderr)
    try:
        for r in results:
            bar.update(1)
            if "error" in r:
                summary.failed.append((r["clip_id"], r["error"]))
                bar.write(f"warning: {r['clip_id']}: {r['error']} (skipped)")
                continue
            entry = writer.write_clip(r["clip_id"], r["audio"], r["feat"], r["weights"],
                                      r["weights_resolved"], r["phones"], r["meta"])
            summary.new_clips += 1
            per_voice[entry["voice"]] += 1
            reps.append(r["report"])
            reps_r.append(r["report_resolved"])
            rmse.append(r["meta"]["landmark_rmse_px"])
            gerr.append(r["meta"]["lip_gap_err_rel"])
    finally:
        bar.close()
    if reps:
        summary.check = merge_reports(reps)
        summary.check_resolved = merge_reports(reps_r)
        summary.resolve_rmse_px = float(np.mean(rmse))
        summary.resolve_gap_err_rel = float(np.mean(gerr))


def _finish(summary: BuildSummary, writer: TeacherSetWriter, t0: float, progress: bool) -> None:
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ts = TeacherSet(writer.dir)
    summary.clips = len(ts)
    summary.hours = sum(e["duration"] for e in ts.manifest) / 3600.0
    summary.voices = dict(sorted(Counter(e["voice"] for e in ts.manifest).items()))
    summary.val_speakers = sorted({e["speaker"] for e in ts.manifest if e.get("split") == "val"})
    summary.wall_s = time.time() - t0
    if progress:
        print("per-voice clip counts:", file=sys.stderr)
        for v, c in summary.voices.items():
            print(f"  {c:5d}  {v}", file=sys.stderr)


def select_voices(engines: Sequence[str] | None, voices: Sequence[str] | None, quiet: bool = False
                  ) -> list:
    """Voices of the available engines, filtered by engine names and voice substrings."""
    from anytalk_rt.train_distill.teacher.speech.engines import available_engines

    engs = available_engines(list(engines) if engines else None, quiet=quiet)
    if not engs:
        raise BuildError("no TTS engine available (install piper-tts, espeak-ng, flite or festival)")
    out = []
    for e in engs:
        try:
            vs = e.voices()
        except Exception as exc:  # a broken engine install: skip it, say so
            print(f"note: skipping TTS engine {e.name}: cannot list voices ({exc})", file=sys.stderr)
            continue
        out += [v for v in vs if not voices or any(f in v.id or f in v.speaker for f in voices)]
    if not out:
        raise BuildError(f"no voice matches --voices {','.join(voices or [])} "
                         f"(engines: {', '.join(e.name for e in engs)})")
    return out


def build_phonetic_set(out_dir: str | os.PathLike, clips: int = 1600,
                       engines: Sequence[str] | None = None, voices: Sequence[str] | None = None,
                       seed: int = 0, workers: int = 1, text_file: str | os.PathLike | None = None,
                       progress: bool = True, val_speakers: str = "gender") -> BuildSummary:
    """Build (or resume) a phonetic teacher set of ``clips`` clips in ``out_dir``.

    ``val_speakers``: how the held-out speakers are chosen (:func:`choose_val_speakers`).

    Deterministic for a given seed, engines/voices and text file; already finished clips
    are skipped. Returns a :class:`BuildSummary` (printed when ``progress``).
    """
    from anytalk_rt.arkit import ARKIT_52
    from anytalk_rt.builtin import RIG_ID

    if clips < 1:
        raise BuildError(f"--clips must be >= 1, got {clips}")
    t0 = time.time()
    request = {"source": "phonetic", "clips": int(clips), "seed": int(seed),
               "engines": sorted(engines) if engines else None,
               "voices": sorted(voices) if voices else None,
               "text_file": str(Path(text_file).resolve()) if text_file is not None else None}
    check_val_speakers(val_speakers)
    if val_speakers != "gender":  # recorded only when not the default: older plans still resume
        request["val_speakers"] = val_speakers
    plan_path = Path(out_dir) / PLAN_FILE
    plans = load_plan(plan_path, request) if plan_path.exists() else None
    if plans is None:
        vs = select_voices(engines, voices, quiet=not progress)
        if text_file is not None:
            texts, trep = load_text_file(text_file)
            if progress and trep["dropped_words"]:
                print(f"note: {text_file}: {trep['summary']}, e.g. "
                      f"{', '.join(trep['dropped_examples'])}", file=sys.stderr)
        else:
            texts = generate_texts(max(64, clips + 16), seed)
        plans = plan_phonetic(clips, vs, texts, seed, val_speakers)
    writer = TeacherSetWriter(out_dir, RIG_ID, ARKIT_52, fps=FPS, seed=seed, source="phonetic")
    if not plan_path.exists():
        save_plan(plan_path, request, plans)
    summary = BuildSummary(out_dir=str(out_dir), repaired=writer.repaired)
    done = writer.done_ids()
    todo = [p for p in plans if p.clip_id not in done]
    summary.skipped_existing = len(plans) - len(todo)
    if progress:
        n_eng = len({p.voice.engine for p in plans})
        print(f"planning {len(plans)} clips over {len({p.voice.id for p in plans})} voices of "
              f"{n_eng} engine(s); {len(todo)} to build with {workers} worker(s)", file=sys.stderr)
    try:
        _write_results(writer, _run(todo, make_phonetic_clip, workers), len(todo), progress, summary,
                       "teacher")
        _finish(summary, writer, t0, progress)
    finally:
        writer.close()
    if progress:
        print("\n".join(summary.lines()), file=sys.stderr)
    return summary


# ------------------------------------------------------------------------------- alignment
def build_aligned_set(out_dir: str | os.PathLike, corpus: str | os.PathLike, clips: int | None = None,
                      seed: int = 0, workers: int = 1, progress: bool = True) -> BuildSummary:
    """Build (or resume) a teacher set from real speech: WAV + transcript, forced-aligned.

    Per-file failures (unreadable audio, transcript mismatch) are reported and skipped.
    Whole speakers (~10 %) are held out as ``val`` when the corpus has several.
    """
    from anytalk_rt.arkit import ARKIT_52
    from anytalk_rt.builtin import RIG_ID

    from anytalk_rt.train_distill.teacher.speech.align import corpus_pairs

    t0 = time.time()
    root = Path(corpus)
    if not root.is_dir():
        raise BuildError(f"{root}: corpus folder not found (give a folder of WAV + TXT files)")
    files = list(corpus_pairs(root))
    if not files:
        raise BuildError(f"{root}: no .wav/.flac files found; add WAV + TXT pairs")
    if clips:
        files = files[:clips]
    rng = random.Random(seed)
    speakers = sorted({s for _, _, s in files})
    val: set[str] = set()
    if len(speakers) >= 3:  # hold out whole speakers only when some remain for training
        val = set(rng.sample(speakers, max(1, round(VAL_FRACTION * len(speakers)))))
    tasks: list[tuple[str, str, str, str, str]] = []
    seen_ids: set[str] = set()
    for a, text, spk in files:
        try:
            rel = a.relative_to(root).with_suffix("")
        except ValueError:
            rel = Path(a.stem)
        cid = "align-" + slug("-".join(rel.parts))[:140]
        if cid in seen_ids:  # two paths that slug alike
            cid = f"{cid[:132]}-{len(tasks):06d}"
        seen_ids.add(cid)
        tasks.append((cid, str(a), text, spk, "val" if spk in val else "train"))
    writer = TeacherSetWriter(out_dir, RIG_ID, ARKIT_52, fps=FPS, seed=seed, source="align")
    summary = BuildSummary(out_dir=str(out_dir), repaired=writer.repaired)
    done = writer.done_ids()
    todo = [t for t in tasks if t[0] not in done]
    summary.skipped_existing = len(tasks) - len(todo)
    try:
        _write_results(writer, _run(todo, make_aligned_clip, workers), len(todo), progress, summary, "align")
        _finish(summary, writer, t0, progress)
    finally:
        writer.close()
    if progress:
        print("\n".join(summary.lines()), file=sys.stderr)
    return summary
