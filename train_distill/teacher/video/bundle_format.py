"""The CsF job bundle's format constants and small helpers shared by its writer and reader.

Paths in a bundle are relative to it and never trusted when read back
(:func:`resolve_inside`): an entry pointing outside the bundle is rejected on its own.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
from pathlib import Path
from typing import Any

from anytalk_rt.atomic import atomic_write_bytes
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.timebase import SAMPLE_RATE  # noqa: F401  (the bundle's WAV rate: the project's time base)

FORMAT = "anytalk-csf-bundle"
VERSION = 1
FPS = 25
MOUTH_COPIES = 4
#: Largest talk-landmark displacement (mouth widths) at weight 1 that makes a shape a mouth shape.
MOUTH_THRESHOLD = 0.03
#: Inference controls of AnyTalk (DESIGN.md section 6).
POSE_WEIGHT, FACE_WEIGHT, LIP_WEIGHT = 0.0, 1.0, 2.0
CSF_TRAIN_STEPS = 100
#: CsF trains and generates at 512x512 whatever the render size (Hallo's resolution).
FIXED_CSF_SIZE = 512
#: Frames a generated video may differ from ceil(duration*fps) and still count as finished.
FRAME_TOLERANCE = 1
AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg", ".mp3")
ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,150}$")


class BundleError(AnyTalkError):
    """A bundle cannot be written or read; the message names the file and the fix."""


# ---------------------------------------------------------------------- small helpers
def n_frames_at(duration: float, fps: float = FPS) -> int:
    """Frames CsF generates for ``duration`` seconds: ceil(duration*fps)."""
    return int(math.ceil(round(duration * fps, 6)))


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of bytes."""
    return hashlib.sha256(data).hexdigest()


def write_if_changed(path: Path, data: bytes, mode: int | None = None) -> bool:
    """Write ``data`` unless ``path`` already holds exactly these bytes; True when written."""
    if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
        if mode is not None and (path.stat().st_mode & 0o777) != mode:
            os.chmod(path, mode)
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data, mode)
    return True


def json_bytes(obj: Any) -> bytes:
    """Pretty, sorted JSON as UTF-8 bytes with a final newline (stable for write_if_changed)."""
    return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode("utf-8")


def safe_id(text: str) -> str:
    """A portable clip id (letters, digits, ``._+-``; starts with a letter or digit)."""
    s = re.sub(r"[^A-Za-z0-9._+-]", "_", text).lstrip("._+-")
    return (s or "clip")[:150]


def resolve_inside(root: Path, rel: str) -> Path:
    """``root/rel`` when it stays inside ``root`` (no absolute path, '..' or symlink escape).

    Raises :class:`BundleError` naming the entry otherwise.
    """
    if not isinstance(rel, str) or not rel or "\x00" in rel:
        raise BundleError(f"{root}: bad path {rel!r} in the bundle manifest")
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts:
        raise BundleError(f"{root}: path '{rel}' in the bundle manifest leaves the bundle; "
                          "bundle paths must be relative and inside it")
    full = (root / p).resolve()
    if full != root.resolve() and root.resolve() not in full.parents:
        raise BundleError(f"{root}: path '{rel}' in the bundle manifest resolves outside the bundle")
    return root / p


def character_name(rig_id: str) -> str:
    """The CsF data set / experiment name of a rig."""
    return "anytalk_" + re.sub(r"[^A-Za-z0-9_]", "_", rig_id)
