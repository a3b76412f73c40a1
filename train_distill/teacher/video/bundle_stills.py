"""The stills of a CsF bundle: which shapes are mouth shapes, the still files, their renders."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from anytalk_rt.train_distill.teacher.store import sha256_file
from anytalk_rt.train_distill.teacher.video.bundle_format import MOUTH_COPIES, MOUTH_THRESHOLD, safe_id


@dataclass
class Still:
    """One still image of the bundle: ``shape`` is None for the neutral."""

    file: str
    shape: str | None
    weight: float
    mouth: bool
    copy: int = 0


def mouth_shapes(rig, threshold: float = MOUTH_THRESHOLD) -> list[str]:
    """Shapes that move the talk landmarks (lips, chin) by more than ``threshold`` mouth widths."""
    from anytalk_rt.landmarks import RigLandmarks

    rl = RigLandmarks(rig)
    out = []
    for i, name in enumerate(rig.names):
        w = np.zeros(rig.n_shapes, np.float32)
        w[i] = 1.0
        if float(np.abs(rl.features(w)).max()) > threshold:
            out.append(name)
    return out


def plan_stills(rig, mouth: Sequence[str], weight: float = 1.0) -> tuple[list[Still], list[str]]:
    """The still files in CsF's lexical order and the shapes left out (no geometry).

    The neutral comes first, then every shape alone at ``weight``; mouth shapes get
    :data:`MOUTH_COPIES` files each (``..._copy1`` etc. sort right after the first).
    """
    mouth_set = set(mouth)
    stills = [Still("000_neutral.png", None, 0.0, False)]
    skipped = []
    for i, name in enumerate(rig.names):
        if not np.any(rig.deltas[i]):
            skipped.append(name)  # renders identical to the neutral (e.g. facecap's tongueOut)
            continue
        stem = f"{i + 1:03d}_{safe_id(name)}"
        is_mouth = name in mouth_set
        stills.append(Still(f"{stem}.png", name, weight, is_mouth))
        if is_mouth:
            stills += [Still(f"{stem}_copy{k}.png", name, weight, True, k) for k in range(1, MOUTH_COPIES)]
    return stills, skipped


class CachingRenderer:
    """A renderer that remembers its images, so the preflight's renders are written as stills."""

    def __init__(self, renderer) -> None:
        self._r = renderer
        self.size = renderer.size
        self._cache: dict[bytes, np.ndarray] = {}

    def render(self, weights=None) -> np.ndarray:
        key = b"" if weights is None else np.asarray(weights, np.float32).tobytes()
        if key not in self._cache:
            self._cache[key] = self._r.render(weights)
        return self._cache[key]


def stills_complete(out: Path, stills_json: Path, stills: list[Still]) -> bool:
    """True when every planned still is on disk with its recorded checksum (re-run fast path)."""
    if not stills_json.is_file() or not (out / "preflight.json").is_file():
        return False
    try:
        rec = {e["file"]: e for e in json.loads(stills_json.read_text(encoding="utf-8"))}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    for s in stills:
        e = rec.get(s.file)
        p = out / "stills" / s.file
        if e is None or e.get("shape") != s.shape or not p.is_file() or sha256_file(p) != e.get("sha256"):
            return False
    return len(rec) == len(stills) and (out / "source" / "neutral.png").is_file()
