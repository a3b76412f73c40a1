"""Reading a talking-head video with ffmpeg/ffprobe: its format, its frames (raw RGB), its audio at 16 kHz."""
from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.timebase import SAMPLE_RATE

VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".mkv", ".avi", ".webm")


class VideoRejected(AnyTalkError):
    """One video cannot become a teacher clip; the message says why."""


@dataclass
class VideoInfo:
    """What ffprobe says about a video file."""

    path: str
    width: int
    height: int
    fps: float
    n_frames: int
    has_audio: bool

    @property
    def duration(self) -> float:
        """Video length in seconds: frames / fps."""
        return self.n_frames / self.fps


def _ffprobe() -> str:
    import shutil

    from anytalk_rt.errors import MissingDependency

    exe = shutil.which("ffprobe")
    if not exe:
        raise MissingDependency("video input needs ffprobe/ffmpeg: apt-get install ffmpeg")
    return exe


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Size, frame rate, frame count and audio presence of a video (:class:`VideoRejected` if unreadable)."""
    p = Path(path)
    if not p.is_file():
        raise VideoRejected(f"{p}: video file not found")
    cmd = [_ffprobe(), "-v", "error", "-count_packets", "-show_entries",
           "stream=codec_type,width,height,avg_frame_rate,r_frame_rate,nb_read_packets",
           "-of", "json", str(p)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    try:
        streams = json.loads(res.stdout or "{}").get("streams", [])
    except ValueError:
        streams = []
    video = [s for s in streams if s.get("codec_type") == "video"]
    if res.returncode != 0 or not video:
        why = (res.stderr.strip().splitlines() or ["no video stream"])[-1]
        raise VideoRejected(f"{p}: unreadable video ({why})")
    v = video[0]

    def rate(s: str) -> float:
        num, _, den = (s or "0/1").partition("/")
        try:
            return float(num) / float(den or 1)
        except (ValueError, ZeroDivisionError):
            return 0.0

    fps = rate(v.get("avg_frame_rate")) or rate(v.get("r_frame_rate"))
    try:
        n = int(v.get("nb_read_packets", 0))
        w, h = int(v["width"]), int(v["height"])
    except (KeyError, ValueError, TypeError):
        raise VideoRejected(f"{p}: unreadable video (no frame size)") from None
    if not fps > 0 or n <= 0:
        raise VideoRejected(f"{p}: video has no frames or no frame rate")
    return VideoInfo(str(p), w, h, fps, n, any(s.get("codec_type") == "audio" for s in streams))


def iter_frames(path: str | os.PathLike, width: int, height: int) -> Iterator[np.ndarray]:
    """Decode a video to (H, W, 3) uint8 RGB frames through an ffmpeg pipe."""
    from anytalk_rt.train_distill.teacher.video.media_write import ffmpeg_binary

    cmd = [ffmpeg_binary(), "-v", "error", "-i", str(path), "-map", "0:v:0", "-f", "rawvideo",
           "-pix_fmt", "rgb24", "-vsync", "passthrough", "-"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    size = width * height * 3
    try:
        while True:
            buf = proc.stdout.read(size)
            if len(buf) < size:
                break
            yield np.frombuffer(buf, np.uint8).reshape(height, width, 3)
    finally:
        proc.stdout.close()
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def read_audio_16k(path: str | os.PathLike) -> np.ndarray:
    """The audio of a video (or any audio file ffmpeg reads) as 16 kHz mono float32."""
    from anytalk_rt.train_distill.teacher.video.media_write import ffmpeg_binary

    cmd = [ffmpeg_binary(), "-v", "error", "-i", str(path), "-map", "0:a:0", "-ac", "1",
           "-ar", str(SAMPLE_RATE), "-f", "f32le", "-"]
    res = subprocess.run(cmd, capture_output=True)
    if res.returncode != 0:
        why = (res.stderr.decode("utf-8", "replace").strip().splitlines() or ["no audio"])[-1]
        raise VideoRejected(f"{path}: cannot read audio ({why})")
    x = np.frombuffer(res.stdout, np.float32).copy()
    if x.size == 0:
        raise VideoRejected(f"{path}: audio stream is empty")
    return np.clip(x, -1.0, 1.0)
