"""Input level normaliser (runtime/level_norm.py): chunk invariance, bounds, silence, CLI."""
from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from anytalk_rt.runtime import level_norm as LN
from anytalk_rt.runtime.level_norm import LevelNormaliser, normalise

EXAMPLE = Path(__file__).resolve().parents[1] / "anytalk_rt" / "data" / "example.wav"


def _speech() -> tuple[np.ndarray, int]:
    x, sr = sf.read(str(EXAMPLE), dtype="float32")
    return x, sr


def _rms_db(x: np.ndarray) -> float:
    return 10 * np.log10(np.mean(np.asarray(x, np.float64) ** 2) + 1e-20)


@pytest.mark.parametrize("sr", [16000, 22050, 48000])
def test_chunk_invariant(sr: int) -> None:
    x, _ = _speech()
    x = x * np.float32(10 ** (-24 / 20))
    whole = normalise(x, sr)
    rng = np.random.default_rng(1)
    for hi in (2, 161, 1000):
        n, parts, i = LevelNormaliser(sr), [], 0
        while i < len(x):
            k = int(rng.integers(0, hi))
            parts.append(n.process(x[i:i + k]))
            i += k
        assert np.array_equal(np.concatenate(parts), whole)


def test_quiet_speech_is_boosted_within_bounds() -> None:
    x, sr = _speech()
    quiet = x * np.float32(10 ** (-24 / 20))  # speech around -42 dBFS
    n = LevelNormaliser(sr)
    y = n.process(quiet)
    assert 0.0 < n.gain_db <= LN.MAX_GAIN_DB
    ratio = np.abs(y[20000:30000]).max() / np.abs(quiet[20000:30000]).max()  # speech, after warm-up
    assert 1.0 < ratio <= 10 ** (LN.MAX_GAIN_DB / 20) + 1e-3
    assert _rms_db(y) > _rms_db(quiet) + 15  # most of the 24 dB back
    assert np.abs(y).max() <= 1.0


def test_never_attenuates_loud_speech_and_never_clips() -> None:
    x, sr = _speech()
    loud = x * np.float32(0.99 / np.abs(x).max())  # peaks at full scale
    y = normalise(loud, sr)
    assert np.abs(y).max() <= 1.0
    assert np.all(np.abs(y) >= np.abs(loud))  # boost-only: never below the input
    bounded = LevelNormaliser(sr, max_gain_db=6.0)
    z = bounded.process(x * np.float32(1e-3))
    assert np.abs(z).max() <= np.abs(x * np.float32(1e-3)).max() * 10 ** (6 / 20) * (1 + 1e-6)


def test_silence_and_steady_noise_untouched() -> None:
    sr = 16000
    zeros = np.zeros(sr * 3, np.float32)
    assert np.array_equal(normalise(zeros, sr), zeros)
    fan = (np.random.default_rng(0).standard_normal(sr * 5) * 10 ** (-50 / 20)).astype(np.float32)
    assert np.array_equal(normalise(fan, sr), fan)  # no speech-like hop: gain stays 0 dB


def _wav2csv(wav: Path, out: Path, *flags: str) -> str:
    cmd = [sys.executable, "-m", "anytalk_rt", "wav2csv", str(wav), "-o", str(out), "--no-progress", *flags]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    return hashlib.md5(out.read_bytes()).hexdigest()


def test_wav2csv_flag(tmp_path: Path) -> None:
    """--no-level-norm is the chain without the stage; --level-norm changes quiet input only
    through the model (the gate still reads the raw level: very quiet input stays still)."""
    x, sr = _speech()
    quiet = tmp_path / "quiet.wav"
    sf.write(str(quiet), x * np.float32(10 ** (-24 / 20)), sr, subtype="FLOAT")
    off = _wav2csv(quiet, tmp_path / "off.csv", "--no-level-norm")
    on = _wav2csv(quiet, tmp_path / "on.csv", "--level-norm")
    assert on != off
    from anytalk_rt.runtime.post_options import LEVEL_NORM

    assert _wav2csv(quiet, tmp_path / "d.csv") == (on if LEVEL_NORM else off)
    faint = tmp_path / "faint.wav"  # speech around -75 dBFS: below the gate, boosted or not
    sf.write(str(faint), x * np.float32(10 ** (-56 / 20)), sr, subtype="FLOAT")
    _wav2csv(faint, tmp_path / "fa.csv", "--level-norm")
    rows = [line.split(",")[2:] for line in (tmp_path / "fa.csv").read_text().splitlines()[1:]]
    assert rows and np.allclose(np.asarray(rows, float), 0.0)
