"""CSV recorder sink (``live --record``): the live stream as Live Link Face CSV."""
from __future__ import annotations

from typing import Sequence

import numpy as np
from anytalk_rt.runtime.sinks.base import Frame, Sink, is_arkit_layout

from anytalk_rt.arkit import ARKIT_52, LLF_VALUE_COUNT


class CsvRecorder(Sink):
    """Records the live stream as Live Link Face CSV, the ``wav2csv`` layout
    (:mod:`anytalk_rt.runtime.writers`: same header, timecodes and decimals). Frames
    bound to a model's own (non-ARKit) names are written in ``wav2csv``'s plain layout
    instead: ``time`` in seconds, then one column per shape name.

    Rows are appended to a temporary file next to ``path`` as frames arrive and the
    file is moved into place by :meth:`close`, so ``path`` never holds a partial
    recording; a stream that produced no frame leaves no file.
    """

    def __init__(self, path: str, fps: float):
        import os
        import tempfile
        from pathlib import Path

        from anytalk_rt.runtime.writers import DECIMALS, OutputError, llf_timecode

        from anytalk_rt.arkit import LLF_CSV_COLUMNS, LLF_SHAPE_ORDER

        self.path = Path(path)
        self.label = f"record {self.path}"
        self.fps = float(fps)
        self._timecode = llf_timecode
        self._order = np.array([ARKIT_52.index(n) for n in LLF_SHAPE_ORDER])
        self._fmt = ",".join([f"%.{DECIMALS}f"] * LLF_VALUE_COUNT)
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if not parent.is_dir():
            raise OutputError(f"{self.path}: output folder '{parent}' does not exist; create it first")
        if self.path.is_dir():
            raise OutputError(f"{self.path}: is a folder; give a file name for --record")
        try:
            fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=parent)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot write to '{parent}' ({exc.strerror or exc})") from exc
        self._fh = os.fdopen(fd, "w", encoding="utf-8", newline="")
        self._llf_header = ",".join(LLF_CSV_COLUMNS)
        self._decimals = DECIMALS
        self._values = np.zeros(LLF_VALUE_COUNT, dtype=np.float64)
        self.frames = 0
        self._closed = False
        self._plain = False
        self._header_done = False

    def bind(self, shape_names: Sequence[str]) -> None:
        """ARKit frames -> Live Link Face CSV; a model's own names -> plain CSV."""
        super().bind(shape_names)
        self._plain = not is_arkit_layout(shape_names)
        if self._plain:
            self._fmt_plain = ",".join([f"%.{self._decimals}f"] * (1 + len(self.names_in)))

    def _header(self) -> None:
        self._header_done = True
        self._fh.write((",".join(["time"] + self.names_in) if self._plain else self._llf_header) + "\n")

    def send(self, frame: Frame) -> None:
        if not self._header_done:
            self._header()
        if self._plain:
            w = np.clip(np.nan_to_num(frame.weights), 0.0, 1.0).tolist()
            self._fh.write(self._fmt_plain % (max(0.0, frame.time), *w) + "\n")
            self.frames += 1
            return
        self._values[:52] = np.clip(np.nan_to_num(frame.weights[self._order]), 0.0, 1.0)
        row = f"{self._timecode(max(0.0, frame.time), self.fps)},{LLF_VALUE_COUNT},"
        self._fh.write(row + self._fmt % tuple(self._values) + "\n")
        self.frames += 1

    def close(self) -> None:
        """Finalise: move the recording into place (or discard it if empty)."""
        import os

        if self._closed:
            return
        self._closed = True
        try:
            self._fh.close()
            if self.frames:
                os.replace(self._tmp, self.path)
        finally:
            if os.path.exists(self._tmp):
                os.unlink(self._tmp)

    def stats(self) -> dict:
        return {"sink": self.label, "frames": self.frames}
