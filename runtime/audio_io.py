"""Read audio files robustly: any WAV/FLAC/OGG libsndfile decodes, a WAV fallback, clear errors.

Every failure is an :class:`~anytalk_rt.errors.AudioError` with a one-line message
that starts with the file name, says what is wrong and how to fix it.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from anytalk_rt.errors import AudioError
from anytalk_rt.runtime.resample import resample

#: Sample rates accepted from files (Hz), inclusive.
MIN_SAMPLE_RATE = 8000
MAX_SAMPLE_RATE = 192000
#: File name endings :func:`list_audio_files` picks up from folders.
AUDIO_EXTENSIONS = (".wav", ".wave", ".flac", ".ogg", ".oga", ".opus", ".mp3", ".aif",
                    ".aiff", ".aifc", ".au", ".caf", ".w64", ".rf64")

_FIX = "give a WAV, FLAC or OGG audio file"


def _describe_non_audio(head: bytes) -> str:
    """Name what a file that no decoder accepted looks like, from its first bytes."""
    if head.startswith(b"RIFF") or head.startswith(b"RIFX") or head.startswith(b"RF64"):
        return "corrupt or truncated WAV file (bad or incomplete header); re-export it"
    if head.startswith(b"fLaC"):
        return "corrupt or truncated FLAC file; re-export it"
    if head.startswith(b"OggS"):
        return "corrupt or truncated OGG file (or an unsupported codec); re-export it"
    if head.startswith(b"\x89PNG"):
        return f"not audio (a PNG image); {_FIX}"
    if head.startswith(b"\xff\xd8\xff"):
        return f"not audio (a JPEG image); {_FIX}"
    if head.startswith(b"PK\x03\x04"):
        return f"not audio (a ZIP archive); {_FIX}"
    if head[4:8] == b"ftyp":
        return "not a supported audio format (an MP4/M4A container); convert it to WAV or FLAC"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and all(c.isprintable() or c in "\r\n\t" for c in text):
        return f"not audio (a text file); {_FIX}"
    return f"not a recognised audio format; {_FIX}"


def _wav_data_shortfall(path: Path, size: int) -> tuple[int, int] | None:
    """``(declared, present)`` data bytes of a RIFF/WAVE file whose data chunk is cut short.

    ``None`` when the file is complete, not a plain RIFF WAV, or its size field is a
    streaming placeholder (0 or 0xFFFFFFFF, written by recorders that never finalise).
    """
    import struct

    with open(path, "rb") as fh:
        if fh.read(12)[8:12] != b"WAVE":
            return None
        offset = 12
        while offset + 8 <= size:
            fh.seek(offset)
            cid, csize = struct.unpack("<4sI", fh.read(8))
            if cid == b"data":
                present = size - offset - 8
                if csize in (0, 0xFFFFFFFF) or present >= csize:
                    return None
                return csize, present
            offset += 8 + csize + (csize & 1)
    return None


def _read_soundfile(path: Path) -> tuple[np.ndarray, int] | None:
    """Decode with libsndfile; ``None`` if it cannot read the file."""
    import soundfile as sf

    try:
        data, sr = sf.read(str(path), dtype="float32", always_2d=True)
    except (RuntimeError, sf.LibsndfileError, ValueError, EOFError):
        return None
    return data, int(sr)


def _read_wav_fallback(path: Path) -> tuple[np.ndarray, int] | None:
    """Decode WAVs libsndfile refuses (e.g. 64-bit integer PCM) with scipy; ``None`` on failure."""
    import warnings

    from scipy.io import wavfile

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # unknown chunks etc.: the data is still usable
            sr, data = wavfile.read(str(path))
    except Exception:  # scipy raises struct.error, ValueError... on broken headers
        return None
    data = np.asarray(data)
    if data.ndim == 1:
        data = data[:, None]
    if data.dtype == np.uint8:  # 8-bit WAV is unsigned with 128 as silence
        out = (data.astype(np.float32) - 128.0) / 128.0
    elif np.issubdtype(data.dtype, np.integer):  # scipy left-justifies odd widths
        out = (data.astype(np.float64) / float(2 ** (8 * data.dtype.itemsize - 1))).astype(np.float32)
    elif np.issubdtype(data.dtype, np.floating):
        out = data.astype(np.float32)
    else:
        return None
    return out, int(sr)


def read_audio(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read an audio file as float32 samples of shape ``(T, C)`` in [-1, 1] and its rate.

    Tries libsndfile (WAV 8/16/24/32-bit int and float, FLAC, OGG/Vorbis/Opus, MP3 and
    more, as the installed libsndfile supports), then scipy's WAV reader. Raises
    :class:`AudioError` for a missing, empty, corrupt, non-audio, zero-length or
    NaN/Inf-containing file and for sample rates outside 8-192 kHz.
    """
    p = Path(path)
    if not p.exists():
        raise AudioError(f"{p}: file not found; check the path")
    if p.is_dir():
        raise AudioError(f"{p}: is a folder, not an audio file")
    try:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise AudioError(f"{p}: cannot be read ({exc.strerror or exc}); check its permissions") from exc
    if size == 0:
        raise AudioError(f"{p}: file is empty (0 bytes); {_FIX}")
    result = _read_soundfile(p)
    if result is None and head[:4] in (b"RIFF", b"RIFX", b"RF64"):
        result = _read_wav_fallback(p)
    if result is None:
        raise AudioError(f"{p}: {_describe_non_audio(head)}")
    data, sr = result
    if head[:4] == b"RIFF":
        short = _wav_data_shortfall(p, size)
        if short is not None:
            raise AudioError(f"{p}: truncated WAV file (header declares {short[0]} bytes of audio, "
                             f"only {short[1]} present); re-export or re-copy it")
    if data.shape[0] == 0 or data.shape[1] == 0:
        raise AudioError(f"{p}: contains no audio samples (zero length); give a file with sound in it")
    if not MIN_SAMPLE_RATE <= sr <= MAX_SAMPLE_RATE:
        raise AudioError(f"{p}: sample rate {sr} Hz is outside the supported "
                         f"{MIN_SAMPLE_RATE // 1000}-{MAX_SAMPLE_RATE // 1000} kHz; resample it first")
    bad = int(data.size - np.count_nonzero(np.isfinite(data)))
    if bad:
        raise AudioError(f"{p}: {bad} of {data.size} samples are NaN or infinite; "
                         "the file is damaged, re-export it")
    return np.ascontiguousarray(data, dtype=np.float32), sr


def to_mono(x: np.ndarray) -> np.ndarray:
    """Mix ``(T,)`` or ``(T, C)`` samples down to ``(T,)`` float32 (mean of the channels)."""
    x = np.asarray(x, dtype=np.float32)
    if x.ndim == 1:
        return x.copy()
    if x.ndim != 2:
        raise ValueError(f"to_mono expects (T,) or (T, C) samples, got shape {x.shape}")
    return x.mean(axis=1, dtype=np.float64).astype(np.float32)


def load_mono(path: str | os.PathLike, sample_rate: int) -> np.ndarray:
    """Read ``path``, mix to mono and resample to ``sample_rate``: float32 ``(T,)``."""
    data, sr = read_audio(path)
    return resample(to_mono(data), sr, sample_rate).astype(np.float32, copy=False)


def load_mono_16k(path: str | os.PathLike) -> np.ndarray:
    """Read ``path`` as 16 kHz mono float32 ``(T,)`` (the student's input format)."""
    return load_mono(path, 16000)


def list_audio_files(folder: str | os.PathLike) -> list[Path]:
    """Audio files directly inside ``folder`` (by extension, hidden files skipped), sorted by name."""
    d = Path(folder)
    return sorted(f for f in d.iterdir()
                  if f.is_file() and not f.name.startswith(".")
                  and f.suffix.lower() in AUDIO_EXTENSIONS)
