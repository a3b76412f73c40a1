"""Name mapping without retraining: an ARKit model's output -> a rig's own shape names.

A map is JSON, target name -> weighted ARKit sources (any ARKit spelling)::

    {"MTH_Open": {"jawOpen": 1.0},
     "MTH_Smile": {"mouthSmileLeft": 0.5, "mouthSmileRight": 0.5},
     "Blink": "eyeBlinkLeft"}

(a string is shorthand for ``{name: 1.0}``). Each target weight is the weighted sum of
its sources, clipped to [0, 1]. :func:`auto_name_map` builds a map for a list of rig
names: ARKit names in any spelling (``mouthSmile_L``, ``MouthSmileLeft``) map one to
one, VRM presets (``A I U E O``, ``aa ih ou ee oh``, ``Blink``...) get the approximate
ARKit mixes in :data:`VRM_PRESET_SOURCES`; other names are reported as unmatched.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from anytalk_rt.arkit import arkit_name, canonical_key
from anytalk_rt.config import read_json_file
from anytalk_rt.errors import AnyTalkError

#: VRM preset (canonical key) -> approximate ARKit mix (linear; for maps, not for solving).
VRM_PRESET_SOURCES: dict[str, dict[str, float]] = {
    "a": {"jawOpen": 1.0}, "aa": {"jawOpen": 1.0},
    "i": {"mouthStretchLeft": 0.5, "mouthStretchRight": 0.5}, "ih": {"mouthStretchLeft": 0.5, "mouthStretchRight": 0.5},
    "u": {"mouthPucker": 1.0}, "ou": {"mouthPucker": 1.0},
    "e": {"jawOpen": 0.5, "mouthStretchLeft": 0.5, "mouthStretchRight": 0.5},
    "ee": {"jawOpen": 0.5, "mouthStretchLeft": 0.5, "mouthStretchRight": 0.5},
    "o": {"jawOpen": 0.6, "mouthFunnel": 1.0}, "oh": {"jawOpen": 0.6, "mouthFunnel": 1.0},
    "blink": {"eyeBlinkLeft": 0.5, "eyeBlinkRight": 0.5},
    "blinkleft": {"eyeBlinkLeft": 1.0}, "blinkright": {"eyeBlinkRight": 1.0},
}


class NameMapError(AnyTalkError):
    """A name-map file is missing, malformed or names unknown shapes."""


def parse_name_map(data: object, where: str = "name map") -> dict[str, dict[str, float]]:
    """Validate a map object -> {target: {ARKit source (camelCase): weight}}."""
    if not isinstance(data, dict) or not data:
        raise NameMapError(f"{where}: expected a non-empty JSON object target -> {{ARKit source: weight}}")
    out: dict[str, dict[str, float]] = {}
    for target, src in data.items():
        if isinstance(src, str):
            src = {src: 1.0}
        if not isinstance(src, dict) or not src:
            raise NameMapError(f"{where}: '{target}' must map to an ARKit name or {{ARKit name: weight}}")
        mix: dict[str, float] = {}
        for name, w in src.items():
            a = arkit_name(str(name))
            if a is None:
                raise NameMapError(f"{where}: '{target}' uses '{name}', which is not an ARKit blendshape "
                                   "name (sources are the model's 52 ARKit shapes)")
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w):
                raise NameMapError(f"{where}: weight of '{name}' in '{target}' must be a number")
            mix[a] = mix.get(a, 0.0) + float(w)
        out[str(target)] = mix
    return out


def load_name_map(path: str | os.PathLike) -> dict[str, dict[str, float]]:
    """Read and validate a ``map.json`` (see the module docstring)."""
    data = read_json_file(path, "name map", NameMapError)
    return parse_name_map(data, str(Path(path)))


def auto_name_map(target_names: Sequence[str]) -> tuple[dict[str, dict[str, float]], list[str]]:
    """Map for a rig's names by spelling: ``(map, unmatched names)``."""
    mapping: dict[str, dict[str, float]] = {}
    unmatched: list[str] = []
    for n in target_names:
        a = arkit_name(n)
        key = canonical_key(n)
        if a is not None:
            mapping[n] = {a: 1.0}
        elif key in VRM_PRESET_SOURCES:
            mapping[n] = dict(VRM_PRESET_SOURCES[key])
        else:
            unmatched.append(n)
    return mapping, unmatched


def map_matrix(mapping: Mapping[str, Mapping[str, float]], source_names: Sequence[str]) -> np.ndarray:
    """(len(source_names), M) matrix with ``mapped = weights @ matrix``."""
    index = {arkit_name(n): i for i, n in enumerate(source_names) if arkit_name(n) is not None}
    missing = sorted({a for mix in mapping.values() for a in mix if a not in index})
    if missing:
        raise NameMapError(f"the model has no shape(s) {', '.join(missing[:6])} that the name map uses; "
                           "name maps apply to ARKit models such as the built-in one")
    m = np.zeros((len(source_names), len(mapping)), np.float64)
    for j, mix in enumerate(mapping.values()):
        for a, w in mix.items():
            m[index[a], j] += w
    return m


def apply_name_map(weights: np.ndarray, source_names: Sequence[str],
                   mapping: Mapping[str, Mapping[str, float]]) -> tuple[np.ndarray, list[str]]:
    """(F, N) weights over ``source_names`` -> ((F, M) mapped weights in [0, 1], target names)."""
    m = map_matrix(mapping, source_names)
    out = np.clip(np.asarray(weights, np.float64) @ m, 0.0, 1.0).astype(np.float32)
    return out, list(mapping)

