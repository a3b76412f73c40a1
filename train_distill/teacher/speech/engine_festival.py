"""festival: a Scheme script run with ``festival -b`` saves the wave and the segments."""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections import Counter

from anytalk_rt.train_distill.teacher.speech import phones as ph
from anytalk_rt.train_distill.teacher.speech.engine_base import (Engine, Utterance, Voice, finalize_phones,
                                                                  reproducibility, to_16k, voice_id)

_GENDER = {"kal_diphone": "male", "ked_diphone": "male", "rab_diphone": "male",
           "don_diphone": "male"}
# (Duration_Stretch, target f0 mean Hz or None for the voice default)
_SETTINGS = [(1.0, None), (0.85, 125), (1.2, 95)]
_MARK = "ANYTALK_PHONESET"


def scheme_string(text: str) -> str:
    """Quote text as a Scheme string literal."""
    t = " ".join("".join(c if c.isprintable() else " " for c in text).split()) or "."
    return '"' + t.replace("\\", "\\\\").replace('"', '\\"') + '"'


def parse_segs(text: str) -> list[tuple[str, float]]:
    """Parse an ``utt.save.segs`` file into (phone, end time) pairs (header skipped)."""
    out, body = [], False
    for line in text.splitlines():
        if line.strip() == "#":
            body = True
            continue
        parts = line.split()
        if body and len(parts) >= 3:
            try:
                out.append((parts[2], float(parts[0])))
            except ValueError:
                continue
    return out


class FestivalEngine(Engine):
    """festival's installed English voices (kal_diphone on Debian)."""

    name = "festival"

    def __init__(self, exe: str = "festival") -> None:
        self.exe = exe
        self._voices: list[Voice] | None = None
        self._installed_cache: list[str] | None = None

    def available(self) -> bool:
        return shutil.which(self.exe) is not None and bool(self._installed())

    def unavailable_reason(self) -> str:
        return "festival (with an English voice) not on PATH (apt-get install festival)"

    def _run(self, script: str, timeout: float = 120) -> subprocess.CompletedProcess:
        with tempfile.NamedTemporaryFile("w", suffix=".scm", delete=False) as f:
            f.write(script)
        try:
            return subprocess.run([self.exe, "-b", f.name], capture_output=True, text=True,
                                  timeout=timeout)
        finally:
            os.unlink(f.name)

    def _installed(self) -> list[str]:
        if self._installed_cache is None:
            try:
                r = self._run("(print (voice.list))\n", timeout=30)
                names = r.stdout.strip().strip("()").split()
            except (OSError, subprocess.TimeoutExpired):
                names = []
            # Only English voices with a phoneset we map.
            self._installed_cache = [n for n in names if n in _GENDER or n.endswith("_diphone")]
        return self._installed_cache

    def voices(self) -> list[Voice]:
        if self._voices is None:
            out = []
            for stretch, f0 in _SETTINGS:
                for name in self._installed():
                    settings = {"voice": name, "duration_stretch": stretch, "f0_mean": f0}
                    out.append(Voice(voice_id("festival", name, {"duration_stretch": stretch,
                                                                 "f0_mean": f0}),
                                     "festival", f"festival:{name}", _GENDER.get(name), settings))
            self._voices = out
        return self._voices

    def synthesize(self, text: str, voice: Voice | None = None) -> Utterance:
        import soundfile as sf

        voice = voice or self.default_voice()
        s = voice.settings
        name = s.get("voice", "kal_diphone")
        if not name.replace("_", "").isalnum():
            raise ValueError(f"bad festival voice name {name!r}")
        with tempfile.TemporaryDirectory(prefix="anytalk-festival-") as tmp:
            wav, segs_path = os.path.join(tmp, "out.wav"), os.path.join(tmp, "out.segs")
            lines = [f"(voice_{name})",
                     f"(Parameter.set 'Duration_Stretch {float(s.get('duration_stretch', 1.0))})"]
            if s.get("f0_mean"):
                f0 = float(s["f0_mean"])
                # Linear-regression intonation: move the target mean, keep the model's.
                lines.append(f"(set! int_lr_params (list (list 'target_f0_mean {f0}) "
                             f"(list 'target_f0_std {f0 * 0.15:.1f}) (list 'model_f0_mean 170) "
                             "(list 'model_f0_std 34)))")
            lines += [f'(print (list "{_MARK}" (cadr (assoc \'name (PhoneSet.description \'(name))))))',
                      f"(set! utt1 (SynthText {scheme_string(text)}))",
                      f'(utt.save.wave utt1 "{wav}" \'riff)',
                      f'(utt.save.segs utt1 "{segs_path}")']
            r = self._run("\n".join(lines) + "\n")
            if r.returncode != 0 or not (os.path.isfile(wav) and os.path.isfile(segs_path)):
                raise RuntimeError(f"festival failed for voice {voice.id}: "
                                   f"{(r.stderr or r.stdout).strip()[:200]}")
            raw, sr = sf.read(wav, dtype="float32", always_2d=False)
            with open(segs_path, encoding="utf-8", errors="replace") as f:
                ends = parse_segs(f.read())
        phoneset = "radio"
        for line in r.stdout.splitlines():
            if _MARK in line:
                phoneset = line.replace(_MARK, "").strip('()" ').strip()
        table = "festival_mrpa" if phoneset == "mrpa" else "festival"
        segs, t0 = [], 0.0
        for sym, t1 in ends:
            if t1 > t0:
                segs.append((sym, t0, t1))
                t0 = t1
        unknown: Counter = Counter()
        phones = ph.map_segments(table, segs, unknown)
        audio16 = to_16k(raw if raw.ndim == 1 else raw.mean(axis=1), sr)
        duration = len(audio16) / 16000
        return Utterance(audio=audio16, phones=finalize_phones(phones, duration),
                         engine=self.name, voice=voice, speaker=voice.speaker, text=text,
                         meta={"source_sample_rate": int(sr), "phoneset": phoneset,
                               "raw_symbols": [n for n, _, _ in segs],
                               "unknown_symbols": dict(unknown),
                               **reproducibility()})  # a fresh festival process per utterance: no state carried
