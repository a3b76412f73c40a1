"""``anytalk-rt render`` output files (issue 25.4, 25.9): atomic, read back with ffprobe,
one-line errors for folders that cannot be written, the umask's permissions."""
from __future__ import annotations

import os
import re
import resource
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.train_distill.teacher.video.media_write import probe_video_frames, write_mp4

pytestmark = pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg")


def _render(*args, preexec_fn=None, umask=None) -> subprocess.CompletedProcess:
    def setup():
        if umask is not None:
            os.umask(umask)
        if preexec_fn is not None:
            preexec_fn()

    return subprocess.run([sys.executable, "-m", "anytalk_rt", "render", "--rig", "builtin", "--size", "64",
                           "--no-progress", *map(str, args)], capture_output=True, text=True,
                          timeout=300, check=False, preexec_fn=setup)


@pytest.fixture(scope="module")
def anim(tmp_path_factory) -> Path:
    """A 1 s plain-CSV animation (30 fps) of the 52 ARKit shapes."""
    from anytalk_rt.arkit import ARKIT_52
    from anytalk_rt.runtime.writers import write_curves

    path = tmp_path_factory.mktemp("anim") / "a.csv"
    t = np.arange(30) / 30.0
    w = np.zeros((30, 52))
    w[:, list(ARKIT_52).index("jawOpen")] = 0.5 + 0.5 * np.sin(2 * np.pi * t)
    write_curves(path, "plain", t, w, list(ARKIT_52), 30.0)
    return path


def _unwritable_folder(tmp_path: Path) -> Path:
    """A folder this process cannot create files in (root ignores permission bits: /sys)."""
    if os.geteuid() != 0:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o555)
        return d
    try:
        fd, name = tempfile.mkstemp(dir="/sys")
    except OSError:
        return Path("/sys")
    os.close(fd)
    os.unlink(name)
    pytest.skip("no folder here refuses new files to root")


@pytest.mark.parametrize("kind", ["mp4", "png"])
def test_unwritable_folder_is_one_line_exit_2(tmp_path, anim, kind):
    folder = _unwritable_folder(tmp_path)
    before = sorted(os.listdir(folder))
    extra = ["--png", "--set", "jawOpen=0.5"] if kind == "png" else ["--csv", anim]
    r = _render(*extra, "-o", folder / f"p.{kind}")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "cannot be written" in lines[0], r.stderr
    assert sorted(os.listdir(folder)) == before


def test_full_disk_is_one_line_exit_2_and_leaves_nothing(tmp_path, anim):
    out = tmp_path / "out"
    out.mkdir()

    def small_disk():  # files may not grow past 2 KB: a disk that is full
        resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))

    r = _render("--csv", anim, "-o", out / "p.mp4", preexec_fn=small_disk)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "p.mp4" in r.stderr, r.stderr
    assert os.listdir(out) == []


def test_outputs_honour_the_umask_and_say_what_was_written(tmp_path, anim):
    r = _render("--csv", anim, "-o", tmp_path / "v.mp4", umask=0o022)
    assert r.returncode == 0, r.stderr
    m = re.fullmatch(rf"wrote {re.escape(str(tmp_path / 'v.mp4'))} \((\d+) frames, [\d.]+ s at 25 fps\)",
                     r.stdout.strip())
    assert m, r.stdout
    assert stat.S_IMODE((tmp_path / "v.mp4").stat().st_mode) == 0o644
    assert probe_video_frames(tmp_path / "v.mp4") == int(m.group(1))
    r = _render("--png", "-o", tmp_path / "s.png", "--quiet", umask=0o027)
    assert r.returncode == 0 and r.stdout == "", r
    assert stat.S_IMODE((tmp_path / "s.png").stat().st_mode) == 0o640
    assert sorted(os.listdir(tmp_path)) == ["s.png", "v.mp4"]


def test_probe_reads_back_frames_and_refuses_what_is_not_a_video(tmp_path):
    frames = [np.full((32, 32, 3), 20 * i, np.uint8) for i in range(10)]
    good = tmp_path / "v.mp4"
    assert write_mp4(good, frames, 25, (32, 32)) == 10
    assert probe_video_frames(good) == 10
    data = good.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 3])
    try:
        assert probe_video_frames(cut) != 10
    except AnyTalkError as exc:
        assert "cut.mp4" in str(exc) and "read back" in str(exc)
    text = tmp_path / "t.mp4"
    text.write_text("not a video")
    with pytest.raises(AnyTalkError, match="cannot be read back"):
        probe_video_frames(text)
