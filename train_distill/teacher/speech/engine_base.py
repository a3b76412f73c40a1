"""TTS engines that report phone timings: the common interface every engine implements.

Each engine lives in its own module (``engine_piper``, ``engine_espeak``, ``engine_flite``,
``engine_festival``); :mod:`.engines` is the registry that finds the working ones.

Every :class:`Utterance` has 16 kHz mono float32 audio and ARPABET phones (see
:mod:`.phones`) that are contiguous and cover the audio from 0 to its duration, with
leading/trailing silence as ``sil``.
"""
from __future__ import annotations

import dataclasses
import json
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anytalk_rt.timebase import SAMPLE_RATE
from anytalk_rt.train_distill.teacher.speech import phones as ph

Segment = tuple[str, float, float]


@dataclass(frozen=True)
class Voice:
    """One speaking voice of an engine with its settings.

    ``id`` is unique across engines (``engine:speaker:settings``); ``speaker`` names the
    underlying timbre (rate/pitch variants of one speaker share it, so a held-out split
    can hold out whole speakers).
    """

    id: str
    engine: str
    speaker: str
    gender: str | None = None  # "male" | "female" | None if unknown
    settings: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)

    def with_settings(self, **settings: Any) -> "Voice":
        """A copy with some settings changed (the id is rebuilt from the settings)."""
        merged = {**self.settings, **settings}
        return dataclasses.replace(self, id=voice_id(self.engine, self.speaker, merged),
                                   settings=merged)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form for manifests."""
        return {"id": self.id, "engine": self.engine, "speaker": self.speaker,
                "gender": self.gender, "settings": dict(self.settings)}


def voice_id(engine: str, speaker: str, settings: dict[str, Any]) -> str:
    """Build a stable voice id from its parts."""
    tail = ",".join(f"{k}={settings[k]}" for k in sorted(settings))
    return f"{engine}:{speaker}" + (f":{tail}" if tail else "")


@dataclass
class Utterance:
    """Synthesised (or aligned) speech with phone timings."""

    audio: np.ndarray  # float32 (T,) at SAMPLE_RATE
    phones: list[Segment]
    engine: str
    voice: Voice | None
    speaker: str
    text: str = ""
    words: list[Segment] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    sample_rate: int = SAMPLE_RATE

    @property
    def duration(self) -> float:
        """Audio duration in seconds."""
        return len(self.audio) / self.sample_rate

    def phone_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(labels str, start float64, end float64) arrays, as the teacher store keeps them."""
        labels = np.array([p for p, _, _ in self.phones], dtype=str)
        start = np.array([s for _, s, _ in self.phones], dtype=np.float64)
        end = np.array([e for _, _, e in self.phones], dtype=np.float64)
        return labels, start, end

    def meta_json(self) -> str:
        """Provenance as one JSON string."""
        return json.dumps({"engine": self.engine, "speaker": self.speaker,
                           "voice": self.voice.to_dict() if self.voice else None,
                           "text": self.text, **self.meta}, sort_keys=True)


class Engine(ABC):
    """A TTS engine with phone timings."""

    name: str = ""

    @abstractmethod
    def available(self) -> bool:
        """True if the engine can run here (checked at run time, never raises)."""

    def unavailable_reason(self) -> str:
        """Why :meth:`available` is False (one line); engines set ``_reason`` when they know."""
        return getattr(self, "_reason", None) or "not installed"

    @abstractmethod
    def voices(self) -> list[Voice]:
        """All voices/variants this engine offers here, in a deterministic order."""

    @abstractmethod
    def synthesize(self, text: str, voice: Voice | None = None) -> Utterance:
        """Speak ``text`` with ``voice`` (default: the first voice)."""

    def default_voice(self) -> Voice:
        """The first voice."""
        return self.voices()[0]


# --- helpers shared by the adapters ----------------------------------------------------

def to_16k(audio: np.ndarray, sr: int) -> np.ndarray:
    """Resample mono audio to 16 kHz with a polyphase anti-aliasing filter (float32)."""
    from math import gcd

    from scipy.signal import resample_poly

    x = np.asarray(audio, dtype=np.float32).reshape(-1)
    if sr == SAMPLE_RATE:
        return x.copy()
    g = gcd(SAMPLE_RATE, sr)
    y = resample_poly(x.astype(np.float64), SAMPLE_RATE // g, sr // g)
    return np.clip(y, -1.0, 1.0).astype(np.float32)


def reproducibility(reason: str = "") -> dict[str, Any]:
    """Utterance meta saying whether its audio is a function of (text, voice) alone.

    ``reason`` (empty when it is) says why not; the build copies both keys into each clip's
    provenance so a set records which clips a rebuild would give byte-identical.
    """
    return {"reproducible": True} if not reason else {"reproducible": False, "not_reproducible": reason}


def finalize_phones(segments: list[Segment], duration: float) -> list[Segment]:
    """Make phone segments contiguous and exactly cover ``[0, duration]``.

    Gaps become ``sil`` (or are closed if tiny), segments past the end are clipped (a
    trailing pause the engine reported but did not render), a shortfall at the end is
    filled with ``sil``, zero-length segments are dropped, adjacent ``sil`` merged.
    Gaps under 1 ms are closed rather than filled.
    """
    out: list[Segment] = []
    t = 0.0
    for p, s, e in segments:
        s = max(s, t)
        e = min(e, duration)
        if e <= s + 1e-6:
            continue
        if s > t + 1e-3:
            out.append((ph.SIL, t, s))
        elif out:
            s = t  # close sub-millisecond gaps
        elif s > 0:
            out.append((ph.SIL, 0.0, s))
        out.append((p, s, e))
        t = e
    if duration > t + 1e-6:
        out.append((ph.SIL, t, duration))
    out = ph.merge_silences(out)
    if out:
        p, s, _ = out[-1]
        out[-1] = (p, s, duration)
    else:
        out = [(ph.SIL, 0.0, duration)]
    return out


def check_utterance(utt: Utterance, tol: float = 0.03) -> list[str]:
    """Problems with an utterance's timings (empty list = fine)."""
    problems = []
    if utt.audio.dtype != np.float32 or utt.audio.ndim != 1:
        problems.append("audio is not float32 mono")
    if utt.sample_rate != SAMPLE_RATE:
        problems.append(f"sample rate {utt.sample_rate} != {SAMPLE_RATE}")
    if not utt.phones:
        return problems + ["no phones"]
    if abs(utt.phones[0][1]) > 1e-6:
        problems.append(f"first phone starts at {utt.phones[0][1]:.3f}s, not 0")
    if abs(utt.phones[-1][2] - utt.duration) > tol:
        problems.append(f"phones end at {utt.phones[-1][2]:.3f}s, audio {utt.duration:.3f}s")
    for (p0, _, e0), (p1, s1, _) in zip(utt.phones, utt.phones[1:]):
        if abs(s1 - e0) > 1e-6:
            problems.append(f"gap/overlap between {p0} and {p1} at {e0:.3f}s")
            break
    bad = sorted({p for p, _, _ in utt.phones if not ph.is_phone(p)})
    if bad:
        problems.append(f"phones outside the inventory: {bad}")
    return problems


# --- registry -----------------------------------------------------------------------------
