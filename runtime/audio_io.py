"""Read audio files robustly: any WAV/FLAC/OGG libsndfile decodes, a WAV fallback, clear errors.

Every failure is an :class:`~anytalk_rt.errors.AudioError` with a one-line message
that starts with the file name, says what is wrong and how to fix it.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from anytalk_rt.errors import AudioError
from anytalk_rt.timebase import SAMPLE_RATE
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


#: Frames per block :meth:`AudioReader.blocks` decodes (about 4 s at 16 kHz).
BLOCK_FRAMES = 1 << 16


class AudioReader:
    """An audio file opened by :func:`open_audio`: rate, channels, length, and its samples
    decoded block by block (flat memory for files of any length).

    Attributes:
        path: the file.
        sample_rate: samples per second.
        channels: channel count.
        frames: samples per channel.
        peak: largest magnitude decoded so far (before ``gain``).
        gain: factor applied to every sample :meth:`blocks` yields (see :meth:`fit_range`).
    """

    def __init__(self, path: Path, sample_rate: int, channels: int, frames: int,
                 handle=None, data: np.ndarray | None = None):
        self.path, self.sample_rate, self.channels, self.frames = path, sample_rate, channels, frames
        self.peak = 0.0
        self.gain = 1.0
        self._handle, self._data = handle, data

    def blocks(self, size: int = BLOCK_FRAMES):
        """Yield float32 ``(n, channels)`` blocks of up to ``size`` frames, in order; raises
        :class:`AudioError` for NaN/Inf samples or a decode failure mid-file."""
        pos = 0
        while pos < self.frames:
            block = self._read(pos, size)
            if len(block) == 0:
                break  # the header over-counted; what was decoded is the file
            if block.size and not np.isfinite(np.add.reduce(block, axis=None, dtype=np.float64)):
                if not np.isfinite(block).all():
                    raise AudioError(f"{self.path}: samples are NaN or infinite (from "
                                     f"{pos / self.sample_rate:.2f} s); the file is damaged, re-export it")
            if block.size:
                self.peak = max(self.peak, float(np.abs(block).max()))
            pos += len(block)
            if self.gain != 1.0:
                block = block * np.float32(self.gain)
            yield np.ascontiguousarray(block, dtype=np.float32)

    def _read(self, pos: int, size: int) -> np.ndarray:
        """Up to ``size`` frames from ``pos`` (reads are sequential), unchecked."""
        if self._data is not None:
            return self._data[pos:pos + size]
        try:
            return self._handle.read(min(size, self.frames - pos), dtype="float32", always_2d=True)
        except (RuntimeError, ValueError, EOFError) as exc:
            raise AudioError(f"{self.path}: decoding failed at {pos / self.sample_rate:.2f} s "
                             f"({exc}); re-export the file") from None

    def fit_range(self) -> str | None:
        """Scale a float file whose samples go beyond +-1 down to a peak of exactly 1.

        Integer formats cannot exceed +-1, so only float files (libsndfile FLOAT/DOUBLE,
        or the in-memory fallback) are scanned, in one extra pass of blocks (flat memory).
        Scaling keeps the waveform (clipping would flatten, e.g., integer PCM saved as
        float). Returns the one-line warning to show, or ``None`` when nothing changed.
        """
        float_file = self._data is not None or getattr(self._handle, "subtype", "") in ("FLOAT", "DOUBLE")
        if not float_file:
            return None
        self.gain = 1.0
        for _ in self.blocks():  # NaN/Inf raise here as they would in the conversion
            pass
        if self._handle is not None:
            self._handle.seek(0)
        if self.peak <= 1.0:
            return None
        self.gain = 1.0 / self.peak
        return (f"{self.path}: float samples reach {self.peak:.6g}, beyond +-1; scaled by 1/{self.peak:.6g} "
                "to a peak of 1 (if it is integer PCM stored as float, re-export it as PCM)")

    def close(self) -> None:
        """Release the file."""
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    def __enter__(self) -> "AudioReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _open_soundfile(path: Path):
    """Open with libsndfile; ``None`` if it cannot read the file."""
    import soundfile as sf

    try:
        return sf.SoundFile(str(path))
    except (RuntimeError, sf.LibsndfileError, ValueError, EOFError):
        return None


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


def open_audio(path: str | os.PathLike) -> AudioReader:
    """Open an audio file for block reading (see :class:`AudioReader`); close it after use.

    Tries libsndfile (WAV 8/16/24/32-bit int and float, FLAC, OGG/Vorbis/Opus, MP3 and
    more, as the installed libsndfile supports), then scipy's WAV reader (whole file in
    memory). Raises :class:`AudioError` for a missing, empty, corrupt, non-audio or
    zero-length file and for sample rates outside 8-192 kHz.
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
    handle = _open_soundfile(p)
    if handle is not None:
        reader = AudioReader(p, int(handle.samplerate), int(handle.channels), int(handle.frames), handle)
    else:
        decoded = _read_wav_fallback(p) if head[:4] in (b"RIFF", b"RIFX", b"RF64") else None
        if decoded is None:
            raise AudioError(f"{p}: {_describe_non_audio(head)}")
        data, sr = decoded
        reader = AudioReader(p, sr, int(data.shape[1]), int(data.shape[0]), data=data)
    try:
        if head[:4] == b"RIFF":
            short = _wav_data_shortfall(p, size)
            if short is not None:
                raise AudioError(f"{p}: truncated WAV file (header declares {short[0]} bytes of audio, "
                                 f"only {short[1]} present); re-export or re-copy it")
        if reader.frames == 0 or reader.channels == 0:
            raise AudioError(f"{p}: contains no audio samples (zero length); give a file with sound in it")
        if not MIN_SAMPLE_RATE <= reader.sample_rate <= MAX_SAMPLE_RATE:
            raise AudioError(f"{p}: sample rate {reader.sample_rate} Hz is outside the supported "
                             f"{MIN_SAMPLE_RATE // 1000}-{MAX_SAMPLE_RATE // 1000} kHz; resample it first")
    except AudioError:
        reader.close()
        raise
    return reader


def read_audio(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read a whole audio file as float32 samples of shape ``(T, C)`` and its rate.

    Same decoders and errors as :func:`open_audio`; also raises :class:`AudioError` for
    NaN/Inf samples.
    """
    with open_audio(path) as reader:
        data = reader._read(0, reader.frames)
    if data.shape[0] == 0:
        raise AudioError(f"{reader.path}: contains no audio samples (zero length); give a file with sound in it")
    bad = int(data.size - np.count_nonzero(np.isfinite(data)))
    if bad:
        raise AudioError(f"{reader.path}: {bad} of {data.size} samples are NaN or infinite; "
                         "the file is damaged, re-export it")
    return np.ascontiguousarray(data, dtype=np.float32), reader.sample_rate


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
    return load_mono(path, SAMPLE_RATE)


def is_audio_name(path: Path) -> bool:
    """True for a visible file name with an :data:`AUDIO_EXTENSIONS` ending."""
    return not path.name.startswith(".") and path.suffix.lower() in AUDIO_EXTENSIONS


def list_audio_files(folder: str | os.PathLike) -> list[Path]:
    """Audio files directly inside ``folder`` (by extension, hidden files skipped), sorted by name."""
    return scan_audio_folder(folder)[0]


def scan_audio_folder(folder: str | os.PathLike, recursive: bool = False) -> tuple[list[Path], list[Path]]:
    """(audio files, skipped entries) of ``folder``, both sorted.

    Audio files are picked by extension (:func:`is_audio_name`); with ``recursive`` the
    subfolders are searched too (hidden ones skipped), else they are reported as
    skipped, as are visible files of other types. Hidden entries are ignored silently.
    """
    found: list[Path] = []
    skipped: list[Path] = []
    for entry in sorted(Path(folder).iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            if recursive:
                sub_found, sub_skipped = scan_audio_folder(entry, True)
                found += sub_found
                skipped += sub_skipped
            else:
                skipped.append(entry)
        elif entry.is_file() and is_audio_name(entry):
            found.append(entry)
        else:
            skipped.append(entry)
    return found, skipped
