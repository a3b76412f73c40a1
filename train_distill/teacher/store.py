"""The teacher data set store: one directory per set, a JSON-lines manifest, one npz per clip.

Layout (see ``docs/ARCHITECTURE.md``, "teacher set format")::

    DIR/set.json          {"format": "anytalk-teacher-set", "version": 1, "rig_id", "shape_names",
                           "fps", "sample_rate", "seed", "source"}
    DIR/manifest.jsonl    one JSON object per *finished* clip
    DIR/clips/<id>.npz    audio, feat, weights, weights_resolved, phone_*, provenance

Crash safety: a clip's npz is written to a temp file and renamed into place, and only
then its manifest line is appended (flush + fsync). A process killed at any moment
leaves at worst an npz without a manifest line (an orphan) or a torn last manifest
line; :class:`~anytalk_rt.train_distill.teacher.store_writer.TeacherSetWriter` repairs both
when it opens the set, so a re-run resumes with no duplicates and no half-written files.
This module reads sets (:class:`TeacherSet`) and holds the format both sides share.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from anytalk_rt.errors import AnyTalkError

FORMAT = "anytalk-teacher-set"
VERSION = 1
SET_FILE = "set.json"
MANIFEST = "manifest.jsonl"
CLIP_DIR = "clips"
N_TALK = 14
#: Keys every npz must hold.
NPZ_KEYS = ("audio", "feat", "weights", "weights_resolved", "phone_labels", "phone_start",
            "phone_end", "provenance")
#: Clip ids become file names: keep them portable.
CLIP_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,150}$")

Phone = tuple[str, float, float]


class DatasetError(AnyTalkError):
    """A teacher set directory or one of its files is missing, corrupt or inconsistent."""


def n_frames_for(duration: float, fps: float) -> int:
    """Frames covering ``duration`` seconds at ``fps`` (frame i at t = i/fps): ceil(duration*fps)."""
    # Round first so 2.0 s * 100 fps does not become 201 through float noise.
    return int(math.ceil(round(duration * fps, 6)))


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_set_json(path: Path) -> dict:
    """A set's ``set.json``, checked for format and version (else :class:`DatasetError`)."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path.parent}: not a teacher set (no {SET_FILE}); build one with "
                           "'anytalk-rt teacher build --out DIR'") from None
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable set description ({exc}); rebuild the set") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise DatasetError(f"{path}: not an AnyTalk teacher set (format is not '{FORMAT}')")
    if info.get("version") != VERSION:
        raise DatasetError(f"{path}: teacher set version {info.get('version')} is not supported "
                           f"(this tool reads version {VERSION}); rebuild the set")
    return info


def parse_manifest(path: Path) -> tuple[list[dict], bool]:
    """Manifest entries and whether the file needed repair (torn line, junk, duplicates)."""
    if not path.exists():
        return [], False
    raw = path.read_bytes()
    entries: list[dict] = []
    seen: set[str] = set()
    dirty = bool(raw) and not raw.endswith(b"\n")
    for line in raw.split(b"\n"):
        if not line.strip():
            continue
        try:
            e = json.loads(line.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            dirty = True  # a torn line from a kill mid-append
            continue
        if not isinstance(e, dict) or not isinstance(e.get("clip_id"), str) or e["clip_id"] in seen:
            dirty = True
            continue
        seen.add(e["clip_id"])
        entries.append(e)
    return entries, dirty


@dataclass
class Clip:
    """One teacher clip read back from a set.

    Attributes:
        clip_id: the clip's id (its npz file stem).
        audio: (T,) float32 mono audio at ``sample_rate``.
        feat: (F,14,2) float32 talk-landmark features at ``fps``.
        weights: (F,N) float32 teacher target weights (the set's shape names).
        weights_resolved: (F,N) float32 weights re-solved from ``feat`` by the core solver.
        phones: phone segments ``(label, start_s, end_s)``.
        provenance: how the clip was made (JSON object).
        meta: the clip's manifest entry.
        fps, sample_rate: frame rate of feat/weights and the audio sample rate.
    """

    clip_id: str
    audio: np.ndarray
    feat: np.ndarray
    weights: np.ndarray
    weights_resolved: np.ndarray
    phones: list[Phone]
    provenance: dict
    meta: dict
    fps: float
    sample_rate: int

    @property
    def duration(self) -> float:
        """Audio length in seconds."""
        return len(self.audio) / float(self.sample_rate)

    @property
    def n_frames(self) -> int:
        """Number of feature/weight frames."""
        return int(self.feat.shape[0])


@dataclass
class ClipFrames:
    """A clip's frame data resampled to another frame rate (see :meth:`TeacherSet.frames`)."""

    fps: float
    times: np.ndarray
    feat: np.ndarray
    weights: np.ndarray
    weights_resolved: np.ndarray


def resample_frames(x: np.ndarray, fps_in: float, fps_out: float, n_out: int) -> np.ndarray:
    """Linear interpolation of (F, ...) frames on the grid t=i/fps_in to t=j/fps_out (j < n_out).

    Times beyond the last input frame hold its value (no extrapolation).
    """
    x = np.asarray(x)
    if x.shape[0] == 0:
        return np.zeros((n_out,) + x.shape[1:], x.dtype)
    if fps_in == fps_out and n_out == x.shape[0]:
        return x.copy()
    pos = np.arange(n_out, dtype=np.float64) * (fps_in / fps_out)  # fractional input index
    i0 = np.clip(np.floor(pos).astype(np.int64), 0, x.shape[0] - 1)
    i1 = np.minimum(i0 + 1, x.shape[0] - 1)
    a = np.clip(pos - i0, 0.0, 1.0).reshape((-1,) + (1,) * (x.ndim - 1))
    out = x[i0].astype(np.float64) * (1.0 - a) + x[i1].astype(np.float64) * a
    return out.astype(x.dtype)


def array_problems(audio: np.ndarray, feat: np.ndarray, weights: np.ndarray,
                   weights_resolved: np.ndarray, nf: int, n: int) -> list[str]:
    """What is wrong with one clip's arrays for ``nf`` frames and ``n`` shapes (empty: nothing)."""
    out = []
    if audio.size == 0:
        out.append("audio is empty")
    if feat.shape != (nf, N_TALK, 2):
        out.append(f"feat has shape {feat.shape}, expected ({nf},{N_TALK},2)")
    for name, w in (("weights", weights), ("weights_resolved", weights_resolved)):
        if w.shape != (nf, n):
            out.append(f"{name} has shape {w.shape}, expected ({nf},{n})")
        elif not np.all(np.isfinite(w)):
            out.append(f"{name} holds NaN/inf")
        elif w.size and (w.min() < -1e-3 or w.max() > 1.0 + 1e-3):
            out.append(f"{name} outside [0,1] ({w.min():.3f}..{w.max():.3f})")
    for name, a in (("audio", audio), ("feat", feat)):
        if not np.all(np.isfinite(a)):
            out.append(f"{name} holds NaN/inf")
    if audio.size and np.abs(audio).max() > 1.0 + 1e-6:
        out.append(f"audio exceeds [-1,1] (peak {np.abs(audio).max():.3f})")
    return out


class TeacherSet:
    """Read a teacher set directory (read-only; :mod:`.store_writer` writes one)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.dir = Path(path)
        if not self.dir.is_dir():
            raise DatasetError(f"{self.dir}: teacher set directory not found")
        self.info = read_set_json(self.dir / SET_FILE)
        self.manifest, self.manifest_dirty = parse_manifest(self.dir / MANIFEST)
        self._by_id = {e["clip_id"]: e for e in self.manifest}

    @property
    def shape_names(self) -> list[str]:
        """Shape names of the set's rig, the columns of ``weights``."""
        return list(self.info["shape_names"])

    @property
    def fps(self) -> float:
        """Native frame rate of the set."""
        return self.info["fps"]

    @property
    def rig_id(self) -> str:
        """Id of the rig the weights are for."""
        return self.info["rig_id"]

    def __len__(self) -> int:
        return len(self.manifest)

    def ids(self, split: str | None = None) -> list[str]:
        """Clip ids in manifest order, optionally only one split ('train'/'val')."""
        return [e["clip_id"] for e in self.manifest if split is None or e.get("split") == split]

    def entry(self, clip_id: str) -> dict:
        """The manifest entry of a clip."""
        try:
            return self._by_id[clip_id]
        except KeyError:
            raise DatasetError(f"{self.dir}: no clip '{clip_id}' in the set "
                               "(see 'anytalk-rt teacher info DIR' for ids)") from None

    def clip(self, clip_id: str) -> Clip:
        """Load one clip; raises :class:`DatasetError` when its file is missing or corrupt."""
        e = self.entry(clip_id)
        path = self.dir / e["file"]
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in NPZ_KEYS if k not in z.files]
                if missing:
                    raise DatasetError(f"{path}: clip file lacks '{missing[0]}'; rebuild it "
                                       "(delete the file and re-run the build)")
                d = {k: z[k] for k in NPZ_KEYS}
        except DatasetError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise DatasetError(f"{path}: cannot read clip ({exc}); delete it and re-run the build "
                               "to remake it") from None
        phones = [(str(a), float(b), float(c))
                  for a, b, c in zip(d["phone_labels"], d["phone_start"], d["phone_end"])]
        try:
            prov = json.loads(str(d["provenance"]))
        except ValueError:
            prov = {}
        return Clip(clip_id=clip_id, audio=d["audio"], feat=d["feat"], weights=d["weights"],
                    weights_resolved=d["weights_resolved"], phones=phones, provenance=prov,
                    meta=dict(e), fps=float(e.get("fps", self.fps)),
                    sample_rate=int(e.get("sample_rate", self.info["sample_rate"])))

    def clips(self, split: str | None = None) -> Iterator[Clip]:
        """Iterate over clips (optionally one split), loading each lazily."""
        for cid in self.ids(split):
            yield self.clip(cid)

    def frames(self, clip: Clip | str, fps: float) -> ClipFrames:
        """A clip's feat/weights at ``fps`` (linear interpolation on the frame-time grid).

        The result has ceil(duration*fps) frames, frame j at t = j/fps.
        """
        c = self.clip(clip) if isinstance(clip, str) else clip
        if not fps > 0:
            raise DatasetError(f"fps must be positive, got {fps}")
        n = n_frames_for(c.duration, fps)
        return ClipFrames(fps=fps, times=np.arange(n) / fps,
                          feat=resample_frames(c.feat, c.fps, fps, n),
                          weights=resample_frames(c.weights, c.fps, fps, n),
                          weights_resolved=resample_frames(c.weights_resolved, c.fps, fps, n))

    # ------------------------------------------------------------------ verify
    def verify(self, check_phones: bool = True) -> list[str]:
        """Check every file; returns human-readable problems (empty list = all good).

        Checks: manifest well-formed, checksums, npz keys and dtypes, shapes against
        the set's shape names and each clip's frame count, NaN/inf, weight and audio
        ranges, phone segments ordered and inside the clip, and no orphan npz files.
        """
        problems: list[str] = []
        if self.manifest_dirty:
            problems.append(f"{MANIFEST}: torn, malformed or duplicate lines (re-run the build to repair)")
        n = len(self.shape_names)
        listed = set()
        for e in self.manifest:
            cid = e["clip_id"]
            where = f"{cid}"
            rel = e.get("file", "")
            listed.add(Path(rel).name)
            path = self.dir / rel
            if not path.is_file():
                problems.append(f"{where}: file {rel} is missing")
                continue
            if e.get("sha256") != sha256_file(path):
                problems.append(f"{where}: sha256 mismatch (file changed or corrupt)")
            try:
                c = self.clip(cid)
            except DatasetError as exc:
                problems.append(f"{where}: {exc}")
                continue
            for k in ("audio", "feat", "weights", "weights_resolved"):
                if getattr(c, k).dtype != np.float32:
                    problems.append(f"{where}: {k} is {getattr(c, k).dtype}, expected float32")
            nf = n_frames_for(c.duration, c.fps)
            if e.get("n_frames") != nf:
                problems.append(f"{where}: manifest n_frames {e.get('n_frames')} != ceil(duration*fps) {nf}")
            if abs(float(e.get("duration", -1)) - c.duration) > 1e-3:
                problems.append(f"{where}: manifest duration {e.get('duration')} != audio {c.duration:.3f} s")
            problems += [f"{where}: {p}" for p in array_problems(
                c.audio, c.feat, c.weights, c.weights_resolved, nf, n)]
            if e.get("split") not in ("train", "val"):
                problems.append(f"{where}: split {e.get('split')!r} is not train/val")
            if check_phones and c.phones:
                st = np.array([p[1] for p in c.phones])
                en = np.array([p[2] for p in c.phones])
                if np.any(en < st) or np.any(np.diff(st) < -1e-6):
                    problems.append(f"{where}: phone segments out of order")
                if st.min() < -1e-3 or en.max() > c.duration + 0.05:
                    problems.append(f"{where}: phone segments outside the clip (0..{c.duration:.2f} s)")
        clip_dir = self.dir / CLIP_DIR
        if clip_dir.is_dir():
            for p in clip_dir.glob("*.npz"):
                if p.name not in listed:
                    problems.append(f"{CLIP_DIR}/{p.name}: npz not in the manifest (orphan)")
        return problems
