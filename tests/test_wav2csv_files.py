"""``anytalk-rt wav2csv`` and everyday files (issue 25): outputs that are inputs, memory flat
in the audio's length, folder batches, format from the extension, umask, float range."""
from __future__ import annotations

import hashlib
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.runtime

MODEL = Path(__file__).resolve().parents[1] / "anytalk_rt" / "models" / "default.onnx"


def _cli(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "anytalk_rt", "wav2csv", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, check=False)


def _tone(path: Path, seconds: float, sr: int = 16000, subtype: str = "PCM_16", scale: float = 1.0) -> Path:
    """A speech-like test signal (a modulated 180 Hz tone plus a little noise)."""
    import soundfile as sf

    t = np.arange(int(seconds * sr)) / sr
    rng = np.random.default_rng(0)
    x = 0.3 * np.sin(2 * np.pi * 180 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 2.5 * t))
    x = (x + 0.05 * rng.standard_normal(len(t))) * scale
    sf.write(str(path), x.astype(np.float32), sr, subtype=subtype)
    return path


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# ------------------------------------------------------------------ 25.2 output == input

def test_output_that_is_an_input_is_refused(tmp_path):
    wav = _tone(tmp_path / "x.wav", 0.5)
    before = _md5(wav)
    (tmp_path / "link.wav").symlink_to(wav)
    os.link(wav, tmp_path / "hard.csv")
    cases = [
        ("x.wav", "-o", "x.wav"),                    # the same path
        ("x.wav", "-o", str(wav.resolve())),         # the same file by another spelling
        ("x.wav", "-o", "link.wav"),                 # a symlink to the input
        ("link.wav", "-o", "x.wav"),                 # the input through a symlink
        ("x.wav", "-o", "hard.csv"),                 # a hard link to the input
    ]
    for args in cases:
        before_list = _listing(tmp_path)
        r = subprocess.run([sys.executable, "-m", "anytalk_rt", "wav2csv", *args, "--model", str(MODEL)],
                           capture_output=True, text=True, cwd=tmp_path, timeout=120, check=False)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and "input" in lines[0], (args, r.stderr)
        assert _md5(wav) == before and _listing(tmp_path) == before_list, args


def test_batch_output_that_is_an_input_is_refused(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    a = _tone(src / "a.wav", 0.5)
    _tone(src / "b.wav", 0.5)
    out = tmp_path / "out"
    out.mkdir()
    os.link(a, out / "a.csv")  # out/a.csv is the input a.wav under another name
    before = _md5(a)
    r = _cli(src, "-o", out, "--model", MODEL, "--no-progress")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "a.csv" in r.stderr and "input" in r.stderr
    assert _md5(a) == before and _listing(out) == ["a.csv"]  # nothing converted, nothing left


# ------------------------------------------------------------------ 25.3 flat memory

def _peak_rss_kb(wav: Path, out: Path) -> int:
    """Peak RSS of a converting process: VmHWM (its own address space; ru_maxrss would also
    count the RSS of this process at the fork, which Linux carries across exec)."""
    code = ("import resource, sys\n"
            "from anytalk_rt.cli import main\n"
            f"rc = main(['wav2csv', {str(wav)!r}, '-o', {str(out)!r}, '--model', {str(MODEL)!r}, "
            "'--no-progress', '--quiet'])\n"
            "try:\n"
            "    hwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM:')][0].split()[1]\n"
            "except OSError:\n"
            "    hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "print('RSS', hwm)\n"
            "sys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    return int(r.stdout.split("RSS")[-1])


def test_memory_is_flat_in_the_audio_length(tmp_path):
    short = _peak_rss_kb(_tone(tmp_path / "one_min.wav", 60), tmp_path / "one_min.csv")
    long = _peak_rss_kb(_tone(tmp_path / "ten_min.wav", 600), tmp_path / "ten_min.csv")
    # Holding the whole file (decode, model frames, CSV text) grows by ~150 MB here.
    assert long - short < 25_000, (short, long)
    rows = (tmp_path / "ten_min.csv").read_text().count("\n")
    assert rows == 1 + 600 * 60


def test_streamed_output_equals_the_offline_conversion(tmp_path):
    """Block boundaries (decode blocks, model calls, resampling) leave no trace in the CSV;
    ``--raw`` is the engine's own output, untouched by the post-processing chain."""
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.audio_io import read_audio, to_mono
    from anytalk_rt.runtime.writers import format_plain

    wav = _tone(tmp_path / "t.wav", 9.3, sr=44100)  # > 2 decode blocks, a non-16 kHz rate
    out = tmp_path / "t.csv"
    assert _cli(wav, "-o", out, "--model", MODEL, "--format", "plain", "--fps", "30",
                "--raw").returncode == 0
    audio, sr = read_audio(wav)
    engine = StreamingEngine(MODEL)
    times, weights, _ = engine.convert(to_mono(audio), sr, 30)
    assert out.read_text() == format_plain(times, weights, engine.card.shape_names)


# ------------------------------------------------------------------ 25.9 everyday batches

def test_folder_batch_reports_skipped_entries_and_recursive(tmp_path):
    src = tmp_path / "in"
    (src / "sub").mkdir(parents=True)
    _tone(src / "a.wav", 0.5)
    _tone(src / "sub" / "b.wav", 0.5)
    (src / "notes.txt").write_text("x")
    (src / ".hidden.wav").write_bytes(b"")
    r = _cli(src, "-o", tmp_path / "o1", "--model", MODEL, "--no-progress")
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1 and "1 subfolder" in warn[0] and "--recursive" in warn[0] and "notes.txt" in warn[0]
    assert _listing(tmp_path / "o1") == ["a.csv"]
    r = _cli(src, "-o", tmp_path / "o2", "--model", MODEL, "--no-progress", "--recursive")
    assert r.returncode == 0, r.stderr
    assert _listing(tmp_path / "o2") == ["a.csv", "sub", "sub/b.csv"]
    assert "converted 2 of 2" in r.stderr
    only_sub = tmp_path / "only_sub"
    (only_sub / "deep").mkdir(parents=True)
    _tone(only_sub / "deep" / "c.wav", 0.5)
    r = _cli(only_sub, "-o", tmp_path / "o3", "--model", MODEL)
    assert r.returncode == 2 and "--recursive" in r.stderr, r.stderr


def test_output_format_from_the_extension(tmp_path):
    wav = _tone(tmp_path / "x.wav", 0.5)
    r = _cli(wav, "-o", tmp_path / "h.json", "--model", MODEL)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "h.json").read_text())["n_frames"] == 30
    r = _cli(wav, "-o", tmp_path / "h.txt", "--model", MODEL)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert ".txt" in r.stderr and "--format" in r.stderr
    assert not (tmp_path / "h.txt").exists()
    r = _cli(wav, "-o", tmp_path / "h.txt", "--model", MODEL, "--format", "plain")
    assert r.returncode == 0 and (tmp_path / "h.txt").read_text().startswith("time,")


def test_success_line_quiet_and_umask(tmp_path):
    wav = _tone(tmp_path / "x.wav", 1.0)
    old = os.umask(0o027)
    try:
        r = _cli(wav, "-o", tmp_path / "x.csv", "--model", MODEL)
    finally:
        os.umask(old)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"wrote {tmp_path / 'x.csv'} (60 frames at 60 fps, 1.00 s)"
    assert stat.S_IMODE((tmp_path / "x.csv").stat().st_mode) == 0o640
    r = _cli(wav, "-o", tmp_path / "y.csv", "--model", MODEL, "--quiet")
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r


def test_float_samples_beyond_one_are_scaled_with_a_warning(tmp_path):
    ref = _tone(tmp_path / "ref.wav", 1.0, subtype="FLOAT")
    big = _tone(tmp_path / "big.wav", 1.0, subtype="FLOAT", scale=1e6)  # integer PCM saved as float
    import soundfile as sf

    peak = float(np.abs(sf.read(str(ref), dtype="float32")[0]).max())
    r_ref = _cli(ref, "-o", tmp_path / "ref.csv", "--model", MODEL, "--format", "plain")
    r_big = _cli(big, "-o", tmp_path / "big.csv", "--model", MODEL, "--format", "plain")
    assert r_ref.returncode == 0 and r_ref.stderr == "", r_ref.stderr
    assert r_big.returncode == 0, r_big.stderr
    warn = r_big.stderr.strip().splitlines()
    assert len(warn) == 1 and warn[0].startswith("warning: ") and "scaled" in warn[0], r_big.stderr
    # Scaled to a peak of 1: the same curves as the clip at peak 1.
    a = np.loadtxt(tmp_path / "big.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(tmp_path / "ref.csv", delimiter=",", skiprows=1)
    _tone(tmp_path / "unit.wav", 1.0, subtype="FLOAT", scale=1.0 / peak)
    assert _cli(tmp_path / "unit.wav", "-o", tmp_path / "unit.csv", "--model", MODEL,
                "--format", "plain").returncode == 0
    c = np.loadtxt(tmp_path / "unit.csv", delimiter=",", skiprows=1)
    assert np.abs(a - c).max() < 2e-3, np.abs(a - c).max()
    assert a.shape == b.shape


def test_bench_files_reports_memory_growth():
    """``bench files`` (the hour-long check, here shortened) runs and reports the growth."""
    r = subprocess.run([sys.executable, "-m", "anytalk_rt", "bench", "files", "--minutes", "0.5",
                        "--short-minutes", "0.1", "--json"], capture_output=True, text=True,
                       timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["target_met"] and abs(doc["growth_mb"]) < 50 and doc["long"]["minutes"] == 0.5
    assert doc["short"]["peak_rss_mb"] > 10


def test_batch_output_named_like_a_file_is_refused(tmp_path):
    """``wav2csv FOLDER -o take.csv`` would make a folder called take.csv: refused in one line."""
    src = tmp_path / "in"
    src.mkdir()
    _tone(src / "a.wav", 0.5)
    for name in ("take.csv", "take.JSON"):
        r = _cli(src, "-o", tmp_path / name, "--model", MODEL, "--no-progress")
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "needs an output folder" in lines[0], r.stderr
        assert not (tmp_path / name).exists()
    r = _cli(src, "-o", tmp_path / "takes", "--model", MODEL, "--no-progress", "-q")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "takes" / "a.csv").is_file()
