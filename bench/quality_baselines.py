"""What users would pick instead of the student, run on the same clips as the models.

Both baselines return (F,52) ARKit weights (Apple's ARKIT_52 order) at the teacher's
frame grid (frame ``i`` at ``i / FPS`` s); the mappings are documented in
``docs/QUALITY.md`` ("Baselines") and fixed here, never tuned on the benchmark clips.

* :func:`loudness_jaw` — the classic "audio-driven jaw": the RMS level of a 25 ms
  window centred on each frame, in dBFS, mapped linearly from :data:`JAW_FLOOR_DB`
  (jawOpen 0) to :data:`JAW_CEIL_DB` (jawOpen :data:`JAW_MAX`), clipped; no other shape.
* :func:`pylipsync_weights` — pylipsync (the PyPI port of uLipSync), its default
  analyser at 100 fps; each frame's A/I/U/E/O targets (already scaled by its own volume
  gate) are mixed into ARKit shapes with :data:`PYLIPSYNC_TO_ARKIT`.
"""
from __future__ import annotations

import numpy as np

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.errors import MissingDependency
from anytalk_rt.timebase import FPS, SAMPLE_RATE

JAW_FLOOR_DB, JAW_CEIL_DB, JAW_MAX = -50.0, -15.0, 0.6
JAW_WINDOW_S = 0.025

#: pylipsync phoneme -> ARKit weights at full target (uLipSync's A I U E O visemes).
PYLIPSYNC_TO_ARKIT: dict[str, dict[str, float]] = {
    "aa": {"jawOpen": 0.60},
    "ih": {"jawOpen": 0.20, "mouthStretchLeft": 0.40, "mouthStretchRight": 0.40},
    "ou": {"jawOpen": 0.15, "mouthFunnel": 0.30, "mouthPucker": 0.70},
    "ee": {"jawOpen": 0.35, "mouthStretchLeft": 0.30, "mouthStretchRight": 0.30},
    "oh": {"jawOpen": 0.45, "mouthFunnel": 0.60, "mouthPucker": 0.20},
    "silence": {},
}
BASELINES = ("loudness-jaw", "pylipsync")


def _to16k(audio: np.ndarray, sample_rate: int) -> np.ndarray:
    from anytalk_rt.runtime.resample import resample

    return np.asarray(resample(np.asarray(audio, np.float32), int(sample_rate), SAMPLE_RATE), np.float32)


def loudness_jaw(audio: np.ndarray, sample_rate: int, n_frames: int) -> np.ndarray:
    """jawOpen from the frame RMS level (dBFS), everything else 0."""
    x = _to16k(audio, sample_rate).astype(np.float64)
    half = int(JAW_WINDOW_S * SAMPLE_RATE) // 2
    pad = np.pad(x, (half, half + SAMPLE_RATE // FPS))
    c = np.concatenate([[0.0], np.cumsum(pad ** 2)])
    centre = np.arange(n_frames) * (SAMPLE_RATE // FPS) + half  # index into pad
    lo, hi = np.clip(centre - half, 0, len(pad)), np.clip(centre + half, 0, len(pad))
    rms = np.sqrt((c[hi] - c[lo]) / np.maximum(hi - lo, 1))
    db = 20 * np.log10(rms + 1e-10)
    w = np.zeros((n_frames, len(ARKIT_52)), np.float32)
    w[:, ARKIT_52.index("jawOpen")] = JAW_MAX * np.clip((db - JAW_FLOOR_DB) / (JAW_CEIL_DB - JAW_FLOOR_DB), 0, 1)
    return w


class PyLipSync:
    """The pylipsync analyser (loaded once) mapped to ARKit weights."""

    def __init__(self) -> None:
        try:
            import pylipsync
        except ImportError as exc:
            # Not in the [bench] extra: its numpy<2.4 pin would downgrade numpy; it runs on 2.4.
            raise MissingDependency("the pylipsync baseline needs pylipsync: pip install --no-deps "
                                    "pylipsync==0.2.1 (bash scripts/install.sh dev does), or pass "
                                    "--no-pylipsync") from exc
        self._an = pylipsync.PhonemeAnalyzer()

    def weights(self, audio: np.ndarray, sample_rate: int, n_frames: int) -> np.ndarray:
        """(n_frames, 52) weights: each frame's phoneme targets times the mapping table."""
        x = _to16k(audio, sample_rate)
        segs = self._an.extract_phoneme_segments(x, SAMPLE_RATE, fps=FPS)
        w = np.zeros((n_frames, len(ARKIT_52)), np.float32)
        for i, seg in enumerate(segs[:n_frames]):
            for ph in seg.phonemes:
                for shape, v in PYLIPSYNC_TO_ARKIT.get(ph.name, {}).items():
                    w[i, ARKIT_52.index(shape)] += float(ph.target) * v
        return np.clip(w, 0.0, 1.0)
