"""Planning a phonetic teacher build: voices, sentences and the validation split per clip, and plan.json.

Planning is a pure function of the seed (:func:`plan_phonetic`): clip ids, sentence and
voice per clip, and the validation split (whole speakers held out) do not depend on the
number of workers. The plan is saved as ``plan.json`` before the first clip, so a killed
build re-run with the same arguments resumes exactly that plan (finished ids are skipped,
other arguments are refused) even if the installed voices changed meanwhile.
"""
from __future__ import annotations

import json
import math
import os
import random
import re
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from anytalk_rt.errors import AnyTalkError

#: Clip length range (seconds) of a phonetic take.
MIN_S, MAX_S = 2.0, 12.0
VAL_FRACTION = 0.10
#: Share of clips per engine (renormalised over the engines present). Piper's neural voice
#: generalised best in the prototype (DESIGN.md s. 7); formant voices add timbre variety.
ENGINE_SHARE = {"piper": 0.35, "espeak": 0.25, "flite": 0.22, "festival": 0.18}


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
def slug(s: str) -> str:
    """``s`` as a file-name-safe id part (runs of other characters become one ``-``)."""
    return re.sub(r"[^A-Za-z0-9.+]+", "-", s).strip("-") or "x"


def voice_tag(voice) -> str:
    """Short id fragment for a voice: ``joe-r1.10`` / ``en-us+f3-r175p50`` / ``slt-r0.90``."""
    st = dict(voice.settings)
    spk = voice.speaker.split(":", 1)[-1]
    parts = [slug(spk)]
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
