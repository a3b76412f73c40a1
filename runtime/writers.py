"""Write blendshape curves as Live Link Face CSV, plain CSV or JSON, atomically.

All writers take ``times`` (n,) in seconds, ``weights`` (n, N) and the model's N shape
names. Values are clipped to [0, 1] and written with :data:`DECIMALS` decimals. Files
are written to a temporary file in the destination folder and moved into place with
``os.replace``, so a reader never sees a partial file; :func:`curve_file` writes the
CSV formats row block by row block, in flat memory, for files of any length.

Live Link Face timecode convention (``HH:MM:SS:FF.mmm``, time counted from 0 at the
start of the audio): ``HH:MM:SS`` is the whole second containing the sample time,
``FF`` the frame within that second at the output fps and ``.mmm`` the fraction of a
frame elapsed since frame ``FF`` began, in thousandths. Frames sampled at ``i / fps``
therefore read ``FF.000``; e.g. at 60 fps frame 61 is ``00:00:01:01.000``.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Mapping, Sequence

import numpy as np

from anytalk_rt.atomic import atomic_target
from anytalk_rt.arkit import ARKIT_52, LLF_CSV_COLUMNS, LLF_HEAD_EYE, LLF_SHAPE_ORDER, match_arkit
from anytalk_rt.errors import AnyTalkError

#: Decimal places of every written value.
DECIMALS = 6
#: Output formats and their file extension.
FORMATS: dict[str, str] = {"llf": ".csv", "plain": ".csv", "json": ".json"}


class OutputError(AnyTalkError):
    """An output file cannot be written (missing folder, permissions, disk full)."""


def llf_timecode(t: float, fps: float) -> str:
    """Live Link Face timecode ``HH:MM:SS:FF.mmm`` for time ``t`` seconds at ``fps``."""
    if t < 0 or not math.isfinite(t):
        raise ValueError(f"timecode needs a finite time >= 0, got {t}")
    sec = math.floor(t + 1e-9)
    frames = (t - sec) * fps
    if abs(frames - round(frames)) < 1e-6:  # undo float error of i/fps
        frames = float(round(frames))
    ff = int(math.floor(frames))
    if ff >= math.ceil(fps):  # t just below a whole second
        sec, ff, frames = sec + 1, 0, 0.0
    milli = min(999, int(round((frames - ff) * 1000)))
    hh, rem = divmod(sec, 3600)
    mm, ss = divmod(rem, 60)
    return f"{hh:02d}:{mm:02d}:{ss:02d}:{ff:02d}.{milli:03d}"


def _check(times: np.ndarray, weights: np.ndarray, shape_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[0] != len(times) or weights.shape[1] != len(shape_names):
        raise ValueError(f"weights {weights.shape} must be (len(times)={len(times)}, "
                         f"len(shape_names)={len(shape_names)})")
    # NaN would survive clip; a model never emits it, but never write it either.
    return times, np.clip(np.nan_to_num(weights, nan=0.0), 0.0, 1.0)


def is_arkit_model(shape_names: Sequence[str]) -> bool:
    """True when every shape name is an ARKit blendshape (in any spelling)."""
    return len(shape_names) > 0 and len(match_arkit(shape_names)) == len(shape_names)


def columns_for(shape_names: Sequence[str], order: Sequence[str]) -> np.ndarray:
    """Index into ``shape_names`` for each ARKit name of ``order`` (-1 where the model lacks it)."""
    found = match_arkit(shape_names)
    return np.array([found.get(n, -1) for n in order], dtype=np.int64)


def _select(weights: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Columns ``index`` of ``weights``; -1 gives a zero column."""
    padded = np.concatenate([weights, np.zeros((len(weights), 1))], axis=1)
    return padded[:, np.where(index < 0, weights.shape[1], index)]


def _rows(lead: list[str], values: np.ndarray) -> list[str]:
    fmt = ",".join([f"%.{DECIMALS}f"] * values.shape[1])
    return [f"{a},{fmt % tuple(v)}" if values.shape[1] else a for a, v in zip(lead, values)]


def _llf_lines(times: np.ndarray, weights: np.ndarray, shape_names: Sequence[str], fps: float) -> list[str]:
    times, weights = _check(times, weights, shape_names)
    values = np.concatenate([_select(weights, columns_for(shape_names, LLF_SHAPE_ORDER)),
                             np.zeros((len(times), len(LLF_HEAD_EYE)))], axis=1)
    lead = [f"{llf_timecode(t, fps)},{values.shape[1]}" for t in times]
    return _rows(lead, values)


def format_llf(times: np.ndarray, weights: np.ndarray, shape_names: Sequence[str], fps: float) -> str:
    """Live Link Face CSV text: header :data:`LLF_CSV_COLUMNS`, one row per frame.

    ARKit shapes are matched by name (any spelling); shapes the model lacks and the
    nine head/eye rotation columns are written as 0.
    """
    return "\n".join([",".join(LLF_CSV_COLUMNS)] + _llf_lines(times, weights, shape_names, fps)) + "\n"


def plain_layout(shape_names: Sequence[str]) -> tuple[list[str], np.ndarray]:
    """Column names and source indices of the plain/JSON layout.

    ARKit models: the 52 ARKit names in Apple's order (missing shapes 0). Any other
    model: its own shape names in its own order.
    """
    if is_arkit_model(shape_names):
        return list(ARKIT_52), columns_for(shape_names, ARKIT_52)
    return list(shape_names), np.arange(len(shape_names), dtype=np.int64)


def _plain_header(shape_names: Sequence[str]) -> str:
    return ",".join(["time"] + plain_layout(shape_names)[0])


def _plain_lines(times: np.ndarray, weights: np.ndarray, shape_names: Sequence[str]) -> list[str]:
    times, weights = _check(times, weights, shape_names)
    lead = [f"{t:.{DECIMALS}f}" for t in times]
    return _rows(lead, _select(weights, plain_layout(shape_names)[1]))


def format_plain(times: np.ndarray, weights: np.ndarray, shape_names: Sequence[str]) -> str:
    """Plain CSV text: ``time`` (seconds) then one column per shape (see :func:`plain_layout`)."""
    return "\n".join([_plain_header(shape_names)] + _plain_lines(times, weights, shape_names)) + "\n"


def format_json(times: np.ndarray, weights: np.ndarray, shape_names: Sequence[str], fps: float,
                meta: Mapping[str, Any] | None = None) -> str:
    """JSON text::

        {"format": "anytalk-rt-curves", "version": 1, "fps": 60, "n_frames": n,
         "shape_names": [...], "frames": [{"time": 0.0, "weights": [...]}, ...], ...meta}

    ``weights`` follow ``shape_names`` (the :func:`plain_layout` columns).
    """
    times, weights = _check(times, weights, shape_names)
    names, index = plain_layout(shape_names)
    values = np.round(_select(weights, index), DECIMALS)
    doc: dict[str, Any] = {"format": "anytalk-rt-curves", "version": 1, "fps": fps,
                           "n_frames": int(len(times)), "shape_names": names}
    doc.update(dict(meta or {}))
    doc["frames"] = [{"time": round(float(t), DECIMALS), "weights": v.tolist()}
                     for t, v in zip(times, values)]
    return json.dumps(doc, separators=(",", ":")) + "\n"


class CurveWriter:
    """Writes curves in ``fmt`` to an open text file block by block (see :func:`curve_file`).

    LLF and plain CSV rows go out as each :meth:`write` comes; JSON needs the frame
    count up front, so its frames are kept and written by :meth:`finish`. The text is
    byte-identical to :func:`format_llf` / :func:`format_plain` / :func:`format_json`
    of all the blocks at once.
    """

    def __init__(self, fh: IO[str], fmt: str, shape_names: Sequence[str], fps: float,
                 meta: Mapping[str, Any] | None = None):
        if fmt not in FORMATS:
            raise ValueError(f"unknown format {fmt!r}; choose one of {sorted(FORMATS)}")
        self.fh, self.fmt, self.names, self.fps, self.meta = fh, fmt, list(shape_names), fps, meta
        self.n_frames = 0
        self._kept: list[tuple[np.ndarray, np.ndarray]] = []
        if fmt == "llf":
            fh.write(",".join(LLF_CSV_COLUMNS) + "\n")
        elif fmt == "plain":
            fh.write(_plain_header(self.names) + "\n")

    def write(self, times: np.ndarray, weights: np.ndarray) -> None:
        """Add frames: ``times`` (n,) seconds, ``weights`` (n, N) over the shape names."""
        if self.fmt == "json":
            _check(times, weights, self.names)
            self._kept.append((np.array(times, np.float64).reshape(-1), np.array(weights, np.float64)))
        else:
            lines = (_llf_lines(times, weights, self.names, self.fps) if self.fmt == "llf"
                     else _plain_lines(times, weights, self.names))
            self.fh.write("".join(line + "\n" for line in lines))
        self.n_frames += len(np.reshape(times, -1))

    def finish(self) -> None:
        """Write what is still held (the JSON document)."""
        if self.fmt == "json":
            n = len(self.names)
            times = np.concatenate([t for t, _ in self._kept]) if self._kept else np.zeros(0)
            weights = np.concatenate([w for _, w in self._kept]) if self._kept else np.zeros((0, n))
            self._kept = []
            self.fh.write(format_json(times, weights, self.names, self.fps, self.meta))


@contextmanager
def curve_file(path: str | os.PathLike, fmt: str, shape_names: Sequence[str], fps: float,
               meta: Mapping[str, Any] | None = None) -> Iterator[CurveWriter]:
    """A :class:`CurveWriter` on a temp file that replaces ``path`` atomically on a clean exit.

    The folder must exist and ``path`` must not be a folder (:class:`OutputError`
    otherwise); on any failure the temp file is removed and ``path`` is left as it was.
    """
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"{p}: output folder '{parent}' does not exist; create it first")
    if p.is_dir():
        raise OutputError(f"{p}: is a folder; give a file name")
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; choose one of {sorted(FORMATS)}")
    try:
        with atomic_target(p) as tmp, open(tmp, "w", encoding="utf-8", newline="") as fh:
            writer = CurveWriter(fh, fmt, shape_names, fps, meta)
            yield writer
            writer.finish()
    except OSError as exc:
        raise OutputError(f"{p}: cannot be written ({exc.strerror or exc})") from exc


def write_curves(path: str | os.PathLike, fmt: str, times: np.ndarray, weights: np.ndarray,
                 shape_names: Sequence[str], fps: float, meta: Mapping[str, Any] | None = None) -> None:
    """Write curves in ``fmt`` (``llf``, ``plain`` or ``json``) to ``path`` atomically."""
    times, weights = _check(times, weights, shape_names)  # a shape mismatch leaves no file
    with curve_file(path, fmt, shape_names, fps, meta) as writer:
        writer.write(times, weights)
