"""``live --record`` on a disk that fills up: the recording stops with one warning and
whole rows only, the live stream goes on (issue 25.5)."""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52, LLF_CSV_COLUMNS
from anytalk_rt.runtime.sinks.base import Frame
from anytalk_rt.runtime.sinks.csv import CsvRecorder
from fixtures_live import write_test_wav


def _frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [Frame(i, i / 60.0, rng.uniform(0, 1, 52).astype(np.float32)) for i in range(n)]


def _whole_rows(text: str) -> list[list[str]]:
    """The data rows; every line must be complete (ends in a newline, 63 fields)."""
    assert text.endswith("\n")
    lines = text.splitlines()
    assert lines[0] == ",".join(LLF_CSV_COLUMNS)
    rows = [ln.split(",") for ln in lines[1:]]
    assert all(len(r) == len(LLF_CSV_COLUMNS) for r in rows)
    return rows


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs Linux /dev/full")
def test_a_full_disk_stops_the_recording_once_and_keeps_whole_rows(tmp_path):
    frames = _frames(300)
    ref = CsvRecorder(str(tmp_path / "ref.csv"), fps=60)
    ref.bind(ARKIT_52)
    for f in frames:
        ref.send(f)
    ref.close()
    full_text = (tmp_path / "ref.csv").read_text()

    warnings: list[str] = []
    out = tmp_path / "rec.csv"
    rec = CsvRecorder(str(out), fps=60, warn=warnings.append)
    rec.bind(ARKIT_52)
    for f in frames[:50]:
        rec.send(f)
    # From here on every write meets a full disk (ENOSPC): /dev/full behind the same fd.
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, rec._fd)
    os.close(full)
    for f in frames[50:]:
        rec.send(f)  # never raises
    rec.close()
    assert len(warnings) == 1, warnings
    assert "No space left on device" in warnings[0] and "recording stopped" in warnings[0]
    text = out.read_text()
    rows = _whole_rows(text)
    assert 0 < len(rows) < 50 and rec.frames == len(rows)
    assert full_text.startswith(text)  # the first rows, unchanged
    assert rec.stats()["stopped"] == "No space left on device"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv", "ref.csv"]  # no temp file


def test_cli_live_keeps_streaming_when_the_recording_cannot_grow(exported_model, tmp_path,
                                                                  udp_receiver):
    """A real run with the file size capped (RLIMIT_FSIZE: writes past it fail with EFBIG,
    the last one part-way through a row): one warning, whole rows, every frame sent."""
    wav = write_test_wav(tmp_path / "s.wav", 2.0, sr=16000)
    rec = tmp_path / "rec.csv"
    limit = 20000

    def cap_file_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    p = subprocess.run(
        [sys.executable, "-m", "anytalk_rt", "live", "--input-wav", str(wav), "--speed", "0",
         "--model", str(exported_model), "--osc", f"127.0.0.1:{udp_receiver.port}",
         "--record", str(rec), "--no-blinks", "--json"],
        capture_output=True, text=True, timeout=120, preexec_fn=cap_file_size)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 120 and summary["finished"] == "end of input"
    assert udp_receiver.wait_for(120) and len(udp_receiver.packets) == 120  # one bundle per frame
    warns = [ln for ln in p.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warns) == 1 and "recording stopped" in warns[0], p.stderr
    assert "Traceback" not in p.stderr
    rows = _whole_rows(rec.read_text())
    assert rec.stat().st_size <= limit and 0 < len(rows) < 120
    (stats,) = [s for s in summary["sinks"] if s["sink"].startswith("record")]
    assert stats["frames"] == len(rows) and "stopped" in stats


def test_a_recording_honours_the_umask(tmp_path):
    """--record files get the mode ``open()`` would give them (0666 less the umask), as
    wav2csv and render files do, not mkstemp's private 0600 (issue 25.9)."""
    old = os.umask(0o027)
    try:
        out = tmp_path / "take.csv"
        rec = CsvRecorder(str(out), fps=60)
        rec.bind(ARKIT_52)
        for f in _frames(3):
            rec.send(f)
        rec.close()
    finally:
        os.umask(old)
    assert (out.stat().st_mode & 0o777) == 0o640
