"""Talking-head video -> teacher clip: AnyTalk's landmark lifting (step 4 of the paper).

For each frontal talking-head video of the character (a CsF/Hallo output, or any
frontal recording) with its audio:

1. decode the frames with ffmpeg (raw RGB over a pipe) and the audio as 16 kHz mono
   (:mod:`.video_io`);
2. detect 68 landmarks per frame (:mod:`.landmark_detect`; a frame without a face
   reuses the previous face box, and frames still without landmarks are filled in
   time from their neighbours);
3. map every frame onto the neutral render with a homography estimated from the
   rig's expression-invariant landmarks (:mod:`anytalk_rt.homography`), removing head
   motion;
4. turn the warped talk landmarks into features relative to the landmarks the same
   detector finds on the neutral render (this cancels the detector's constant bias on
   this character), resample them from the video's rate to the set's 100 fps;
5. solve blendshape weights (:mod:`anytalk_rt.solver`, with its Gaussian filter) and
   write a teacher clip with :class:`.store_writer.TeacherSetWriter`.

Each video is validated first (readable, frame rate, resolution, audio length within
80 ms of the video, a face in >= 98 % of frames, a stable head); a failure rejects only
that video with a one-line reason.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anytalk_rt.errors import AnyTalkError, RigError
from anytalk_rt.landmarks import TALK_LANDMARKS, RigLandmarks, to_features
from anytalk_rt.timebase import SAMPLE_RATE
from anytalk_rt.train_distill.teacher.video.video_io import (VIDEO_EXTENSIONS, VideoInfo, VideoRejected, iter_frames,
                                                             probe_video, read_audio_16k)


@dataclass
class IngestConfig:
    """Validation limits and lifting options of :class:`VideoTeacher`."""

    fps_out: float = 100.0
    """Frame rate of the teacher clip (the set's)."""
    expected_fps: float | None = None
    """Reject videos whose frame rate differs (CsF outputs 25); None = accept 10..120 fps."""
    min_size: int = 128
    """Reject videos whose smaller side is below this many pixels."""
    max_av_mismatch_s: float = 0.08
    """Reject when audio and video lengths differ by more (seconds)."""
    min_face_fraction: float = 0.98
    """Reject when fewer frames than this have a detected face."""
    max_stable_residual: float = 0.15
    """Reject when the 95th percentile of the stable-landmark homography residual, in
    neutral mouth widths, exceeds this (the head is not rigid / not frontal enough)."""
    keep: float = 0.5
    """Fraction of the 68 landmarks used for the homography (the most stable)."""
    render_size: int = 512
    """Size of the neutral render the frames are mapped onto (match the videos); features
    are in mouth widths, so this sets precision, not units."""
    sigma_s: float = 0.0
    """Gaussian filter on features and weights, in seconds (0 = off: applied to both, 0.03 s
    cut the peak openings by a third; dlib's jitter on H.264 costs less than that)."""
    head_pose: str = "rig"
    """How head motion is removed: "rig" (a per-frame affine camera on the rig's 3D
    landmarks, :mod:`.head_pose`) or "homography" (a plane; loses the lips under yaw/pitch)."""
    resample: str = "cubic"
    """Video rate -> fps_out: "cubic" (a spline through the frames: keeps the openings
    that fall between two video frames) or "linear" (flattens them)."""
    solver: dict[str, Any] = field(default_factory=dict)
    """Overrides of :class:`anytalk_rt.solver.SolverConfig` (sigma is set from sigma_s)."""


@dataclass
class Lifted:
    """A video lifted to the teacher's frame rate.

    Attributes:
        feat: (F,14,2) float32 features (filtered) at ``fps``.
        weights: (F,N) float32 solved weights (filtered) at ``fps``.
        weights_resolved: (F,N) float32 re-solve of ``feat`` with the default solver.
        stats: numbers for the manifest/provenance.
    """

    feat: np.ndarray
    weights: np.ndarray
    weights_resolved: np.ndarray
    stats: dict[str, Any]


def _fill_missing(lm: np.ndarray) -> np.ndarray:
    """Interpolate NaN frames of (F,68,2) landmarks in time from the found ones."""
    found = np.all(np.isfinite(lm), axis=(1, 2))
    if found.all() or not found.any():
        return lm
    t = np.arange(len(lm))
    out = lm.copy()
    flat = out.reshape(len(lm), -1)
    good = np.flatnonzero(found)
    for k in range(flat.shape[1]):
        flat[~found, k] = np.interp(t[~found], good, flat[good, k])
    return out


def resample_cubic(x: np.ndarray, fps_in: float, fps_out: float, n_out: int) -> np.ndarray:
    """(F,...) frames at ``fps_in`` -> ``n_out`` frames at ``fps_out`` by a cubic spline.

    Linear interpolation never goes above the higher of two neighbouring frames, so an
    opening whose peak falls between two video frames comes back cut flat; the spline
    follows the curvature through the peak. Times past the last frame hold its value.
    """
    from anytalk_rt.train_distill.teacher.store import resample_frames

    x = np.asarray(x, np.float64)
    if len(x) < 4:
        return resample_frames(x, fps_in, fps_out, n_out)
    from scipy.interpolate import CubicSpline

    t = np.arange(n_out, dtype=np.float64) / fps_out
    t = np.minimum(t, (len(x) - 1) / fps_in)
    return CubicSpline(np.arange(len(x)) / fps_in, x, axis=0, bc_type="natural")(t)


class VideoTeacher:
    """Lift talking-head videos of one rig to teacher clips.

    Args:
        rig: the character (its landmark vertices define the talk landmarks).
        detector: a :class:`.landmark_detect.LandmarkDetector` (default dlib).
        config: validation and lifting options.
    """

    def __init__(self, rig, detector=None, config: IngestConfig | None = None) -> None:
        from anytalk_rt.homography import stable_landmarks
        from anytalk_rt.train_distill.teacher.video.landmark_detect import DlibDetector
        from anytalk_rt.train_distill.teacher.video.render import Renderer

        self.rig = rig
        self.config = config or IngestConfig()
        self.detector = detector or DlibDetector()
        from anytalk_rt.landmarks import rig_camera

        size = int(self.config.render_size)
        self.rl = RigLandmarks(rig, rig_camera(rig, size))
        self.renderer = Renderer(rig, size=size, ssaa=2)
        self.neutral_px = self._detect_render(None, "the neutral render")
        self.stable_ids = stable_landmarks(self.rl, self.config.keep)
        self.neutral_width = float(np.hypot(*(self.neutral_px[54] - self.neutral_px[48])))

    def _detect_render(self, weights, what: str) -> np.ndarray:
        lm = self.detector.detect(self.renderer.render(weights))
        if lm is None:
            raise RigError(f"{self.rig.source or self.rig.rig_id}: {self.detector.name} finds no face "
                           f"on {what}; run the preflight (anytalk-rt teacher anytalk-bundle) or "
                           "leave that shape out")
        return np.asarray(lm, np.float64)

    # ------------------------------------------------------------------ landmarks
    def detect_frames(self, frames) -> tuple[np.ndarray, np.ndarray]:
        """(F,68,2) landmarks of the frames (NaN where none) and (F,) bool "face detected".

        With a tracking-capable detector (dlib) a frame where detection misses reuses the
        last face box for the shape predictor, but still counts as not detected.
        """
        rows, found = [], []
        box = None
        track = hasattr(self.detector, "face_box") and hasattr(self.detector, "landmarks_in_box")
        for img in frames:
            if track:
                b = self.detector.face_box(img)
                found.append(b is not None)
                box = b or box
                lm = None if box is None else self.detector.landmarks_in_box(img, box)
            else:
                lm = self.detector.detect(img)
                found.append(lm is not None)
            rows.append(np.full((68, 2), np.nan) if lm is None else np.asarray(lm, np.float64))
        return np.asarray(rows, np.float64).reshape(-1, 68, 2), np.asarray(found, bool)

    # ------------------------------------------------------------------ lifting
    def lift(self, lm: np.ndarray, video_fps: float, duration: float) -> Lifted:
        """Video landmarks (F,68,2) at ``video_fps`` -> features and weights at ``fps_out``.

        ``duration`` is the audio length in seconds: the clip has ceil(duration*fps_out) frames.
        """
        from scipy.ndimage import gaussian_filter1d

        from anytalk_rt.homography import estimate_homographies, warp_points
        from anytalk_rt.solver import solve_features
        from anytalk_rt.solver_config import SolverConfig
        from anytalk_rt.train_distill.teacher.store import n_frames_for, resample_frames

        cfg = self.config
        lm = _fill_missing(np.asarray(lm, np.float64))
        if not np.all(np.isfinite(lm)):
            raise VideoRejected("no face found in any frame")
        n_interp = 0
        if cfg.head_pose == "rig":
            from anytalk_rt.train_distill.teacher.video.head_pose import frontalize

            fr = frontalize(lm, self.rl, self.neutral_px, self.stable_ids)
            warped, resid = fr.frontal, fr.residual
        else:
            hom = estimate_homographies(lm, self.neutral_px, self.stable_ids)
            warped, n_interp = warp_points(hom.H, lm), int(hom.n_interpolated)
            resid = np.linalg.norm(warped[:, self.stable_ids] - self.neutral_px[self.stable_ids],
                                   axis=2).mean(1)
        resid_p95 = float(np.percentile(resid, 95) / self.neutral_width)
        talk = list(TALK_LANDMARKS)
        # Displacement from the detector's own neutral, in the rig's mouth widths: the
        # detector's constant offset on this character cancels out.
        feat_v = to_features(warped[:, talk], self.neutral_px[talk], self.rl.width_px)
        n_out = n_frames_for(duration, cfg.fps_out)
        if cfg.resample == "cubic":
            feat = resample_cubic(feat_v.astype(np.float64), video_fps, cfg.fps_out, n_out)
        else:
            feat = resample_frames(feat_v.astype(np.float64), video_fps, cfg.fps_out, n_out)
        sigma = cfg.sigma_s * cfg.fps_out
        if sigma > 0 and len(feat) > 1:
            feat = gaussian_filter1d(feat, sigma, axis=0, mode="nearest")
        solver_cfg = SolverConfig(**{**cfg.solver, "sigma": 0.0})
        res = solve_features(self.rl, feat, solver_cfg)
        from anytalk_rt.filters import gaussian_filter_time

        weights = gaussian_filter_time(res.weights, sigma) if sigma > 0 else res.weights
        fit = self.rl.features(weights) - feat
        resolved = solve_features(self.rl, feat, SolverConfig()).weights
        stats = {"video_fps": float(video_fps), "video_frames": int(len(lm)),
                 "homography_interpolated": n_interp, "head_pose": cfg.head_pose,
                 "resample": cfg.resample,
                 "stable_residual_p95": round(resid_p95, 5),
                 "feature_fit_rmse": round(float(np.sqrt((fit ** 2).sum(-1).mean())), 5),
                 "solver": solver_cfg.to_dict(), "sigma_s": cfg.sigma_s, "detector": self.detector.name,
                 "stable_ids": [int(i) for i in self.stable_ids]}
        return Lifted(feat=feat.astype(np.float32), weights=np.clip(weights, 0, 1).astype(np.float32),
                      weights_resolved=np.clip(resolved, 0, 1).astype(np.float32), stats=stats)

    # ------------------------------------------------------------------ one video
    def validate(self, info: VideoInfo, audio: np.ndarray) -> None:
        """Raise :class:`VideoRejected` when the video's format or audio length is wrong."""
        cfg = self.config
        if cfg.expected_fps is not None and abs(info.fps - cfg.expected_fps) > 0.01:
            raise VideoRejected(f"{info.path}: frame rate {info.fps:g} fps, expected {cfg.expected_fps:g}")
        if not 10 <= info.fps <= 120:
            raise VideoRejected(f"{info.path}: frame rate {info.fps:g} fps is outside 10-120")
        if min(info.width, info.height) < cfg.min_size:
            raise VideoRejected(f"{info.path}: resolution {info.width}x{info.height} is below "
                                f"{cfg.min_size} pixels")
        gap = len(audio) / SAMPLE_RATE - info.duration
        if abs(gap) > cfg.max_av_mismatch_s:
            which = "shorter" if gap < 0 else "longer"
            raise VideoRejected(f"{info.path}: audio is {abs(gap) * 1000:.0f} ms {which} than the video "
                                f"(limit {cfg.max_av_mismatch_s * 1000:.0f} ms)")

    def ingest(self, video: str | os.PathLike, audio: str | os.PathLike | None = None
               ) -> tuple[np.ndarray, Lifted]:
        """Validate and lift one video; returns (16 kHz audio, :class:`Lifted`).

        ``audio`` is a separate audio file; default: the video's own audio track.
        Raises :class:`VideoRejected` with the reason when the video is unusable.
        """
        info = probe_video(video)
        if audio is None and not info.has_audio:
            raise VideoRejected(f"{video}: video has no audio track and no audio file was given")
        pcm = read_audio_16k(audio if audio is not None else video)
        if audio is None:
            # AAC pads its last packet: a track a little longer than the picture is codec
            # padding, not speech, so it is cut to the video's length.
            pcm = pcm[:max(int(round(info.duration * SAMPLE_RATE)), 1)]
        self.validate(info, pcm)
        cfg = self.config
        lm, found = self.detect_frames(iter_frames(video, info.width, info.height))
        if len(lm) == 0:
            raise VideoRejected(f"{video}: no frames could be decoded")
        frac = float(np.mean(found))
        if frac < cfg.min_face_fraction:
            raise VideoRejected(f"{video}: a face was found in {frac * 100:.1f}% of frames "
                                f"(need {cfg.min_face_fraction * 100:.0f}%)")
        lifted = self.lift(lm, info.fps, len(pcm) / SAMPLE_RATE)
        if lifted.stats["stable_residual_p95"] > cfg.max_stable_residual:
            raise VideoRejected(
                f"{video}: head not stable/frontal enough (stable-landmark residual "
                f"{lifted.stats['stable_residual_p95']:.3f} mouth widths > {cfg.max_stable_residual})")
        lifted.stats.update(face_fraction=round(frac, 4), width=info.width, height=info.height)
        return pcm, lifted


# ---------------------------------------------------------------------- a folder of videos
@dataclass
class VideoBuildSummary:
    """What :func:`build_video_set` did."""

    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    rejected: list[tuple[str, str]] = field(default_factory=list)

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        out = [f"{len(self.written)} clip(s) written, {len(self.skipped)} already done, "
               f"{len(self.rejected)} rejected"]
        out += [f"  rejected {name}: {why}" for name, why in self.rejected]
        return out


def find_videos(folder: str | os.PathLike) -> list[Path]:
    """Video files directly inside ``folder`` (by extension, hidden files skipped), sorted."""
    d = Path(folder)
    if not d.is_dir():
        raise AnyTalkError(f"{d}: video folder not found")
    return sorted(p for p in d.iterdir() if p.is_file() and not p.name.startswith(".")
                  and p.suffix.lower() in VIDEO_EXTENSIONS)


def clip_id_for(path: Path) -> str:
    """A safe clip id from a video's file stem."""
    import re

    cid = re.sub(r"[^A-Za-z0-9._+-]", "_", path.stem).lstrip("._+-") or "clip"
    return cid[:150]


def build_video_set(out_dir: str | os.PathLike, videos: Sequence[str | os.PathLike], rig,
                    detector=None, config: IngestConfig | None = None, seed: int = 0,
                    audio_for: dict[str, str] | None = None, val_every: int = 0,
                    progress: bool = False, teacher: VideoTeacher | None = None
                    ) -> VideoBuildSummary:
    """Ingest videos into a teacher set at ``out_dir`` (resumable; rejects reported per video).

    ``audio_for`` maps a video path to its separate audio file; a ``<stem>.wav`` next to
    the video is used when present, else the video's own track. ``val_every`` > 0 puts
    every n-th clip in the 'val' split. ``teacher`` reuses a prepared :class:`VideoTeacher`.
    """
    from anytalk_rt.train_distill.teacher.store_writer import TeacherSetWriter

    teacher = teacher or VideoTeacher(rig, detector, config)
    writer = TeacherSetWriter(out_dir, rig.rig_id, rig.names, fps=teacher.config.fps_out,
                              seed=seed, source="video")
    summary = VideoBuildSummary()
    done = writer.done_ids()
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=len(videos), desc="videos", unit="video", file=sys.stderr)
    for k, v in enumerate(videos):
        v = Path(v)
        cid = clip_id_for(v)
        try:
            if cid in done:
                summary.skipped.append(cid)
                continue
            audio = (audio_for or {}).get(str(v))
            if audio is None and v.with_suffix(".wav").is_file():
                audio = v.with_suffix(".wav")
            pcm, lifted = teacher.ingest(v, audio)
            split = "val" if val_every and (k % val_every == val_every - 1) else "train"
            writer.write_clip(cid, pcm, lifted.feat, lifted.weights, lifted.weights_resolved, [],
                              {"source": "video", "engine": "video", "speaker": v.stem,
                               "split": split, "video": v.name,
                               "provenance": {"video": str(v), "audio": str(audio or v),
                                              **lifted.stats}})
            summary.written.append(cid)
            done.add(cid)
        except AnyTalkError as exc:
            summary.rejected.append((v.name, str(exc)))
        finally:
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return summary
