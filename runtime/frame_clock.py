"""Live output frames on the audio clock: the frame resampler (engine frames at 100 Hz ->
frames at ``fps``) and the capture clock (monotonic arrival time of audio samples).

Every frame is stamped with *audio* time (samples delivered / rate), never wall time.
:class:`FrameResampler` turns the engine's frames into frames at ``fps`` on audio time,
either by linear interpolation (emitting frame ``j``, time ``j / fps``, as soon as an
engine frame at or after that time exists) or by holding the latest engine frame at or
before it (emitted with that engine frame, showing the pose of up to one engine hop
earlier). No frame index is ever skipped.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from anytalk_rt.errors import AnyTalkError

SAMPLINGS = ("linear", "hold")
"""How output frames are taken from the 100 Hz engine frames (see :class:`FrameResampler`)."""


def check_sampling(sampling: str) -> None:
    """Refuse an unknown frame sampling with a one-line :class:`AnyTalkError`."""
    if sampling not in SAMPLINGS:
        raise AnyTalkError(f"frame sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")


class FrameResampler:
    """Engine frames (increasing audio times) -> frames at ``fps`` on the audio clock.

    ``sampling="linear"`` interpolates between the engine frames either side of an output
    frame's time, so a frame waits for the engine frame after it (one engine hop of
    latency). ``"hold"`` gives an output frame the latest engine frame at or before its
    time (``step`` = engine frame spacing, s): it goes out as soon as that frame exists,
    one hop sooner, showing the pose of up to one hop earlier (at 60 fps from 100 Hz:
    0, 6.7 or 3.3 ms). Each output is ``(index, time, weights, pose_time)``, where
    ``pose_time`` is the audio time of the pose the weights show (``time`` when
    interpolated); latency is measured from it.
    """

    def __init__(self, fps: float, sampling: str = "linear", step: float | None = None):
        if not fps > 0 or not math.isfinite(fps):
            raise AnyTalkError(f"--fps must be a positive number, got {fps}")
        check_sampling(sampling)
        if sampling == "hold" and not (step is not None and step > 0):
            raise AnyTalkError("held frames need the engine frame spacing (step > 0 s)")
        self.fps = float(fps)
        self.sampling = sampling
        self.step = None if step is None else float(step)
        self.next_index = 0
        self._prev_t: float | None = None
        self._prev_w: np.ndarray | None = None

    def feed(self, times: np.ndarray, weights: np.ndarray,
             end: float | None = None) -> list[tuple[int, float, np.ndarray, float]]:
        """Add engine frames; returns the output frames ``(index, time, weights, pose_time)`` now due.

        ``end`` (s): the end of the audio, when these are the stream's last frames. Held
        frames stop before it (``ceil(duration x fps)`` frames in all, as interpolated
        frames and ``wav2csv``); the last engine frame would otherwise cover a hop past it.
        """
        out = []
        ts = np.asarray(times, dtype=np.float64).tolist()
        ws = np.asarray(weights, dtype=np.float32)
        if self.sampling == "hold":
            step = self.step
            # Frames before t + step take this engine frame's weights as they are (shared,
            # not copied: post-processing writes into a copy of its own).
            for t, w in zip(ts, ws):
                stop = t + step - 1e-9
                if end is not None:
                    stop = min(stop, end - 1e-9)
                while self.next_index / self.fps < stop:
                    out.append((self.next_index, self.next_index / self.fps, w, t))
                    self.next_index += 1
            return out
        for t, w in zip(ts, ws):
            while self.next_index / self.fps <= t + 1e-9:
                tj = self.next_index / self.fps
                if self._prev_t is None or tj <= self._prev_t or t <= self._prev_t:
                    wj = w.copy() if self._prev_w is None or tj >= t else self._prev_w.copy()
                else:
                    a = (tj - self._prev_t) / (t - self._prev_t)
                    wj = self._prev_w + (w - self._prev_w) * np.float32(a)
                out.append((self.next_index, tj, wj, tj))
                self.next_index += 1
            self._prev_t, self._prev_w = float(t), w
        return out


class CaptureClock:
    """Capture (monotonic) time of audio samples, from the ring's block stamps."""

    def __init__(self, sample_rate: int, keep: int = 2048):
        self.sample_rate = sample_rate
        self._blocks: deque[tuple[int, int, float]] = deque(maxlen=keep)

    def add(self, start: int, end: int, wall_end: float) -> None:
        """Record a block of samples [start, end) whose last sample arrived at ``wall_end``."""
        self._blocks.append((start, end, wall_end))

    def wall_of(self, t: float) -> float | None:
        """Estimated capture time of the sample at audio time ``t`` (None if unknown)."""
        s = t * self.sample_rate
        for start, end, wall in reversed(self._blocks):
            if start <= s < end or (s < start and start == self._blocks[0][0]):
                return wall - (end - s) / self.sample_rate
            if s >= end:  # after the newest block we know of
                return wall + (s - end) / self.sample_rate
        return None
