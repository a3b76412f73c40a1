"""Render fixtures: small renderers of the built-in rig and a known-weights talking video.

* ``renderer_256`` (session): :class:`Renderer` of the facecap head at 256x256.
* :func:`talking_weights`: a deterministic (F, 52) mouth animation (jaw, close, funnel,
  smile) at any frame rate, the "known weights" of round-trip tests.
* :func:`render_talking_video`: render such weights (with optional small head motion) to
  an MP4 with a tone track, returning the weights and poses used per video frame.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="session")
def renderer_256(builtin_rig):
    """The built-in rig rendered at 256x256 (no supersampling)."""
    from anytalk_rt.train_distill.teacher.video.render import Renderer

    return Renderer(builtin_rig, size=256)


def talking_weights(rig, n_frames: int, fps: float, seed: int = 0) -> np.ndarray:
    """(F, N) smooth speech-like weights: syllable-rate jaw, lip closures, funnel and smile."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / fps
    w = np.zeros((n_frames, rig.n_shapes), np.float32)
    ph = rng.uniform(0, 2 * np.pi, 4)
    jaw = 0.35 * (0.5 + 0.5 * np.sin(2 * np.pi * 3.1 * t + ph[0])) ** 1.5
    jaw *= 0.6 + 0.4 * np.sin(2 * np.pi * 0.7 * t + ph[1]) ** 2
    w[:, rig.index("jawOpen")] = jaw
    w[:, rig.index("mouthFunnel")] = 0.3 * np.clip(np.sin(2 * np.pi * 0.9 * t + ph[2]), 0, None)
    smile = 0.35 * np.clip(np.sin(2 * np.pi * 0.5 * t + ph[3]), 0, None)
    w[:, rig.index("mouthSmileLeft")] = smile
    w[:, rig.index("mouthSmileRight")] = smile
    return w


def head_motion(n_frames: int, fps: float, amount: float = 1.0):
    """Per-frame :class:`HeadPose` list: slow roll/yaw/pitch, drift and scale breathing."""
    from anytalk_rt.train_distill.teacher.video.render import HeadPose

    t = np.arange(n_frames) / fps
    return [HeadPose(pitch=amount * 2.0 * np.sin(2 * np.pi * 0.3 * x),
                     yaw=amount * 3.0 * np.sin(2 * np.pi * 0.2 * x + 1.0),
                     roll=amount * 4.0 * np.sin(2 * np.pi * 0.25 * x + 0.5),
                     scale=1.0 + amount * 0.04 * np.sin(2 * np.pi * 0.15 * x),
                     shift_px=(amount * 6.0 * np.sin(2 * np.pi * 0.2 * x),
                               amount * 4.0 * np.cos(2 * np.pi * 0.27 * x)))
            for x in t]


def write_tone(path: Path, duration: float, sr: int = 16000) -> Path:
    """A quiet 220 Hz tone WAV of ``duration`` seconds (16-bit mono)."""
    import soundfile as sf

    n = int(round(duration * sr))
    x = 0.1 * np.sin(2 * np.pi * 220 * np.arange(n) / sr)
    sf.write(str(path), x.astype(np.float32), sr, subtype="PCM_16")
    return path


def render_talking_video(renderer, path: Path, weights: np.ndarray, fps: float = 25.0,
                         poses=None, audio: Path | None = None) -> Path:
    """Render ``weights`` (F, N) at ``fps`` to ``path`` (MP4), with ``audio`` when given."""
    from anytalk_rt.train_distill.teacher.video.media_write import write_mp4

    frames = (renderer.render(w, None if poses is None else poses[i]) for i, w in enumerate(weights))
    write_mp4(path, frames, fps, (renderer.size, renderer.size), audio=audio, n_frames=len(weights))
    return path


@pytest.fixture(scope="session")
def dlib_detector():
    """The dlib 68-point detector; skips when dlib-bin or libdlib-data is not installed."""
    pytest.importorskip("dlib", reason="pip install dlib-bin (teacher extra)")
    from anytalk_rt.errors import MissingDependency
    from anytalk_rt.train_distill.teacher.video.landmark_detect import DlibDetector

    try:
        return DlibDetector()
    except MissingDependency as exc:
        pytest.skip(str(exc))
