"""Model-rate curves -> curves at an output frame rate: offline and streaming, identical.

Output frame ``j`` is at ``j / fps`` seconds, linearly interpolated between the two
model frames around it (model frame ``k`` is at ``k / rate``) and held at the ends.
:class:`TrackResampler` gives byte-identical values to :func:`resample_track` whatever
the blocks it is fed, holding back only the frames still waiting for their right
neighbour, so a file of any length converts in flat memory.
"""
from __future__ import annotations

import math

import numpy as np


def _interp(track: np.ndarray, pos: np.ndarray, base: int, last: int) -> np.ndarray:
    """Rows of ``track`` (model frames from index ``base``) interpolated at positions ``pos``
    (model frames, already clipped to [0, last]); ``last`` is the last frame index."""
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, last)
    a = (pos - i0).astype(np.float32)
    shape = (-1,) + (1,) * (track.ndim - 1)
    return track[i0 - base] * (1 - a).reshape(shape) + track[i1 - base] * a.reshape(shape)


def resample_track(weights: np.ndarray, feat: np.ndarray, rate: float,
                   times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of a track sampled at ``k / rate`` onto ``times`` (held at the ends)."""
    n = weights.shape[0]
    pos = np.clip(times * rate, 0.0, n - 1)
    w = _interp(weights, pos, 0, n - 1)
    f = _interp(feat, pos, 0, n - 1)
    return np.clip(w, 0.0, 1.0).astype(np.float32), f.astype(np.float32)


def output_frames(n_samples: int, sample_rate: int, fps: float) -> int:
    """Output frames for ``n_samples`` of audio at ``sample_rate``: ``ceil(duration * fps)``, >= 1."""
    return max(1, math.ceil(n_samples * float(fps) / int(sample_rate) - 1e-9))


class TrackResampler:
    """Streaming :func:`resample_track` of weights: push model frames, get output frames.

    Args:
        rate: model frames per second.
        fps: output frames per second.
    """

    def __init__(self, rate: float, fps: float):
        self.rate, self.fps = rate, float(fps)
        self.n_out = 0  # output frames emitted
        self.n_in = 0  # model frames received
        self._base = 0  # model index of the first kept frame
        self._kept: np.ndarray | None = None

    def _take(self, weights: np.ndarray) -> None:
        w = np.asarray(weights)
        self._kept = w if self._kept is None else np.concatenate([self._kept, w])
        self.n_in += len(w)

    def _emit(self, j_end: int, last: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Output frames from ``n_out`` up to ``j_end`` whose model frames are here
        (``last``: the final frame index once the track is complete, else None)."""
        times = np.arange(self.n_out, max(self.n_out, j_end), dtype=np.float64) / self.fps
        pos = times * self.rate
        if last is None:  # frame i0 needs i0 + 1 too; clipping is inactive before the end
            times = times[np.floor(pos) + 2 <= self.n_in]
            pos = pos[:len(times)]
        else:
            pos = np.clip(pos, 0.0, last)
        if self._kept is None or len(times) == 0:
            return times, np.zeros((0,) + ((self._kept.shape[1],) if self._kept is not None else (0,)),
                                   np.float32)
        w = np.clip(_interp(self._kept, pos, self._base, self.n_in - 1 if last is None else last),
                    0.0, 1.0).astype(np.float32)
        self.n_out += len(times)
        drop = int(np.floor(pos[-1])) - self._base  # later frames never look further back
        if drop > 0:
            self._kept = self._kept[drop:]
            self._base += drop
        return times, w

    def push(self, weights: np.ndarray, max_out: int) -> tuple[np.ndarray, np.ndarray]:
        """Add model frames; return (times, weights) of the output frames now complete,
        at most up to output frame ``max_out`` (exclusive)."""
        self._take(weights)
        return self._emit(max_out, None)

    def finish(self, n_out: int) -> tuple[np.ndarray, np.ndarray]:
        """The track is complete: the remaining output frames up to ``n_out`` (exclusive)."""
        if self.n_in == 0:
            raise ValueError("no model frames to resample")
        return self._emit(n_out, self.n_in - 1)
