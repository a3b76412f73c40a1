"""Build teacher sets: TTS (or forced-aligned real speech) -> viseme weights -> features -> re-solve.

Per clip: speech with phone timings (an engine of :mod:`.speech.engines`, or
:mod:`.speech.align` for a WAV + transcript), :class:`.viseme.VisemeModel` ARKit weights
for the built-in rig, ``feat = RigLandmarks(rig).features(weights)``, and
``weights_resolved = solver.solve_features(rl, feat)`` (checks that the features carry the
motion: landmark RMSE in pixels and inner-lip-gap error are recorded per clip).

Planning is a pure function of the seed (:func:`plan_phonetic`): clip ids, sentence and
voice per clip, and the validation split (whole speakers held out) do not depend on the
number of workers. The plan is saved as ``plan.json`` before the first clip, so a killed
build re-run with the same arguments resumes exactly that plan (finished ids are skipped,
other arguments are refused) even if the installed voices changed meanwhile. With flite
(and festival) the resumed files are byte-identical to an uninterrupted build's; espeak-ng
carries voice state between utterances and piper samples noise, so their audio differs
slightly run to run. Workers are spawned processes (espeak-ng's library is not
thread-safe); only the main process writes to the set.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import re
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.train_distill.teacher.store import n_frames_for
from anytalk_rt.train_distill.teacher.store_writer import TeacherSetWriter

FPS = 100
SAMPLE_RATE = 16000
MIN_S, MAX_S = 2.0, 12.0
VAL_FRACTION = 0.10
#: Share of clips per engine (renormalised over the engines present). Piper's neural voice
#: generalised best in the prototype (DESIGN.md s. 7); formant voices add timbre variety.
ENGINE_SHARE = {"piper": 0.35, "espeak": 0.25, "flite": 0.22, "festival": 0.18}
VISEME_VERSION = "phonetic-v1"
#: Per-process caches (rig, landmarks, engines, dictionary).
_CACHE: dict[str, Any] = {}


class BuildError(AnyTalkError):
    """A teacher build cannot start (no engines, no sentences, bad corpus)."""


@dataclass
class ClipPlan:
    """One planned clip: what to say, with which voice, and which split it belongs to."""

    clip_id: str
    text: str
    voice: Any  # speech.engines.Voice (picklable dataclass)
    split: str
    alt_texts: list[str] = field(default_factory=list)
    """Fallback texts (shorter/longer) tried in order when a take is outside 2-12 s."""


# ------------------------------------------------------------------------------- planning
def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+]+", "-", s).strip("-") or "x"


def voice_tag(voice) -> str:
    """Short id fragment for a voice: ``joe-r1.10`` / ``en-us+f3-r175p50`` / ``slt-r0.90``."""
    st = dict(voice.settings)
    spk = voice.speaker.split(":", 1)[-1]
    parts = [_slug(spk)]
    for key, tag in (("length_scale", "r"), ("duration_stretch", "r"), ("rate", "r"),
                     ("pitch", "p"), ("noise_scale", "n")):
        if key in st and isinstance(st[key], (int, float)):
            v = st[key]
            parts.append(f"{tag}{v:.2f}" if isinstance(v, float) else f"{tag}{v}")
    return "-".join(parts)


#: How :func:`choose_val_speakers` picks the held-out speakers.
VAL_MODES = ("gender", "per-engine")


def check_val_speakers(spec: str) -> None:
    """BuildError unless ``spec`` is a :data:`VAL_MODES` mode or a list of speaker ids."""
    if spec not in VAL_MODES and not all(":" in s for s in _speaker_list(spec)):
        raise BuildError(f"unknown --val-speakers {spec!r}: use {' or '.join(VAL_MODES)}, or "
                         "speaker ids separated by commas (e.g. flite:rms,espeak:en-us+steph)")


def _speaker_list(spec: str) -> list[str]:
    return [s.strip() for s in spec.split(",") if s.strip()]


def choose_val_speakers(voices: Sequence, rng: random.Random, mode: str = "gender") -> set[str]:
    """Speakers held out for validation.

    ``gender``: one female and one male speaker when available (any engines).
    ``per-engine``: one speaker of every engine that has several, genders alternating,
    so the held-out voices span engines (the gender pick can land on two espeak-ng
    speakers). Either way, single-speaker engines (piper joe) stay in training.
    Otherwise ``mode`` names the speakers, comma-separated (``engine:voice`` as in a
    set's manifest): the same held-out voices whatever else a set holds, so sets with
    other training voices can be compared on them.
    """
    check_val_speakers(mode)
    if mode not in VAL_MODES:
        named = set(_speaker_list(mode))
        known = {v.speaker for v in voices}
        missing = sorted(named - known)
        if missing:
            engine = missing[0].split(":")[0] + ":"
            near = sorted(k for k in known if k.startswith(engine)) or sorted(known)  # same engine first
            raise BuildError(f"--val-speakers: no voice of speaker {missing[0]!r} here (known: "
                             f"{', '.join(near[:8])}{' ...' if len(near) > 8 else ''})")
        return named
    by_engine: dict[str, set[str]] = defaultdict(set)
    gender: dict[str, str | None] = {}
    for v in voices:
        by_engine[v.engine].add(v.speaker)
        gender.setdefault(v.speaker, v.gender)
    out: set[str] = set()
    if mode == "per-engine":
        wants = ("female", "male")
        for i, eng in enumerate(e for e in sorted(by_engine) if len(by_engine[e]) >= 2):
            spk = sorted(by_engine[eng])
            rng.shuffle(spk)
            pick = next((s for s in spk if gender.get(s) == wants[i % 2]), spk[0])
            out.add(pick)
        return out
    cands = sorted(s for e, sp in by_engine.items() if len(sp) >= 2 for s in sp)
    rng.shuffle(cands)
    for want in ("female", "male"):
        for s in cands:
            if gender.get(s) == want and s not in out:
                out.add(s)
                break
    if not out and cands:
        out.add(cands[0])
    return out


def _allocate(n: int, shares: dict[str, float]) -> dict[str, int]:
    """Split n into integer counts proportional to shares (largest remainder)."""
    tot = sum(shares.values())
    raw = {k: n * v / tot for k, v in shares.items()}
    out = {k: int(math.floor(x)) for k, x in raw.items()}
    for k in sorted(raw, key=lambda k: (out[k] - raw[k], k))[: n - sum(out.values())]:
        out[k] += 1
    return out


def _spread(voices: Sequence, n: int, rng: random.Random) -> list:
    """n voices spread evenly over speakers, then over each speaker's variants."""
    by_spk: dict[str, list] = defaultdict(list)
    for v in voices:
        by_spk[v.speaker].append(v)
    spk = sorted(by_spk)
    rng.shuffle(spk)
    for s in spk:
        rng.shuffle(by_spk[s])
    out, k = [], 0
    used: Counter = Counter()
    while len(out) < n and spk:
        s = spk[k % len(spk)]
        out.append(by_spk[s][used[s] % len(by_spk[s])])
        used[s] += 1
        k += 1
    return out


def plan_phonetic(n_clips: int, voices: Sequence, texts: Sequence[str], seed: int = 0,
                  val_speakers: str = "gender") -> list[ClipPlan]:
    """Deterministic clip plan: ids, texts and voices, ~10 % of clips from held-out speakers
    (chosen by :func:`choose_val_speakers` in mode ``val_speakers``)."""
    if not voices:
        raise BuildError("no TTS voices available: install piper-tts/espeak-ng/flite/festival "
                         "or pass fewer --engines/--voices filters")
    if not texts:
        raise BuildError("no sentences to speak (empty text file?)")
    rng = random.Random(seed)
    val_spk = choose_val_speakers(voices, rng, val_speakers) if n_clips >= 5 else set()
    train_v = [v for v in voices if v.speaker not in val_spk]
    val_v = [v for v in voices if v.speaker in val_spk]
    if not train_v:  # every speaker held out (tiny voice filter): train on them instead
        train_v, val_v, val_spk = list(voices), [], set()
    n_val = max(1, round(VAL_FRACTION * n_clips)) if val_v else 0
    shares = {e: ENGINE_SHARE.get(e, 0.2) for e in sorted({v.engine for v in train_v})}
    counts = _allocate(n_clips - n_val, shares)
    assigned: list[tuple[Any, str]] = []
    for eng in sorted(counts):
        vs = [v for v in train_v if v.engine == eng]
        assigned += [(v, "train") for v in _spread(vs, counts[eng], rng)]
    assigned += [(v, "val") for v in _spread(val_v, n_val, rng)]
    rng.shuffle(assigned)
    order = list(range(len(texts)))
    rng.shuffle(order)
    plans = []
    for i, (v, split) in enumerate(assigned):
        t = [texts[order[(i + j) % len(texts)]] for j in range(3)]
        alts = [_shorten(t[0]), t[0] + " " + t[1], t[1]]
        plans.append(ClipPlan(f"{v.engine}-{voice_tag(v)}-{i:06d}", t[0], v, split, alts))
    return plans


def _shorten(text: str) -> str:
    w = text.split()
    return " ".join(w[: max(3, (2 * len(w)) // 3)])


PLAN_FILE = "plan.json"


def save_plan(path: Path, request: dict, plans: Sequence[ClipPlan]) -> None:
    """Write the clip plan next to the set (atomically) so a resumed build follows it exactly."""
    from anytalk_rt.atomic import atomic_write_text

    data = {"format": "anytalk-teacher-plan", "version": 1, "request": request,
            "clips": [{"clip_id": p.clip_id, "text": p.text, "alt_texts": p.alt_texts,
                       "split": p.split, "voice": p.voice.to_dict()} for p in plans]}
    atomic_write_text(path, json.dumps(data, indent=0) + "\n")


def load_plan(path: Path, request: dict) -> list[ClipPlan]:
    """The stored plan of an interrupted build; :class:`BuildError` if the request differs."""
    from anytalk_rt.train_distill.teacher.speech.engine_base import Voice

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        old = data["request"]
        plans = [ClipPlan(c["clip_id"], c["text"], Voice(id=c["voice"]["id"], engine=c["voice"]["engine"],
                                                         speaker=c["voice"]["speaker"],
                                                         gender=c["voice"].get("gender"),
                                                         settings=c["voice"].get("settings", {})),
                          c["split"], list(c.get("alt_texts", []))) for c in data["clips"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BuildError(f"{path}: unreadable build plan ({exc}); delete the set directory and "
                         "rebuild") from None
    diff = [k for k in request if old.get(k) != request[k]]
    if diff:
        k = diff[0]
        raise BuildError(f"{path.parent}: this set was planned with {k}={old.get(k)!r}, not "
                         f"{request[k]!r}; re-run with the same arguments to resume, or use "
                         "another --out")
    return plans


# ------------------------------------------------------------------------------- texts
def load_text_file(path: str | os.PathLike) -> tuple[list[str], dict[str, Any]]:
    """Sentences from a user text file (one per line); words not in the dictionary dropped.

    Returns (sentences, report) where report counts the dropped words. Raises an
    :class:`~anytalk_rt.errors.AnyTalkError` when the file is missing, unreadable, empty or
    has no dictionary word (:func:`.speech.sentences.read_text_file`).
    """
    from anytalk_rt.train_distill.teacher.speech.sentences import read_text_file

    res = read_text_file(path)
    dropped = [w for ws in res.skipped_words.values() for w in ws]
    return res.sentences, {"sentences": len(res.sentences), "dropped_words": len(dropped),
                           "dropped_examples": dropped[:10], "dropped_lines": res.skipped_lines,
                           "summary": res.report()}


def generate_texts(n: int, seed: int) -> list[str]:
    """n seeded sentences from the coverage-driven generator (2-12 s estimated each)."""
    from anytalk_rt.train_distill.teacher.speech.sentences import generate_sentences

    # 5-20 words: ~6 s on average, so 1,600 clips give the ~2.5-3 h the student needs.
    return generate_sentences(n, seed=seed, min_words=5, max_words=20, min_seconds=MIN_S,
                              max_seconds=MAX_S - 1.0)


# ------------------------------------------------------------------------------- per clip
def _rig_tools():
    """(rig, RigLandmarks, SolverConfig) for the built-in rig, cached per process."""
    if "rl" not in _CACHE:
        from anytalk_rt.landmarks import RigLandmarks
        from anytalk_rt.rig_io import load_rig
        from anytalk_rt.solver_config import SolverConfig

        rig = load_rig("builtin")
        _CACHE.update(rig=rig, rl=RigLandmarks(rig), cfg=SolverConfig())
    return _CACHE["rig"], _CACHE["rl"], _CACHE["cfg"]


def teacher_arrays(phones: Sequence[tuple[str, float, float]], audio: np.ndarray, clip_id: str
                   ) -> dict[str, Any]:
    """Viseme weights, features, re-solved weights and check figures for one utterance."""
    from anytalk_rt.arkit import ARKIT_52
    from anytalk_rt.solver import solve_features
    from anytalk_rt.train_distill.teacher import metrics
    from anytalk_rt.train_distill.teacher.viseme import VisemeModel

    rig, rl, cfg = _rig_tools()
    n = n_frames_for(len(audio) / SAMPLE_RATE, FPS)
    w = VisemeModel().animate(phones, audio, n, fps=FPS, variety=clip_id)
    feat = rl.features(w)
    res = solve_features(rl, feat, cfg)
    wr = np.clip(np.asarray(res.weights, np.float32), 0.0, 1.0)
    d = rl.talk_px(wr) - rl.talk_px(w)
    rmse = float(np.sqrt((d ** 2).sum(-1).mean()))
    jg = metrics.jaw_gap(rig)
    gap_err = float(np.abs(metrics.inner_lip_gap(rl, wr) - metrics.inner_lip_gap(rl, w)).mean() / jg)
    rep = metrics.phonetic_report(w, ARKIT_52, phones, FPS, rig)
    rep_r = metrics.phonetic_report(wr, ARKIT_52, phones, FPS, rig, reference=w)
    return {"weights": w, "feat": feat.astype(np.float32), "weights_resolved": wr,
            "resolve": {"landmark_rmse_px": round(rmse, 4), "lip_gap_err_rel": round(gap_err, 5)},
            "report": rep, "report_resolved": rep_r, "solver": dataclasses.asdict(cfg)}


def _engine(name: str):
    if name not in _CACHE.setdefault("engines", {}):
        from anytalk_rt.train_distill.teacher.speech.engines import get_engine

        _CACHE["engines"][name] = get_engine(name)
    return _CACHE["engines"][name]


def make_phonetic_clip(plan: ClipPlan) -> dict[str, Any]:
    """Worker: synthesise one planned clip and compute its teacher arrays (or an error)."""
    try:
        eng = _engine(plan.voice.engine)
        utt = None
        for text in [plan.text] + list(plan.alt_texts):
            u = eng.synthesize(text, plan.voice)
            if MIN_S <= u.duration <= MAX_S and u.phones:
                utt = u
                break
        if utt is None:
            return {"clip_id": plan.clip_id, "error": "no take within 2-12 s"}
        arr = teacher_arrays(utt.phones, utt.audio, plan.clip_id)
        v = plan.voice
        meta = {"source": "phonetic", "engine": v.engine, "voice": v.id, "speaker": v.speaker,
                "gender": v.gender, "settings": dict(v.settings), "split": plan.split,
                "text": utt.text, **arr["resolve"],
                "provenance": {"viseme": VISEME_VERSION, "variety_seed": plan.clip_id,
                               "solver": arr["solver"], "speech": _small_meta(utt.meta)}}
        return {"clip_id": plan.clip_id, "audio": np.asarray(utt.audio, np.float32),
                "phones": list(utt.phones), "meta": meta, **arr}
    except AnyTalkError as exc:
        return {"clip_id": plan.clip_id, "error": str(exc)}
    except Exception as exc:  # an engine failing on one text must not stop a 1,600-clip build
        return {"clip_id": plan.clip_id, "error": f"{type(exc).__name__}: {exc}"}


def _small_meta(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k != "raw_symbols"}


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
#: Longest real-speech clip accepted (LibriSpeech utterances reach ~35 s).
MAX_ALIGNED_S = 60.0


def make_aligned_clip(task: tuple[str, str, str, str, str]) -> dict[str, Any]:
    """Worker: align one corpus file (clip_id, audio path, transcript, speaker, split)."""
    clip_id, path, text, speaker, split = task
    try:
        from anytalk_rt.train_distill.teacher.speech import align as A
        from anytalk_rt.train_distill.teacher.speech.engine_base import to_16k

        if not Path(path).exists():
            return {"clip_id": clip_id, "error": f"{path}: listed in a transcript but missing"}
        if not text.strip():
            return {"clip_id": clip_id, "error": f"{path}: no transcript (add {Path(path).stem}.txt)"}
        x, sr = A.read_wav(Path(path))
        audio = to_16k(x, sr)
        peak = float(np.abs(audio).max()) if audio.size else 0.0
        if peak > 1.0:  # float files may exceed full scale: keep the store's [-1, 1] range
            audio = audio / peak
        duration = len(audio) / SAMPLE_RATE
        if not MIN_S <= duration <= MAX_ALIGNED_S:
            return {"clip_id": clip_id, "error": f"{path}: duration {duration:.1f} s outside "
                                                 f"{MIN_S:.0f}-{MAX_ALIGNED_S:.0f} s"}
        phones = A.align(audio, text, SAMPLE_RATE)
        arr = teacher_arrays(phones, audio, clip_id)
        meta = {"source": "align", "engine": "pocketsphinx", "voice": speaker, "speaker": speaker,
                "gender": None, "settings": {}, "split": split, "text": text.strip(),
                "source_file": str(path), **arr["resolve"],
                "provenance": {"viseme": VISEME_VERSION, "variety_seed": clip_id,
                               "solver": arr["solver"], "aligner": "pocketsphinx"}}
        return {"clip_id": clip_id, "audio": np.asarray(audio, np.float32), "phones": list(phones),
                "meta": meta, **arr}
    except AnyTalkError as exc:
        return {"clip_id": clip_id, "error": str(exc)}
    except Exception as exc:  # one bad file must not stop the corpus
        return {"clip_id": clip_id, "error": f"{path}: {type(exc).__name__}: {exc}"}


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
        cid = "align-" + _slug("-".join(rel.parts))[:140]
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
