"""Write a teacher set: append clips crash-safely, resuming and repairing what is there.

The format is described in :mod:`anytalk_rt.train_distill.teacher.store`. A clip's npz is
renamed into place before its manifest line is appended (flush + fsync); opening a set
repairs what a kill left (a torn last line, an orphan npz, temp files). Only one writer
may own a set at a time (the build writes in its main process; workers only compute).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anytalk_rt.atomic import atomic_write_text
from anytalk_rt.crashpoint import crash_point
from anytalk_rt.rig import atomic_savez
from anytalk_rt.timebase import FPS, SAMPLE_RATE
from anytalk_rt.train_distill.teacher.store import (CLIP_DIR, CLIP_ID_RE, FORMAT, MANIFEST, SET_FILE,
                                                    VERSION, DatasetError, Phone, array_problems,
                                                    n_frames_for, parse_manifest, read_set_json,
                                                    sha256_file)


class TeacherSetWriter:
    """Append clips to a teacher set directory, crash-safely, resuming what is there.

    Opening an existing set checks that its ``set.json`` agrees with the arguments
    (else :class:`DatasetError`: a different rig, shape list, fps, seed or source would
    silently mix two sets) and repairs the manifest: a torn or duplicated line is
    dropped, an entry whose npz is missing is dropped, an npz with no entry and stale
    temp files are deleted.
    """

    def __init__(self, out_dir: str | os.PathLike, rig_id: str, shape_names: Sequence[str],
                 fps: float = FPS, seed: int = 0, source: str = "phonetic",
                 sample_rate: int = SAMPLE_RATE) -> None:
        self.dir = Path(out_dir)
        if self.dir.exists() and not self.dir.is_dir():
            raise DatasetError(f"{self.dir}: exists and is not a directory; choose another --out")
        self.info = {"format": FORMAT, "version": VERSION, "rig_id": str(rig_id),
                     "shape_names": [str(n) for n in shape_names], "fps": fps,
                     "sample_rate": int(sample_rate), "seed": int(seed), "source": str(source)}
        set_path = self.dir / SET_FILE
        if set_path.exists():
            old = read_set_json(set_path)
            diff = [k for k in self.info if old.get(k) != self.info[k]]
            if diff:
                k = diff[0]
                raise DatasetError(
                    f"{set_path}: existing set has {k}={old.get(k)!r}, this build wants "
                    f"{self.info[k]!r}; use another --out directory (or delete this one)")
        else:
            entries = [p for p in self.dir.iterdir()] if self.dir.exists() else []
            if entries:
                raise DatasetError(f"{self.dir}: directory is not empty and holds no {SET_FILE}; "
                                   "choose an empty or new --out directory")
            (self.dir / CLIP_DIR).mkdir(parents=True, exist_ok=True)
            atomic_write_text(set_path, json.dumps(self.info, indent=1) + "\n", fsync=True)
        (self.dir / CLIP_DIR).mkdir(exist_ok=True)
        self._lock = _lock_dir(self.dir)
        self.repaired: dict[str, int] = {}
        self._entries = self._repair()
        self._ids = {e["clip_id"] for e in self._entries}

    # ------------------------------------------------------------------ repair
    def _repair(self) -> list[dict]:
        man = self.dir / MANIFEST
        entries, dirty = parse_manifest(man)
        n_parsed = len(entries)
        kept = [e for e in entries if (self.dir / e.get("file", "")).is_file()]
        missing = n_parsed - len(kept)
        if dirty or missing:
            atomic_write_text(man, "".join(json.dumps(e, sort_keys=True) + "\n" for e in kept), fsync=True)
        listed = {Path(e["file"]).name for e in kept}
        orphans = 0
        for p in (self.dir / CLIP_DIR).iterdir():
            if p.name.startswith(".") and p.name.endswith(".tmp"):
                p.unlink()  # a temp file from a kill mid-write
            elif p.suffix == ".npz" and p.name not in listed:
                p.unlink()  # renamed into place but its manifest line never landed
                orphans += 1
        for p in self.dir.glob(f".{MANIFEST}.*.tmp"):
            p.unlink()
        self.repaired = {"torn_or_duplicate_lines": int(dirty), "missing_npz": missing,
                         "orphan_npz": orphans}
        return kept

    # ------------------------------------------------------------------ API
    def close(self) -> None:
        """Release the set's write lock (also released when the process ends)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def __enter__(self) -> "TeacherSetWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def done_ids(self) -> set[str]:
        """Ids of the clips already finished in this set."""
        return set(self._ids)

    def write_clip(self, clip_id: str, audio: np.ndarray, feat: np.ndarray, weights: np.ndarray,
                   weights_resolved: np.ndarray, phones: Sequence[Phone], meta: dict[str, Any]
                   ) -> dict:
        """Write one finished clip (npz atomically, then its manifest line); returns the entry.

        ``meta`` holds the manifest fields the writer cannot know (engine, voice, speaker,
        split, text, voice settings ...); a ``provenance`` key, if given, is stored in the
        npz only. Duration, frame count, fps, sample rate, rig id, file and sha256 are
        filled in here. Raises :class:`DatasetError` on a duplicate id or bad arrays.
        """
        if not isinstance(clip_id, str) or not CLIP_ID_RE.match(clip_id):
            raise DatasetError(f"clip id {clip_id!r} is not a safe file name (letters, digits, . _ + -)")
        if clip_id in self._ids:
            raise DatasetError(f"{self.dir}: clip {clip_id} is already in the set (ids must be unique)")
        fps, sr = self.info["fps"], self.info["sample_rate"]
        audio = np.asarray(audio, np.float32).reshape(-1)
        feat = np.asarray(feat, np.float32)
        weights = np.asarray(weights, np.float32)
        weights_resolved = np.asarray(weights_resolved, np.float32)
        duration = len(audio) / sr
        nf = n_frames_for(duration, fps)
        n = len(self.info["shape_names"])
        problems = array_problems(audio, feat, weights, weights_resolved, nf, n)
        if problems:
            raise DatasetError(f"clip {clip_id}: {problems[0]}")
        meta = dict(meta)
        provenance = meta.pop("provenance", {})
        labels = np.array([str(p[0]) for p in phones], dtype=np.str_)
        start = np.array([float(p[1]) for p in phones], dtype=np.float64)
        end = np.array([float(p[2]) for p in phones], dtype=np.float64)
        rel = f"{CLIP_DIR}/{clip_id}.npz"
        entry: dict[str, Any] = {"source": self.info["source"], "engine": "", "voice": "",
                                 "speaker": "", "split": "train", "text": ""}
        entry.update(meta)
        entry.update({"clip_id": clip_id, "file": rel, "duration": round(duration, 6),
                      "n_frames": nf, "fps": fps, "sample_rate": sr, "rig_id": self.info["rig_id"]})
        if entry["split"] not in ("train", "val"):
            raise DatasetError(f"clip {clip_id}: split must be 'train' or 'val', not {entry['split']!r}")
        prov = {k: entry[k] for k in ("clip_id", "source", "engine", "voice", "speaker", "text")}
        prov.update(provenance)
        path = self.dir / rel
        atomic_savez(path, {
            "audio": audio, "feat": feat, "weights": weights, "weights_resolved": weights_resolved,
            "phone_labels": labels if len(labels) else np.zeros(0, dtype="<U1"),
            "phone_start": start, "phone_end": end,
            "provenance": np.array(json.dumps(prov, sort_keys=True)),
        })
        entry["sha256"] = sha256_file(path)
        crash_point("teacher-set.npz-written")  # kill/resume tests: an npz with no manifest line yet
        line = json.dumps(entry, sort_keys=True) + "\n"
        with open(self.dir / MANIFEST, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self._ids.add(clip_id)
        self._entries.append(entry)
        return entry


def _lock_dir(d: Path):
    """Hold an exclusive lock on ``d/.lock`` for this writer's life (released if killed)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - non-POSIX: no cross-process guard
        return None
    fh = open(d / ".lock", "a+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise DatasetError(f"{d}: another build is writing to this set; wait for it to finish "
                           "or use another --out") from None
    return fh
