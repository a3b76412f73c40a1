"""Write rendered images to files: H.264 MP4 through ffmpeg, PNG stills, contact sheets.

Every file is written to a temp file in the target folder (:func:`anytalk_rt.atomic.atomic_target`:
the umask's permissions, removed on any failure) and moved into place only once complete;
a video is first read back with ffprobe (a readable video stream with the frame count
that was encoded). A folder that cannot be written (read-only, full disk, missing) is
one :class:`AnyTalkError` line, never a traceback, and leaves nothing behind.
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from anytalk_rt.atomic import atomic_target
from anytalk_rt.errors import AnyTalkError

#: Seconds ffprobe may take to count a video's packets.
PROBE_TIMEOUT_S = 120


def ffmpeg_binary() -> str:
    """Path of the ``ffmpeg`` executable, or :class:`MissingDependency` saying how to get it."""
    from anytalk_rt.errors import MissingDependency

    exe = shutil.which("ffmpeg")
    if not exe:
        raise MissingDependency("video needs the ffmpeg program: apt-get install ffmpeg "
                                "(or brew install ffmpeg), then re-run")
    return exe


@contextmanager
def _output_file(path: Path) -> Iterator[Path]:
    """A temp path next to ``path`` that replaces it on a clean exit; OSErrors (read-only
    folder, full disk) become one :class:`AnyTalkError` line and nothing is left."""
    if not path.parent.is_dir():
        raise AnyTalkError(f"{path}: output folder '{path.parent}' does not exist; create it first")
    if path.is_dir():
        raise AnyTalkError(f"{path}: is a folder; give a file name")
    try:
        with atomic_target(path) as tmp:
            yield tmp
    except OSError as exc:
        raise AnyTalkError(f"{path}: cannot be written ({exc.strerror or exc}); check that the folder "
                           "is writable and the disk has space") from None


def probe_video_frames(path: str | os.PathLike) -> int | None:
    """Frames of the first video stream of ``path`` by ffprobe (packets counted, nothing
    decoded); ``None`` when ffprobe is not installed. Raises :class:`AnyTalkError` when
    the file has no readable video stream."""
    exe = shutil.which("ffprobe")
    if not exe:
        return None
    cmd = [exe, "-v", "error", "-select_streams", "v:0", "-count_packets",
           "-show_entries", "stream=nb_read_packets", "-of", "csv=p=0", str(path)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=PROBE_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired:
        raise AnyTalkError(f"{path}: ffprobe did not finish reading the video back") from None
    value = res.stdout.strip().split(",")[0] if res.stdout.strip() else ""
    if res.returncode != 0 or not value.isdigit():
        why = (res.stderr.strip().splitlines() or ["no video stream"])[-1]
        raise AnyTalkError(f"{path}: the video cannot be read back ({why})")
    return int(value)


def _check_video(tmp: Path, path: Path, expected: int) -> None:
    """Raise unless ``tmp`` reads back as a video of ``expected`` frames."""
    got = probe_video_frames(tmp)
    if got is not None and got != expected:
        raise AnyTalkError(f"{path}: the encoded video has {got} frames, {expected} were written "
                           "(disk full or ffmpeg failure?); nothing was written")


def _encode(cmd: list[str], frames: Iterable[np.ndarray], w: int, h: int, path: Path,
            n_frames: int | None, progress: bool) -> int:
    """Pipe ``frames`` into the ffmpeg ``cmd``; the count written, or :class:`AnyTalkError`."""
    count = 0
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=n_frames, desc="render", unit="frame", file=sys.stderr)
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        try:
            for img in frames:
                img = np.ascontiguousarray(img, np.uint8)
                if img.shape != (h, w, 3):
                    raise AnyTalkError(f"frame {count} has shape {img.shape}, expected ({h},{w},3)")
                proc.stdin.write(img.tobytes())
                count += 1
                if bar is not None:
                    bar.update(1)
            proc.stdin.close()
        except BrokenPipeError:
            pass  # ffmpeg died; its message is read below
        err = proc.stderr.read().decode("utf-8", "replace").strip()
        rc = proc.wait()
        if rc != 0:
            last = (err.splitlines()[-1] if err else f"exit code {rc}" if rc > 0
                    else f"stopped by signal {-rc}: out of disk space or over a file size limit?")
            raise AnyTalkError(f"{path}: ffmpeg could not write the video ({last})")
        if count == 0:
            raise AnyTalkError(f"{path}: no frames to write")
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        raise
    finally:
        if bar is not None:
            bar.close()
    return count


def write_mp4(path, frames, fps: float, size: tuple[int, int], audio=None,
              n_frames: int | None = None, progress: bool = False, crf: int = 18) -> int:
    """Encode RGB frames to an H.264 MP4 (yuv420p) with ffmpeg, atomically; returns frames written.

    ``frames`` is an iterable of (H,W,3) uint8 images with ``size == (W, H)``; ``audio``
    is an audio file path muxed as AAC, or None. ``n_frames`` only sizes the progress
    bar. The file appears at ``path`` only when ffmpeg succeeded and ffprobe reads it
    back with that many frames (when ffprobe is installed).
    """
    path = Path(path)
    w, h = int(size[0]), int(size[1])
    if w % 2 or h % 2:
        raise AnyTalkError(f"H.264 needs even frame sizes, got {w}x{h}")
    cmd = [ffmpeg_binary(), "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-"]
    if audio is not None:
        cmd += ["-i", str(audio), "-map", "0:v:0", "-map", "1:a:0", "-c:a", "aac", "-b:a", "128k"]
    cmd += ["-c:v", "libx264", "-preset", "veryfast", "-crf", str(int(crf)), "-pix_fmt", "yuv420p",
            "-movflags", "+faststart", "-f", "mp4"]
    with _output_file(path) as tmp:
        count = _encode(cmd + [str(tmp)], frames, w, h, path, n_frames, progress)
        _check_video(tmp, path, count)
    return count


def contact_sheet(images: list[np.ndarray], columns: int = 0, labels: list[str] | None = None
                  ) -> np.ndarray:
    """Tile equally sized (H,W,3) uint8 images into one grid image (row-major).

    ``labels`` are drawn with OpenCV when it is installed (skipped otherwise).
    """
    if not images:
        raise AnyTalkError("contact sheet needs at least one image")
    h, w = images[0].shape[:2]
    cols = columns or int(math.ceil(math.sqrt(len(images))))
    rows = int(math.ceil(len(images) / cols))
    sheet = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        tile = np.ascontiguousarray(im)
        if labels:
            try:
                import cv2

                tile = tile.copy()
                cv2.putText(tile, labels[i][:24], (4, 14), cv2.FONT_HERSHEY_SIMPLEX,
                            max(0.3, w / 700), (255, 255, 255), 1, cv2.LINE_AA)
            except ImportError:  # labels are a convenience only
                pass
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    return sheet


def write_png(path, image: np.ndarray) -> None:
    """Write an (H,W,3) uint8 RGB image as PNG atomically."""
    path = Path(path)
    with _output_file(path) as tmp:
        tmp.write_bytes(png_bytes(image))


def png_bytes(image: np.ndarray) -> bytes:
    """An (H,W,3) uint8 RGB image encoded as PNG (zlib, no filter)."""
    import struct
    import zlib

    img = np.ascontiguousarray(image, np.uint8)
    h, w = img.shape[:2]
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
