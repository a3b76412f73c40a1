"""flite CLI: ``-psdur`` prints every phone with its end time."""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections import Counter

from anytalk_rt.train_distill.teacher.speech import phones as ph
from anytalk_rt.train_distill.teacher.speech.engine_base import (Engine, Utterance, Voice, finalize_phones,
                                                                  reproducibility, to_16k, voice_id)

# Full-domain voices and what is known about them; kal (8 kHz) is skipped for kal16.
_SPEAKERS = {"kal16": "male", "awb": "male", "rms": "male", "slt": "female"}
# Speaking-rate variants (flite's duration_stretch: >1 is slower).
_STRETCH = (1.0, 0.85, 1.2)


def parse_psdur(text: str) -> list[tuple[str, float]]:
    """Parse ``pau:0.220 b:0.309 ...`` into (phone, end time) pairs (bad tokens skipped)."""
    out = []
    for tok in text.split():
        name, sep, t = tok.rpartition(":")
        if not sep:
            continue
        try:
            out.append((name, float(t)))
        except ValueError:
            continue
    return out


def clean_text(text: str) -> str:
    """Text safe as one CLI argument (no leading dash, no control characters)."""
    t = " ".join("".join(c if c.isprintable() else " " for c in text).split())
    return t.lstrip("-") or "."


class FliteEngine(Engine):
    """flite voices kal16, awb, rms, slt (those this build has)."""

    name = "flite"

    def __init__(self, exe: str = "flite") -> None:
        self.exe = exe
        self._voices: list[Voice] | None = None

    def available(self) -> bool:
        return shutil.which(self.exe) is not None and bool(self._installed())

    def unavailable_reason(self) -> str:
        return "flite not on PATH (apt-get install flite)"

    def _installed(self) -> list[str]:
        try:
            r = subprocess.run([self.exe, "-lv"], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return []
        listed = r.stdout.replace("Voices available:", "").split()
        return [v for v in _SPEAKERS if v in listed]

    def voices(self) -> list[Voice]:
        if self._voices is None:
            out = []
            for stretch in _STRETCH:
                for spk in self._installed():
                    settings = {"voice": spk, "duration_stretch": stretch}
                    out.append(Voice(voice_id("flite", spk, {"duration_stretch": stretch}),
                                     "flite", f"flite:{spk}", _SPEAKERS[spk], settings))
            self._voices = out
        return self._voices

    def synthesize(self, text: str, voice: Voice | None = None) -> Utterance:
        import soundfile as sf

        voice = voice or self.default_voice()
        s = voice.settings
        with tempfile.TemporaryDirectory(prefix="anytalk-flite-") as tmp:
            wav = os.path.join(tmp, "out.wav")
            cmd = [self.exe, "-voice", s.get("voice", "kal16"),
                   "--setf", f"duration_stretch={float(s.get('duration_stretch', 1.0))}",
                   "-psdur", "-t", clean_text(text), "-o", wav]
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            if r.returncode != 0 or not os.path.isfile(wav):
                raise RuntimeError(f"flite failed for voice {voice.id}: {r.stderr.strip()[:200]}")
            raw, sr = sf.read(wav, dtype="float32", always_2d=False)
        ends = parse_psdur(r.stdout)
        segs, t0 = [], 0.0
        for name, t1 in ends:
            if t1 > t0:
                segs.append((name, t0, t1))
                t0 = t1
        unknown: Counter = Counter()
        phones = ph.map_segments("flite", segs, unknown)
        audio16 = to_16k(raw if raw.ndim == 1 else raw.mean(axis=1), sr)
        duration = len(audio16) / 16000
        # flite reports the final pause longer than it renders: clipping fixes the tail.
        return Utterance(audio=audio16, phones=finalize_phones(phones, duration),
                         engine=self.name, voice=voice, speaker=voice.speaker, text=text,
                         meta={"source_sample_rate": int(sr), "raw_symbols": [n for n, _, _ in segs],
                               "reported_end": ends[-1][1] if ends else 0.0,
                               "unknown_symbols": dict(unknown),
                               **reproducibility()})  # a fresh flite process per utterance: no state carried
