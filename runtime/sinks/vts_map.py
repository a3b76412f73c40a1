"""Our blendshape weights -> VTube Studio input parameters, by a JSON table.

Each parameter is ``clip(offset + sum(coefficient * weight[shape]), min, max)``. The
default table (``vtubestudio_map.json`` next to this module, documented in its
``about`` field and the README) drives MouthOpen, MouthSmile, MouthX, CheekPuff and
TongueOut from the ARKit weights; ``--vts-map FILE.json`` replaces it (same format).
Per frame the whole table is one small matrix product.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from anytalk_rt.errors import AnyTalkError

DEFAULT_MAP = Path(__file__).with_name("vtubestudio_map.json")
#: VTube Studio refuses parameter values outside this range.
VALUE_LIMIT = 1_000_000.0


@dataclass(frozen=True)
class ParamRule:
    """One VTube Studio parameter: its id and how it is computed."""

    id: str
    terms: dict[str, float]
    offset: float = 0.0
    lo: float = 0.0
    hi: float = 1.0


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise AnyTalkError(f"{where}: {value!r} is not a finite number")
    return float(value)


def load_map(path: str | Path | None = None) -> list[ParamRule]:
    """Read a mapping table (default: the built-in one); one-line errors for bad files."""
    src = Path(path) if path is not None else DEFAULT_MAP
    label = f"--vts-map {src}" if path is not None else str(src)
    try:
        doc = json.loads(src.read_text(encoding="utf-8"))
    except OSError as exc:
        raise AnyTalkError(f"{label}: cannot read ({exc.strerror}); give an existing JSON file") from None
    except ValueError as exc:
        raise AnyTalkError(f"{label}: not valid JSON ({exc}); start from {DEFAULT_MAP}") from None
    params = doc.get("parameters") if isinstance(doc, dict) else None
    if not isinstance(params, dict) or not params:
        raise AnyTalkError(f"{label}: needs a non-empty \"parameters\" object (see {DEFAULT_MAP})")
    rules = []
    for pid, spec in params.items():
        where = f"{label}: parameter {pid!r}"
        if not (isinstance(pid, str) and 1 <= len(pid) <= 64) or not isinstance(spec, dict):
            raise AnyTalkError(f"{where}: write \"Id\": {{\"terms\": {{\"shape\": 1.0}}}}")
        terms = spec.get("terms", {})
        if not isinstance(terms, dict):
            raise AnyTalkError(f"{where}: \"terms\" must map shape names to numbers")
        unknown = set(spec) - {"terms", "offset", "min", "max"}
        if unknown:
            raise AnyTalkError(f"{where}: unknown keys {sorted(unknown)} (allowed: terms, offset, min, max)")
        lo = _number(spec.get("min", 0.0), f"{where} min")
        hi = _number(spec.get("max", 1.0), f"{where} max")
        if not (-VALUE_LIMIT <= lo <= hi <= VALUE_LIMIT):
            raise AnyTalkError(f"{where}: needs min <= max, both within +-{VALUE_LIMIT:g}")
        rules.append(ParamRule(pid, {str(k): _number(v, f"{where} term {k!r}") for k, v in terms.items()},
                               _number(spec.get("offset", 0.0), f"{where} offset"), lo, hi))
    return rules


class VtsMapping:
    """A loaded table bound to the frames' column names: ``values(weights)`` per frame."""

    def __init__(self, rules: Sequence[ParamRule], label: str = "vtubestudio"):
        self.rules = list(rules)
        self.ids = [r.id for r in self.rules]
        self.label = label
        self.offset = np.array([r.offset for r in self.rules], dtype=np.float32)
        self.lo = np.array([r.lo for r in self.rules], dtype=np.float32)
        self.hi = np.array([r.hi for r in self.rules], dtype=np.float32)
        self.matrix = np.zeros((len(self.rules), 0), dtype=np.float32)

    def bind(self, shape_names: Sequence[str]) -> None:
        """Resolve the table's shape names against the frames' columns (error if missing)."""
        index = {n: i for i, n in enumerate(shape_names)}
        missing = sorted({s for r in self.rules for s in r.terms if s not in index})
        if missing:
            raise AnyTalkError(
                f"{self.label}: the mapping uses shapes this model lacks ({', '.join(missing[:4])}); "
                f"write a --vts-map JSON over the model's names ({', '.join(list(shape_names)[:4])}...)")
        m = np.zeros((len(self.rules), len(shape_names)), dtype=np.float32)
        for k, r in enumerate(self.rules):
            for s, c in r.terms.items():
                m[k, index[s]] += c
        self.matrix = m

    def values(self, weights: np.ndarray) -> np.ndarray:
        """The parameter values for one frame (a new array, aligned with :attr:`ids`)."""
        v = self.matrix @ np.asarray(weights, dtype=np.float32)
        v += self.offset
        np.clip(v, self.lo, self.hi, out=v)
        return v
