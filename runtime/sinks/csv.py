"""CSV recorder sink (``live --record``): the live stream as Live Link Face CSV.

A recording never stops the live stream: when the disk fills up (or any other write
error), the recorder warns once, keeps the whole rows already written (a row cut short by
the failed write is cut off again), stops recording and the stream goes on.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52, LLF_VALUE_COUNT
from anytalk_rt.atomic import new_file_mode
from anytalk_rt.runtime.sinks.base import Frame, Sink, Warn, is_arkit_layout, stderr_warn


class CsvRecorder(Sink):
    """Records the live stream as Live Link Face CSV, the ``wav2csv`` layout
    (:mod:`anytalk_rt.runtime.writers`: same header, timecodes and decimals). Frames
    bound to a model's own (non-ARKit) names are written in ``wav2csv``'s plain layout
    instead: ``time`` in seconds, then one column per shape name.

    Rows are appended to a temporary file next to ``path`` as frames arrive and the
    file is moved into place by :meth:`close`, so ``path`` never holds a partial
    recording; a stream that produced no frame leaves no file. Rows reach the file in
    whole-row chunks of about :data:`CHUNK_BYTES`; a write error ends the recording
    there (see the module docstring) and is reported once through ``warn``.
    """

    #: Bytes of rows collected before they are handed to the OS (one write each).
    CHUNK_BYTES = 8192

    def __init__(self, path: str, fps: float, warn: Warn = stderr_warn):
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
        os.fchmod(fd, new_file_mode(self.path))  # mkstemp's 0600 -> what open() would give
        self._fd = fd
        self.warn = warn
        self._pending: list[str] = []  # whole lines not yet written
        self._pending_chars = 0
        self._size = 0  # bytes in the file, all whole lines
        self._lines = 0  # lines in the file (header included)
        self.failed: str | None = None  # why recording stopped early, None while it works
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
        self._line((",".join(["time"] + self.names_in) if self._plain else self._llf_header) + "\n")

    def _line(self, text: str) -> None:
        """Queue one whole line; write the queue once it holds a chunk."""
        self._pending.append(text)
        self._pending_chars += len(text)
        if self._pending_chars >= self.CHUNK_BYTES:
            self._flush()

    def _flush(self) -> None:
        """Write the queued lines; on an OS error keep only the whole lines on disk."""
        if not self._pending or self.failed is not None:
            return
        data = "".join(self._pending).encode("utf-8")
        lines = len(self._pending)
        self._pending.clear()
        self._pending_chars = 0
        done = 0
        try:
            while done < len(data):  # a full disk may first take part of it, then fail
                done += os.write(self._fd, data[done:])
        except OSError as exc:
            self._stop_recording(exc, data, done)
            return
        self._size += len(data)
        self._lines += lines

    def _stop_recording(self, exc: OSError, data: bytes, done: int) -> None:
        keep = data.rfind(b"\n", 0, done) + 1  # end of the last whole line that got out
        self._lines += data.count(b"\n", 0, keep)
        self._size += keep
        try:
            os.ftruncate(self._fd, self._size)  # drop a row cut short (frees space too)
        except OSError:
            pass  # not a regular file: nothing more can be done about the tail
        self.frames = max(0, self._lines - 1)  # rows in the file, header not counted
        self.failed = f"{exc.strerror or exc}"
        self.warn(f"{self.label}: cannot write ({self.failed}); recording stopped after "
                  f"{self.frames} frames (whole rows kept), the live stream goes on")

    def send(self, frame: Frame) -> None:
        if self.failed is not None:
            return
        if not self._header_done:
            self._header()
        if self._plain:
            w = np.clip(np.nan_to_num(frame.weights), 0.0, 1.0).tolist()
            self.frames += 1
            self._line(self._fmt_plain % (max(0.0, frame.time), *w) + "\n")
            return
        self._values[:52] = np.clip(np.nan_to_num(frame.weights[self._order]), 0.0, 1.0)
        row = f"{self._timecode(max(0.0, frame.time), self.fps)},{LLF_VALUE_COUNT},"
        self.frames += 1
        self._line(row + self._fmt % tuple(self._values) + "\n")

    def close(self) -> None:
        """Finalise: move the recording into place (or discard it if empty)."""
        from anytalk_rt.runtime.writers import OutputError

        if self._closed:
            return
        self._closed = True
        try:
            self._flush()
            os.close(self._fd)
            if self.frames:
                os.replace(self._tmp, self.path)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot finish the recording ({exc.strerror or exc})") from None
        finally:
            if os.path.exists(self._tmp):
                os.unlink(self._tmp)

    def stats(self) -> dict:
        out = {"sink": self.label, "frames": self.frames}
        if self.failed is not None:
            out["stopped"] = self.failed
        return out
