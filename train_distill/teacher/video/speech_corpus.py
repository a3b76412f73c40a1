"""Speech corpus for a CsF bundle: scan a folder for speech files and pick clips balanced by speaker."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.train_distill.teacher.video.bundle_format import AUDIO_EXTENSIONS, BundleError


@dataclass
class SpeechFile:
    """One candidate speech file of a corpus."""

    path: Path
    speaker: str
    duration: float
    text: str = ""


@dataclass
class ScanResult:
    """Candidates of :func:`scan_speech` and the files that could not be used."""

    files: list[SpeechFile] = field(default_factory=list)
    unreadable: list[tuple[str, str]] = field(default_factory=list)


def _duration(path: Path) -> float:
    """Seconds of audio from the file header (soundfile), else by decoding it."""
    try:
        import soundfile as sf

        info = sf.info(str(path))
        if info.frames > 0 and info.samplerate > 0:
            return info.frames / info.samplerate
    except Exception:  # soundfile raises several types; fall back to a full read
        pass
    from anytalk_rt.runtime.audio_io import read_audio

    x, sr = read_audio(path)
    return x.shape[0] / sr


def _manifest_entries(folder: Path, manifest: Path) -> Iterable[tuple[Path, str, str]]:
    """(audio, transcript, speaker) from a JSON-lines manifest ``{"audio", "speaker", "text"}``."""
    try:
        lines = manifest.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BundleError(f"{manifest}: cannot read the speaker manifest ({exc})") from None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            e = json.loads(line)
            rel = e.get("audio") or e.get("path")
            speaker = str(e["speaker"])
        except (ValueError, KeyError, AttributeError, TypeError):
            raise BundleError(f"{manifest}:{n}: each line must be JSON with 'audio' and 'speaker'") from None
        p = Path(rel)
        yield (p if p.is_absolute() else folder / p), str(e.get("text", "")), speaker


def scan_speech(folder: str | os.PathLike, manifest: str | os.PathLike | None = None) -> ScanResult:
    """Speech files under ``folder`` (recursive) with speaker, duration and transcript.

    Speakers come from ``manifest`` (JSON lines ``{"audio", "speaker", "text"?}``) when
    given, else LibriSpeech ``*.trans.txt`` ids (``<speaker>-<chapter>-<n>``), else the
    parent folder's name. Transcripts are optional (``name.txt`` next to the audio).
    """
    root = Path(folder)
    if not root.is_dir():
        raise BundleError(f"{root}: speech folder not found; give a folder of WAV/FLAC files")
    if manifest is not None:
        pairs: Iterable[tuple[Path, str, str]] = _manifest_entries(root, Path(manifest))
    else:
        from anytalk_rt.train_distill.teacher.speech.align import corpus_pairs

        pairs = corpus_pairs(root)
    out = ScanResult()
    seen: set[Path] = set()
    for audio, text, speaker in pairs:
        if audio in seen:
            continue
        seen.add(audio)
        if audio.suffix.lower() not in AUDIO_EXTENSIONS:
            continue
        try:
            if not audio.is_file():
                raise AnyTalkError("listed but missing")
            d = _duration(audio)
        except AnyTalkError as exc:
            out.unreadable.append((str(audio), str(exc)))
            continue
        out.files.append(SpeechFile(audio, speaker or audio.parent.name, float(d), text.strip()))
    # Plain folders (no transcripts) are also found by corpus_pairs; .ogg/.mp3 are not.
    if manifest is None:
        for audio in sorted(p for ext in (".ogg", ".mp3") for p in root.rglob(f"*{ext}")):
            try:
                out.files.append(SpeechFile(audio, audio.parent.name, float(_duration(audio))))
            except AnyTalkError as exc:
                out.unreadable.append((str(audio), str(exc)))
    return out


def select_clips(files: Sequence[SpeechFile], n: int, min_s: float = 2.0, max_s: float = 12.0,
                 seed: int = 0) -> list[SpeechFile]:
    """Pick up to ``n`` files of ``min_s``..``max_s`` seconds, balanced by speaker, seeded.

    Speakers take turns (in a seeded order), each contributing its files in a seeded
    order, so per-speaker counts differ by at most one until a speaker runs out.
    """
    if n < 1:
        raise BundleError(f"--clips must be >= 1, got {n}")
    if not 0 < min_s <= max_s:
        raise BundleError(f"clip length range {min_s}..{max_s} s is empty")
    rng = np.random.default_rng(seed)
    by_speaker: dict[str, list[SpeechFile]] = {}
    for f in sorted(files, key=lambda f: (f.speaker, str(f.path))):
        if min_s <= f.duration <= max_s:
            by_speaker.setdefault(f.speaker, []).append(f)
    speakers = sorted(by_speaker)
    speakers = [speakers[i] for i in rng.permutation(len(speakers))]
    queues = {s: [by_speaker[s][i] for i in rng.permutation(len(by_speaker[s]))] for s in speakers}
    picked: list[SpeechFile] = []
    while len(picked) < n and any(queues.values()):
        for s in speakers:
            if queues[s] and len(picked) < n:
                picked.append(queues[s].pop(0))
    return picked


