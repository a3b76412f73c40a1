"""Forced alignment of real speech + transcript with pocketsphinx 5.x (en-US model).

Two passes: ``set_align_text`` (word grammar) decode, then ``set_alignment`` decode for
phone segments. Pauses the word grammar folded into a neighbouring phone are carved
out as ``sil`` from the signal energy. Failures (unreadable audio, words missing from
the dictionary, transcript that does not fit the audio) raise :class:`AlignmentError`;
:func:`scan_corpus` turns them into per-file results and carries on.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from anytalk_rt.errors import AudioError

from anytalk_rt.train_distill.teacher.speech import phones as ph
from anytalk_rt.train_distill.teacher.speech.engine_base import SAMPLE_RATE, Segment, finalize_phones, to_16k

FRAME_S = 0.01  # pocketsphinx frame rate: 100 fps
MAX_PHONE_S = 1.0  # a non-silent phone longer than this means the transcript does not fit
MAX_SPEECH_IN_SIL = 0.2  # more loud frames than this aligned to silence: transcript too short
_WORD_RE = re.compile(r"[a-z']+")


class AlignmentError(AudioError):
    """One file could not be aligned (the message says why and what to do)."""


@dataclass
class AlignResult:
    """Outcome of aligning one file; ``ok=False`` carries a one-line ``reason``."""

    audio_path: str
    transcript: str
    ok: bool
    reason: str = ""
    phones: list[Segment] = field(default_factory=list)
    words: list[Segment] = field(default_factory=list)
    duration: float = 0.0
    speaker: str = ""
    audio: np.ndarray | None = None

    def to_utterance(self):
        """As an :class:`~.engines.Utterance` (engine ``"aligned"``); needs ``keep_audio``."""
        from anytalk_rt.train_distill.teacher.speech.engine_base import Utterance

        if not self.ok or self.audio is None:
            why = self.reason or "scan with keep_audio=True"
            raise AlignmentError(f"{self.audio_path}: no aligned audio ({why})")
        return Utterance(audio=self.audio, phones=self.phones, engine="aligned", voice=None,
                         speaker=self.speaker, text=self.transcript, words=self.words,
                         meta={"source_file": self.audio_path})


def normalize_transcript(text: str) -> list[str]:
    """Lower-case words (letters and apostrophes) of a transcript."""
    return _WORD_RE.findall(text.lower().replace("’", "'"))


def _strip_variant(word: str) -> str:
    return re.sub(r"\(\d+\)$", "", word)


def _frame_db(audio: np.ndarray) -> np.ndarray:
    hop = int(SAMPLE_RATE * FRAME_S)
    n = len(audio) // hop
    frames = audio[: n * hop].reshape(n, hop).astype(np.float64)
    return 10 * np.log10(np.mean(frames ** 2, axis=1) + 1e-12)


def _speech_in_silence(phones: list[Segment], audio: np.ndarray) -> float:
    """Fraction of loud frames (within 20 dB of the loudest) that the alignment calls silence."""
    db = _frame_db(audio)
    if db.size == 0:
        return 0.0
    loud = db > np.percentile(db, 98) - 20.0
    sil = np.zeros_like(loud)
    for p, s, e in phones:
        if p == ph.SIL:
            sil[int(round(s / FRAME_S)):int(round(e / FRAME_S))] = True
    return float((loud & sil).sum() / max(loud.sum(), 1))


def _carve_silences(phones: list[Segment], audio: np.ndarray, min_sil: float = 0.15,
                    min_sil_stop: float = 0.3) -> list[Segment]:
    """Split pauses (long low-energy runs) out of aligned phones as ``sil``.

    A stop's or affricate's closure is silent by nature, so those phones need a much
    longer quiet run (``min_sil_stop``) before a pause is assumed.
    """
    db = _frame_db(audio)
    n = db.size
    if n == 0:
        return phones
    quiet = db < max(np.percentile(db, 95) - 40.0, -70.0)
    out: list[Segment] = []
    for p, s, e in phones:
        need = min_sil_stop if p in ph.STOPS or p in ph.AFFRICATES else min_sil
        if p == ph.SIL or e - s < need:
            out.append((p, s, e))
            continue
        i0, i1 = int(round(s / FRAME_S)), min(int(round(e / FRAME_S)), n)
        q = quiet[i0:i1]
        # Longest quiet run inside this phone.
        best, start = (0, 0), None
        for k, v in enumerate(np.append(q, False)):
            if v and start is None:
                start = k
            elif not v and start is not None:
                if k - start > best[1] - best[0]:
                    best = (start, k)
                start = None
        if (best[1] - best[0]) * FRAME_S < need:
            out.append((p, s, e))
            continue
        qs, qe = s + best[0] * FRAME_S, s + best[1] * FRAME_S
        keep = 0.04  # keep the phone's own core (stop closure / release)
        if qs - s < keep and e - qe >= keep:  # quiet at the start: pause before the phone
            out += [(ph.SIL, s, qe - keep), (p, qe - keep, e)] if qe - keep > s else [(p, s, e)]
        else:  # quiet at the end or middle: pause after the phone
            cut = max(qs, s + keep)
            out += [(p, s, cut), (ph.SIL, cut, e)] if e > cut else [(p, s, e)]
    return ph.merge_silences(out)


class Aligner:
    """A pocketsphinx decoder reused across files (creating one costs ~0.3 s)."""

    def __init__(self) -> None:
        from anytalk_rt.errors import require

        ps = require("pocketsphinx", "teacher")
        # bestpath off: its lattice rescoring can end the word path a frame early, which
        # makes the second (state) alignment pass fail at the last frame. Default beams
        # first (strict); wide beams as a retry for synthetic or unusual voices. Batch CMN
        # makes each file's result independent of the files decoded before it.
        common = {"loglevel": "FATAL", "bestpath": False, "cmn": "batch"}
        self._decoders = [ps.Decoder(**common),
                          ps.Decoder(**common, beam=1e-80, wbeam=1e-60, pbeam=1e-80)]
        self._decoder = self._decoders[0]

    def missing_words(self, words: list[str]) -> list[str]:
        """Words of the transcript that the pronunciation dictionary lacks."""
        return sorted({w for w in words if self._decoder.lookup_word(w) is None})

    @staticmethod
    def _decode(d, pcm: bytes, words: list[str], name: str):
        """Both passes with one decoder: (alignment or None, reason)."""
        try:
            d.set_align_text(" ".join(words))
            d.start_utt()
            d.process_raw(pcm, full_utt=True)
            d.end_utt()
            hyp = d.hyp()
            got = [] if hyp is None else [_strip_variant(w) for w in hyp.hypstr.split()]
            if got != words:
                return None, (f"{name}: transcript does not match the audio (recognised "
                              f"{len(got)} of {len(words)} words); check the text file")
            d.set_alignment()
            d.start_utt()
            d.process_raw(pcm, full_utt=True)
            d.end_utt()
            return d.get_alignment(), ""
        except RuntimeError as exc:
            return None, (f"{name}: alignment failed ({exc}); the transcript probably "
                          "does not match the audio")

    def align(self, audio: np.ndarray, transcript: str, sample_rate: int = SAMPLE_RATE,
              name: str = "<audio>") -> tuple[list[Segment], list[Segment]]:
        """Phone and word segments for ``audio`` speaking ``transcript``.

        Raises :class:`AlignmentError` if the transcript is empty, has words missing from
        the dictionary, or does not fit the audio.
        """
        x = to_16k(np.asarray(audio, dtype=np.float32), sample_rate)
        duration = len(x) / SAMPLE_RATE
        words = normalize_transcript(transcript)
        if not words:
            raise AlignmentError(f"{name}: empty transcript; give the words spoken in the audio")
        if duration < 0.1:
            raise AlignmentError(f"{name}: audio is shorter than 0.1 s; use a real recording")
        missing = self.missing_words(words)
        if missing:
            raise AlignmentError(f"{name}: words not in the pronunciation dictionary: "
                                 f"{' '.join(missing[:8])}; respell them or drop the file")
        pcm = (np.clip(x, -1, 1) * 32767).astype(np.int16).tobytes()
        al, why = None, ""
        for d in self._decoders:
            al, why = self._decode(d, pcm, words, name)
            if al is not None:
                break
        if al is None:
            raise AlignmentError(why)
        raw, word_segs = [], []
        for w in al:
            ws, we = w.start * FRAME_S, (w.start + w.duration) * FRAME_S
            wname = _strip_variant(w.name)
            if wname not in ("<s>", "</s>", "<sil>") and not wname.startswith("++"):
                word_segs.append((wname, ws, we))
            for p in w:
                raw.append((p.name, p.start * FRAME_S, (p.start + p.duration) * FRAME_S))
        phones = ph.map_segments("pocketsphinx", raw)
        unexplained = _speech_in_silence(phones, x)
        if unexplained > MAX_SPEECH_IN_SIL:
            raise AlignmentError(f"{name}: transcript does not match the audio ({unexplained:.0%} "
                                 "of the speech aligned to silence); check the text file")
        phones = finalize_phones(_carve_silences(phones, x), duration)
        longest = max(((e - s, p) for p, s, e in phones if p != ph.SIL), default=(0.0, ""))
        if longest[0] > MAX_PHONE_S:
            raise AlignmentError(f"{name}: phone {longest[1]} aligned to {longest[0]:.1f} s; the "
                                 "transcript probably misses words spoken in the audio")
        return phones, word_segs


def align(audio: np.ndarray, transcript: str, sample_rate: int = SAMPLE_RATE) -> list[Segment]:
    """Phone segments (ARPABET, contiguous, 0..duration) of ``audio`` speaking ``transcript``."""
    return _default_aligner().align(audio, transcript, sample_rate)[0]


_ALIGNER: Aligner | None = None


def _default_aligner() -> Aligner:
    global _ALIGNER
    if _ALIGNER is None:
        _ALIGNER = Aligner()
    return _ALIGNER


def read_wav(path: Path) -> tuple[np.ndarray, int]:
    """Mono float32 audio of a sound file; :class:`AlignmentError` if unreadable/empty."""
    import soundfile as sf

    try:
        x, sr = sf.read(str(path), dtype="float32", always_2d=True)
    except Exception as exc:  # soundfile raises several types for corrupt files
        raise AlignmentError(f"{path}: unreadable audio ({type(exc).__name__}); "
                             "re-export it as 16-bit PCM WAV") from None
    if x.size == 0:
        raise AlignmentError(f"{path}: audio file has no samples; re-export it")
    return x.mean(axis=1), int(sr)


def corpus_pairs(folder: Path) -> Iterator[tuple[Path, str, str]]:
    """(audio path, transcript, speaker) for every utterance in ``folder`` (recursive).

    Two layouts: ``name.wav`` (or .flac) next to ``name.txt``; LibriSpeech-style
    ``*.trans.txt`` lines ``<utt-id> <TEXT>`` naming ``<utt-id>.flac``/``.wav`` in the
    same folder. An audio file without a transcript is yielded with transcript ``""``.
    """
    folder = Path(folder)
    seen: set[Path] = set()
    for trans in sorted(folder.rglob("*.trans.txt")):
        for line in trans.read_text(encoding="utf-8", errors="replace").splitlines():
            parts = line.strip().split(maxsplit=1)
            if not parts:
                continue
            uid = parts[0]
            audio = next((trans.parent / f"{uid}{ext}" for ext in (".flac", ".wav")
                          if (trans.parent / f"{uid}{ext}").exists()), trans.parent / f"{uid}.flac")
            seen.add(audio)
            speaker = uid.split("-")[0]
            yield audio, parts[1] if len(parts) > 1 else "", speaker
    for audio in sorted(list(folder.rglob("*.wav")) + list(folder.rglob("*.flac"))):
        if audio in seen:
            continue
        txt = audio.with_suffix(".txt")
        text = txt.read_text(encoding="utf-8", errors="replace") if txt.exists() else ""
        yield audio, text, audio.parent.name


def scan_corpus(folder: str | Path, keep_audio: bool = False,
                aligner: Aligner | None = None) -> list[AlignResult]:
    """Align every WAV/FLAC + transcript pair under ``folder``; failures are per file.

    Returns one :class:`AlignResult` per audio file (``ok=False`` with a reason for
    unreadable audio, a missing/empty transcript, unknown words or alignment failure).
    Raises :class:`AlignmentError` only if ``folder`` is not a directory or has no audio.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise AlignmentError(f"{folder}: not a folder; give a folder of WAV + TXT files")
    aligner = aligner or _default_aligner()
    results = []
    for audio_path, text, speaker in corpus_pairs(folder):
        res = AlignResult(str(audio_path), text.strip(), ok=False, speaker=speaker)
        try:
            if not audio_path.exists():
                raise AlignmentError(f"{audio_path}: listed in a transcript but missing")
            if not text.strip():
                raise AlignmentError(f"{audio_path}: no transcript (add {audio_path.stem}.txt)")
            x, sr = read_wav(audio_path)
            phones, words = aligner.align(x, text, sr, name=str(audio_path))
            res.ok, res.phones, res.words = True, phones, words
            res.duration = phones[-1][2]
            if keep_audio:
                res.audio = to_16k(x, sr)
        except AlignmentError as exc:
            res.reason = str(exc)
        results.append(res)
    if not results:
        raise AlignmentError(f"{folder}: no .wav/.flac files found; add WAV + TXT pairs")
    return results
