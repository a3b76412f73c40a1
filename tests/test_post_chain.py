"""One post-processing chain for ``live`` and ``wav2csv`` (issue 26.5): a recorded take of a
file matches the file's conversion, ``--raw`` is the model's output in both, and offline
conversion blinks only when asked to."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.arkit import LLF_SHAPE_ORDER

EXAMPLE = Path(__file__).resolve().parents[1] / "anytalk_rt" / "data" / "example.wav"
MOUTH = [i for i, n in enumerate(LLF_SHAPE_ORDER) if n.startswith(("jaw", "mouth"))]
BLINK = [LLF_SHAPE_ORDER.index("eyeBlinkLeft"), LLF_SHAPE_ORDER.index("eyeBlinkRight")]


def _cli(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "anytalk_rt", *map(str, args)],
                          check=False, capture_output=True, text=True, timeout=timeout)


def _curves(path: Path) -> np.ndarray:
    """The 52 weights of a Live Link Face CSV, (frames, 52) in LLF order."""
    rows = [line.split(",") for line in path.read_text().splitlines()[1:]]
    return np.array([[float(v) for v in r[2:54]] for r in rows])


def _wav2csv(wav: Path, out: Path, *opts) -> np.ndarray:
    r = _cli("wav2csv", wav, "-o", out, "--no-progress", "-q", *opts)
    assert r.returncode == 0, r.stderr
    return _curves(out)


def _take(wav: Path, out: Path, port: int, *opts) -> np.ndarray:
    """``live --input-wav`` as fast as it runs, recorded with ``--record``."""
    r = _cli("live", "--input-wav", wav, "--speed", "0", "--record", out, "--status", "never",
             "--osc", f"127.0.0.1:{port}", *opts)
    assert r.returncode == 0, r.stderr
    return _curves(out)


def test_a_live_take_of_a_file_matches_its_conversion(tmp_path, speech_wav, udp_receiver):
    offline = _wav2csv(speech_wav, tmp_path / "file.csv")
    take = _take(speech_wav, tmp_path / "take.csv", udp_receiver.port)
    assert offline.shape == take.shape
    # Live's default plan shows held frames (up to one 10 ms model frame old) and, for this
    # 22.05 kHz file, resamples with a narrower passband (low-delay, 6 kHz instead of 7.2):
    # the same chain on nearly the same frames; the narrower band costs the lip-rounding
    # peaks up to ~5 %, jawOpen's peak stays within 1 %.
    moving = [i for i in MOUTH if max(offline[:, i].max(), take[:, i].max()) > 0.02]
    assert LLF_SHAPE_ORDER.index("jawOpen") in moving and len(moving) >= 6
    for i in moving:
        a, b = offline[:, i], take[:, i]
        assert np.corrcoef(a, b)[0, 1] >= 0.99, LLF_SHAPE_ORDER[i]
        assert abs(a.max() - b.max()) <= 0.06 * max(a.max(), b.max()) + 0.002, LLF_SHAPE_ORDER[i]
    jaw = LLF_SHAPE_ORDER.index("jawOpen")
    assert abs(offline[:, jaw].max() - take[:, jaw].max()) <= 0.01 * offline[:, jaw].max()
    # With live's frames taken as wav2csv takes them, the chain gives the same numbers,
    # blinks included (CSV rounding apart).
    same = _take(speech_wav, tmp_path / "take_linear.csv", udp_receiver.port,
                 "--frame-sampling", "linear", "--resampler", "standard")
    blinking = _wav2csv(speech_wav, tmp_path / "blinks.csv", "--blinks")
    assert np.abs(same - blinking).max() <= 2e-6
    # ... and the chain did change the model's output (smoothing, gate).
    raw = _wav2csv(speech_wav, tmp_path / "raw.csv", "--raw")
    assert np.abs(raw[:, MOUTH] - offline[:, MOUTH]).max() > 0.01


def test_raw_is_the_model_output_in_both_paths(tmp_path, speech_wav, udp_receiver):
    from anytalk_rt.runtime.audio_io import read_audio, to_mono
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.models import builtin_model_path

    raw = _wav2csv(speech_wav, tmp_path / "raw.csv", "--raw")
    audio, sr = read_audio(speech_wav)
    engine = StreamingEngine(builtin_model_path("default"))
    _, weights, _ = engine.convert(to_mono(audio), sr, 60)
    order = [list(engine.card.shape_names).index(n) for n in LLF_SHAPE_ORDER]
    assert np.abs(raw - weights[:, order]).max() <= 5e-7  # the CSV's 6 decimals
    take = _take(speech_wav, tmp_path / "take.csv", udp_receiver.port, "--raw",
                 "--frame-sampling", "linear", "--resampler", "standard")
    assert np.abs(take - raw).max() <= 2e-6


def test_blinks_are_off_offline_unless_asked_for(tmp_path):
    import soundfile as sf

    wav = tmp_path / "seven.wav"
    rng = np.random.default_rng(0)
    t = np.arange(7 * 16000) / 16000
    x = 0.2 * np.sin(2 * np.pi * 180 * t) * (np.sin(2 * np.pi * 3 * t) > 0) + 1e-3 * rng.standard_normal(len(t))
    sf.write(wav, x.astype(np.float32), 16000, subtype="PCM_16")
    plain = _wav2csv(wav, tmp_path / "a.csv")
    blinks = _wav2csv(wav, tmp_path / "b.csv", "--blinks")
    assert plain[:, BLINK].max() < 0.2  # the model's own eyes only
    assert blinks[:, BLINK].max() > 0.9  # blinks in 7 s at 2-6 s intervals (nearly) close the eyes
    assert np.array_equal(plain[:, MOUTH], blinks[:, MOUTH])


def test_a_file_that_never_opens_the_gate_says_so(tmp_path):
    import soundfile as sf

    wav = tmp_path / "quiet.wav"
    sf.write(wav, (1e-3 * np.random.default_rng(1).standard_normal(16000)).astype(np.float32), 16000)
    r = _cli("wav2csv", wav, "-o", tmp_path / "q.csv", "--no-progress", "-q")
    assert r.returncode == 0
    assert "silence gate never opened" in r.stderr and "--gate-open-db" in r.stderr
    r = _cli("wav2csv", wav, "-o", tmp_path / "q.csv", "--no-progress", "-q", "--no-gate")
    assert r.returncode == 0 and r.stderr == ""


@pytest.mark.parametrize("cmd", ["wav2csv", "live"])
def test_raw_refuses_stages_it_turns_off_and_help_says_the_chain_is_shared(tmp_path, cmd):
    extra = ("-o", tmp_path / "x.csv") if cmd == "wav2csv" else ("--duration", "1")
    src = (EXAMPLE,) if cmd == "wav2csv" else ("--input-wav", EXAMPLE)
    for bad in (("--gain", "jaw=2"), ("--blinks",)):
        r = _cli(cmd, *src, *extra, "--raw", *bad)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert lines[-1].startswith("error: --raw") and bad[0] in lines[-1], r.stderr
        assert "Traceback" not in r.stderr and not (tmp_path / "x.csv").exists()
    text = " ".join(_cli(cmd, "--help").stdout.split())
    assert "--raw" in text and "--blinks" in text
    assert "same post-processing chain" in text
