"""Sentences to speak: seeded pseudo-sentences picked for phone/diphone coverage.

Words come from the CMU pronouncing dictionary shipped with pocketsphinx (no text
corpus is copied). Each sentence slot draws many random candidates of one length and
keeps the one that adds the most not-yet-seen phones and diphones (bilabials and rounded
vowels count double; a unit's worth decays as 1/(1+times seen) so coverage keeps
spreading after every unit has appeared once).
"""
from __future__ import annotations

import functools
import random
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from anytalk_rt.errors import AnyTalkError

from anytalk_rt.train_distill.teacher.speech import phones as ph

SECONDS_PER_PHONE = 0.085  # typical read-speech rate, for length estimates only
_ALPHA = re.compile(r"^[a-z]+$")
_WORD_RE = re.compile(r"[A-Za-z']+")
_VOWEL_LETTERS = set("aeiouy")


class TextFileError(AnyTalkError):
    """A user text file is missing, empty or has no usable words."""


def cmudict_path() -> Path:
    """Path of ``cmudict-en-us.dict`` inside the pocketsphinx package."""
    from anytalk_rt.errors import require

    ps = require("pocketsphinx", "teacher")
    return Path(ps.get_model_path()) / "en-us" / "cmudict-en-us.dict"


@functools.lru_cache(maxsize=2)
def load_lexicon(path: str | None = None) -> dict[str, tuple[str, ...]]:
    """All words of the dictionary -> first pronunciation (ARPABET, no stress)."""
    p = Path(path) if path else cmudict_path()
    lex: dict[str, tuple[str, ...]] = {}
    with open(p, encoding="utf-8", errors="replace") as f:
        for line in f:
            parts = line.split()
            if len(parts) < 2 or "(" in parts[0]:
                continue
            phones = tuple(s.rstrip("012") for s in parts[1:])
            if all(ph.is_phone(x) and x != ph.SIL for x in phones):
                lex.setdefault(parts[0].lower(), phones)
    return lex


def _common_looking(word: str, pron: tuple[str, ...]) -> bool:
    """Heuristic filter: plain alphabetic words of ordinary shape (no acronyms, no junk)."""
    if not _ALPHA.match(word):
        return False
    if len(word) == 1:
        return word in ("a", "i")
    if len(word) < 2 or len(word) > 11 or not (_VOWEL_LETTERS & set(word)):
        return False
    if re.search(r"(.)\1\1", word) or re.search(r"[^aeiouy]{5}", word):
        return False
    # Pronunciation length should match spelling length (spelled-out acronyms do not).
    return 0.45 <= len(pron) / len(word) <= 1.4


# Unigram log-probability floor (pocketsphinx logmath units, base 1.0001) for a word to
# count as common: about 8e-7, which keeps ~20k words and drops most rare names.
MIN_UNIGRAM_LOGPROB = -140000


def _unigram_scorer():
    """Unigram log-prob of a word from pocketsphinx's en-us LM, or None if unavailable."""
    try:
        import pocketsphinx

        lm_path = Path(pocketsphinx.get_model_path()) / "en-us" / "en-us.lm.bin"
        if not lm_path.is_file():
            return None
        lm = pocketsphinx.NGramModel(pocketsphinx.Config(),
                                     pocketsphinx.Decoder(loglevel="FATAL").logmath, str(lm_path))
        return lambda w: lm.prob([w])
    except Exception:  # any API difference: fall back to spelling heuristics only
        return None


@functools.lru_cache(maxsize=2)
def vocabulary(path: str | None = None) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """Common-looking words with pronunciations, sorted (deterministic).

    Spelling heuristics plus, where pocketsphinx's language model loads, a unigram
    frequency floor (:data:`MIN_UNIGRAM_LOGPROB`) so that rare names are left out.
    """
    lex = load_lexicon(path)
    words = sorted((w, p) for w, p in lex.items() if _common_looking(w, p))
    score = _unigram_scorer()
    if score is not None:
        frequent = [(w, p) for w, p in words if score(w) > MIN_UNIGRAM_LOGPROB]
        if len(frequent) > 2000:
            words = frequent
    return tuple(words)


def sentence_phones(words: list[str], lexicon: dict[str, tuple[str, ...]]) -> list[str]:
    """Phones of a word sequence with ``sil`` at both ends (unknown words are skipped)."""
    out = [ph.SIL]
    for w in words:
        out.extend(lexicon.get(w.lower().strip("'"), ()))
    out.append(ph.SIL)
    return out


def _units(phones: list[str]) -> tuple[list[str], list[tuple[str, str]]]:
    return [p for p in phones if p != ph.SIL], list(zip(phones, phones[1:]))


def _weight(unit: str | tuple[str, str]) -> float:
    ps = unit if isinstance(unit, tuple) else (unit,)
    return 2.0 if any(p in ph.BILABIAL or p in ph.ROUNDED for p in ps) else 1.0


@dataclass
class _Coverage:
    phones: Counter = field(default_factory=Counter)
    diphones: Counter = field(default_factory=Counter)

    def gain(self, phones: list[str]) -> float:
        mono, di = _units(phones)
        seen_p, seen_d = Counter(), Counter()
        g = 0.0
        for u in mono:
            g += _weight(u) / (1 + self.phones[u] + seen_p[u])
            seen_p[u] += 1
        for u in di:
            g += 2.0 * _weight(u) / (1 + self.diphones[u] + seen_d[u])
            seen_d[u] += 1
        return g

    def add(self, phones: list[str]) -> None:
        mono, di = _units(phones)
        self.phones.update(mono)
        self.diphones.update(di)


def estimate_seconds(phones: list[str]) -> float:
    """Rough spoken duration of a phone sequence."""
    return 0.3 + SECONDS_PER_PHONE * sum(p != ph.SIL for p in phones)


def generate_sentences(n: int, seed: int = 0, min_words: int = 3, max_words: int = 14,
                       candidates: int = 48, min_seconds: float = 2.0,
                       max_seconds: float = 12.0, comma_prob: float = 0.12) -> list[str]:
    """``n`` seeded pseudo-sentences chosen greedily for phone and diphone coverage.

    Each slot draws a word count in ``[min_words, max_words]`` and ``candidates`` random
    sentences of that length whose estimated duration lies in ``[min_seconds,
    max_seconds]``; the candidate with the largest coverage gain wins. Commas (spoken as
    short pauses) are sprinkled with probability ``comma_prob`` per word gap.
    """
    if n < 0 or min_words < 1 or max_words < min_words:
        raise ValueError("need n >= 0 and 1 <= min_words <= max_words")
    rng = random.Random(seed)
    vocab = vocabulary()
    cov = _Coverage()
    out: list[str] = []
    for _ in range(n):
        k = rng.randint(min_words, max_words)
        best, best_gain, tried = None, -1.0, 0
        for _ in range(candidates * 4):  # draws outside the length range do not count
            picks = [vocab[rng.randrange(len(vocab))] for _ in range(k)]
            phones = [ph.SIL] + [p for _, pron in picks for p in pron] + [ph.SIL]
            if not min_seconds <= estimate_seconds(phones) <= max_seconds:
                continue
            g = cov.gain(phones)
            if g > best_gain:
                best, best_gain = (picks, phones), g
            tried += 1
            if tried >= candidates:
                break
        if best is None:  # length constraints unreachable for this k: take any draw
            picks = [vocab[rng.randrange(len(vocab))] for _ in range(k)]
            best = (picks, [ph.SIL] + [p for _, pr in picks for p in pr] + [ph.SIL])
        picks, phones = best
        cov.add(phones)
        words = [w for w, _ in picks]
        text = words[0].capitalize()
        for w in words[1:]:
            text += ("," if len(words) > 5 and rng.random() < comma_prob else "") + " " + w
        out.append(text + ".")
    return out


def coverage_report(sentences: list[str]) -> dict:
    """Phone and diphone coverage of ``sentences`` (pronounced with the dictionary).

    Diphones include word-boundary pairs and ``sil`` at sentence ends; the fraction is
    over the 39x39 non-silent pairs (not all are possible in English).
    """
    lex = load_lexicon()
    cov = _Coverage()
    n_words = unknown = 0
    seconds = 0.0
    for s in sentences:
        words = _WORD_RE.findall(s)
        n_words += len(words)
        unknown += sum(w.lower().strip("'") not in lex for w in words)
        phones = sentence_phones(words, lex)
        seconds += estimate_seconds(phones)
        cov.add(phones)
    speech_di = {d for d in cov.diphones if ph.SIL not in d}
    n_ph = len(ph.ARPABET)
    return {
        "sentences": len(sentences),
        "words": n_words,
        "unknown_words": unknown,
        "estimated_seconds": round(seconds, 1),
        "phones_covered": len(cov.phones),
        "phone_coverage": len(cov.phones) / n_ph,
        "missing_phones": sorted(set(ph.ARPABET) - set(cov.phones)),
        "diphones_covered": len(speech_di),
        "diphone_coverage": len(speech_di) / (n_ph * n_ph),
        "rarest_phones": sorted(cov.phones.items(), key=lambda kv: (kv[1], kv[0]))[:5],
        "bilabial_tokens": sum(cov.phones[p] for p in ph.BILABIAL),
        "rounded_tokens": sum(cov.phones[p] for p in ph.ROUNDED),
    }


@dataclass
class TextFileResult:
    """Sentences read from a user text file, with what was dropped."""

    sentences: list[str]
    skipped_words: dict[int, list[str]]  # line number -> words missing from the dictionary
    skipped_lines: list[int]  # lines that had no known word left

    def report(self) -> str:
        """One-line summary for the console."""
        n = sum(len(v) for v in self.skipped_words.values())
        return (f"{len(self.sentences)} sentences; skipped {n} words not in the dictionary "
                f"on {len(self.skipped_words)} lines; {len(self.skipped_lines)} lines dropped")


def read_text_file(path: str | Path) -> TextFileResult:
    """One sentence per line; words missing from the dictionary are reported and dropped.

    Raises :class:`TextFileError` if the file is missing, unreadable, empty, or has no
    word the dictionary knows.
    """
    p = Path(path)
    try:
        raw = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TextFileError(f"{p}: text file not found; give a UTF-8 file, one sentence a line") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TextFileError(f"{p}: cannot read ({type(exc).__name__}); save it as UTF-8 text") from None
    lines = [ln.strip() for ln in raw.splitlines()]
    if not any(lines):
        raise TextFileError(f"{p}: text file is empty; put one sentence on each line")
    lex = load_lexicon()
    sentences, skipped, dropped = [], {}, []
    for i, line in enumerate(lines, start=1):
        if not line:
            continue
        tokens = line.split()
        keep, miss = [], []
        for tok in tokens:
            words = _WORD_RE.findall(tok)
            if words and all(w.lower().strip("'") in lex for w in words):
                keep.append(tok)
            elif words:
                miss.append(tok)
        if miss:
            skipped[i] = miss
        if keep:
            sentences.append(" ".join(keep))
        else:
            dropped.append(i)
    if not sentences:
        raise TextFileError(f"{p}: no line has a word from the pronunciation dictionary; "
                            "write plain English sentences")
    return TextFileResult(sentences, skipped, dropped)
