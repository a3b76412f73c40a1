"""Curve writers (Live Link Face CSV, plain CSV, JSON) and the ``anytalk-rt wav2csv`` command."""
from __future__ import annotations

import csv
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52, LLF_CSV_COLUMNS, LLF_SHAPE_ORDER, pascal
from anytalk_rt.runtime.writers import (OutputError, curve_file, format_json, format_llf, format_plain,
                                        llf_timecode, write_curves)

# The header of a real iPhone Live Link Face export (DESIGN.md section 4), verbatim.
REAL_LLF_HEADER = (
    "Timecode,BlendshapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,"
    "EyeLookUpLeft,EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,"
    "EyeLookOutRight,EyeLookUpRight,EyeSquintRight,EyeWideRight,JawForward,JawRight,JawLeft,"
    "JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,MouthLeft,MouthSmileLeft,"
    "MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,"
    "MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,"
    "MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,"
    "MouthUpperUpLeft,MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,"
    "BrowOuterUpRight,CheekPuff,CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,"
    "TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,"
    "RightEyePitch,RightEyeRoll"
)
SPELLINGS = {"jawOpen": "JawOpen", "mouthSmileLeft": "mouthSmile_L", "mouthLeft": "mouth_left",
             "jawRight": "jawRight"}


def _curves(n=130, names=ARKIT_52, fps=60.0, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.uniform(-0.2, 1.2, (n, len(names)))  # out of range on purpose: must be clipped
    return np.arange(n) / fps, w, list(names)


# ----------------------------------------------------------------------------- writers

def test_llf_header_matches_real_export_exactly():
    assert ",".join(LLF_CSV_COLUMNS) == REAL_LLF_HEADER
    t, w, names = _curves()
    text = format_llf(t, w, names, 60)
    assert text.splitlines()[0] == REAL_LLF_HEADER


def test_llf_values_mapped_by_name_clipped_and_head_zero():
    # A rig-spelled model missing most shapes, in an odd order.
    names = ["mouthSmile_L", "JawOpen", "mouth_left", "jawRight", "custom_thing"]
    t, w, _ = _curves(n=50, names=names)
    rows = list(csv.DictReader(io.StringIO(format_llf(t, w, names, 30))))
    assert len(rows) == 50
    wc = np.clip(w, 0, 1)
    for i, r in enumerate(rows):
        assert r["BlendshapeCount"] == "61"
        assert float(r["JawOpen"]) == pytest.approx(wc[i, 1], abs=5e-7)
        assert float(r["MouthSmileLeft"]) == pytest.approx(wc[i, 0], abs=5e-7)
        assert float(r["MouthLeft"]) == pytest.approx(wc[i, 2], abs=5e-7)
        assert float(r["JawRight"]) == pytest.approx(wc[i, 3], abs=5e-7)
        assert float(r["JawLeft"]) == 0.0 and float(r["EyeBlinkLeft"]) == 0.0
        for c in ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "RightEyeRoll"):
            assert r[c] == "0.000000"
        vals = [float(r[pascal(n)]) for n in LLF_SHAPE_ORDER]
        assert all(0.0 <= v <= 1.0 for v in vals)
        assert all(len(r[c].split(".")[1]) == 6 for c in LLF_CSV_COLUMNS[2:])


def test_llf_full_arkit_model_round_trips_every_column():
    t, w, names = _curves()
    rows = list(csv.DictReader(io.StringIO(format_llf(t, w, names, 60))))
    got = np.array([[float(r[pascal(n)]) for n in ARKIT_52] for r in rows])
    np.testing.assert_allclose(got, np.clip(w, 0, 1), atol=5e-7)


@pytest.mark.parametrize("t,fps,expect", [
    (0.0, 60, "00:00:00:00.000"),
    (59 / 60, 60, "00:00:00:59.000"),
    (61 / 60, 60, "00:00:01:01.000"),
    (3 / 60, 60, "00:00:00:03.000"),
    (3723 + 12 / 30, 30, "01:02:03:12.000"),
    (0.5 / 60, 60, "00:00:00:00.500"),
    (1.0 - 1e-12, 60, "00:00:01:00.000"),
    (10.0, 29.97, "00:00:10:00.000"),
    (31 / 29.97, 29.97, "00:00:01:01.030"),
])
def test_llf_timecode_convention(t, fps, expect):
    assert llf_timecode(t, fps) == expect


def test_llf_timecodes_strictly_increase_over_a_long_clip():
    tcs = [llf_timecode(i / 60, 60) for i in range(60 * 125)]
    assert len(set(tcs)) == len(tcs) and tcs == sorted(tcs)
    assert all(tc.endswith(".000") for tc in tcs)


def test_plain_layout_arkit_and_custom_models():
    t, w, names = _curves(n=20, names=["JawOpen", "mouthClose"])
    rows = list(csv.DictReader(io.StringIO(format_plain(t, w, names))))
    assert list(rows[0].keys()) == ["time"] + list(ARKIT_52)
    assert [float(r["time"]) for r in rows] == pytest.approx(list(t), abs=1e-6)
    assert float(rows[3]["jawOpen"]) == pytest.approx(np.clip(w[3, 0], 0, 1), abs=5e-7)
    assert float(rows[3]["eyeBlinkLeft"]) == 0.0
    custom = ["Mouth_A", "Mouth_O", "jawOpen"]
    t, w, _ = _curves(n=5, names=custom)
    rows = list(csv.DictReader(io.StringIO(format_plain(t, w, custom))))
    assert list(rows[0].keys()) == ["time"] + custom


def test_json_schema():
    t, w, names = _curves(n=12, names=["jawOpen", "mouthFunnel"], fps=25)
    doc = json.loads(format_json(t, w, names, 25, meta={"source": "a.wav"}))
    assert doc["format"] == "anytalk-rt-curves" and doc["version"] == 1
    assert doc["fps"] == 25 and doc["n_frames"] == 12 and doc["source"] == "a.wav"
    assert doc["shape_names"] == list(ARKIT_52)
    assert len(doc["frames"]) == 12
    for i, f in enumerate(doc["frames"]):
        assert f["time"] == pytest.approx(i / 25)
        assert len(f["weights"]) == 52 and all(0.0 <= v <= 1.0 for v in f["weights"])
        assert f["weights"][ARKIT_52.index("jawOpen")] == pytest.approx(np.clip(w[i, 0], 0, 1), abs=5e-7)


def test_writer_rejects_mismatched_shapes():
    with pytest.raises(ValueError):
        format_llf(np.arange(3) / 60, np.zeros((4, 2)), ["jawOpen", "mouthClose"], 60)


def test_atomic_write_missing_folder_and_no_partial_file(tmp_path):
    t, w, names = _curves(n=3)
    with pytest.raises(OutputError, match="does not exist"):
        write_curves(tmp_path / "nope" / "x.csv", "plain", t, w, names, 60)
    target = tmp_path / "x.csv"
    target.write_text("old")
    with pytest.raises(ValueError):  # fails after the temp file was created and partly written
        with curve_file(target, "plain", names, 60) as writer:
            writer.write(t, w)
            writer.write(t, "not weights")  # type: ignore[arg-type]
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.csv"]  # no temp file left
    write_curves(target, "plain", t, w, names, 60)
    assert target.read_text().startswith("time,eyeBlinkLeft")
    with pytest.raises(ValueError):
        write_curves(target, "xml", t, w, names, 60)


# ----------------------------------------------------------------------------- command

def _cli(*args, cwd=None, timeout=120):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "anytalk_rt", "wav2csv", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=timeout, env=env)


def test_help_imports_neither_torch_nor_librosa():
    code = ("import sys\n"
            "from anytalk_rt.cli import main\n"
            "try:\n    main(['wav2csv', '--help'])\n"
            "except SystemExit:\n    pass\n"
            "import anytalk_rt.runtime.cli_wav2csv, anytalk_rt.runtime.audio_io, "
            "anytalk_rt.runtime.writers, anytalk_rt.runtime.resample\n"
            "bad = [m for m in ('torch', 'librosa') if m in sys.modules]\n"
            "print('HEAVY', bad)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout, r.stdout
    assert "--format" in r.stdout and "--lookahead" in r.stdout


# ------------------------------------------------------------------- end to end (model)

def _engine_available() -> str | None:
    try:
        import anytalk_rt.runtime.engine  # noqa: F401
    except ImportError as exc:
        return f"runtime/engine.py not importable yet ({exc})"
    return None


@pytest.fixture(scope="module")
def model_path(request) -> Path:
    """An exported student ONNX: the shared ``exported_model`` fixture, else the built-in one."""
    why = _engine_available()
    if why:
        pytest.skip(why)
    try:
        return Path(request.getfixturevalue("exported_model"))
    except pytest.FixtureLookupError:
        pass
    builtin = Path(__file__).resolve().parents[1] / "anytalk_rt" / "models" / "default.onnx"
    if builtin.exists():
        return builtin
    pytest.skip("no model yet: needs the exported_model fixture (tests/fixtures_model.py) "
                "or anytalk_rt/models/default.onnx")


def _duration(path: Path) -> float:
    import soundfile as sf

    info = sf.info(str(path))
    return info.frames / info.samplerate


def _read_llf(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as fh:
        header = fh.readline().strip()
        fh.seek(0)
        rows = list(csv.DictReader(fh))
    assert header == REAL_LLF_HEADER
    for r in rows:
        assert r["BlendshapeCount"] == "61"
    return [r["Timecode"] for r in rows], np.array([[float(r[pascal(n)]) for n in ARKIT_52] for r in rows])


def test_single_file_llf_end_to_end(tmp_path, speech_wav, model_path):
    out = tmp_path / "speech.csv"
    r = _cli(speech_wav, "-o", out, "--model", model_path)
    assert r.returncode == 0, r.stderr
    tcs, w = _read_llf(out)
    assert len(tcs) == math.ceil(_duration(speech_wav) * 60)
    assert tcs[0] == "00:00:00:00.000" and tcs[61] == "00:00:01:01.000"
    assert np.all((w >= 0) & (w <= 1))
    assert w.std(axis=0).max() > 1e-3  # the curves move with the speech


def test_batch_with_bad_file_converts_the_rest(tmp_path, speech_wav, speech_audio, model_path):
    from fixtures_audio import write_variant

    src = tmp_path / "in"
    src.mkdir()
    x, sr = speech_audio
    write_variant(src / "a_16k_mono.wav", x, sr, sr=16000, subtype="FLOAT")
    write_variant(src / "b_44k_stereo.flac", x, sr, sr=44100, channels=2, subtype="PCM_24", fmt="FLAC")
    (src / "c_broken.wav").write_bytes(b"RIFF\x00\x00")
    (src / "readme.txt").write_text("not picked up: not an audio extension")
    extra = tmp_path / "d_extra.wav"
    write_variant(extra, x, sr, sr=48000, channels=6, subtype="PCM_16")
    out = tmp_path / "out"
    r = _cli(src, extra, "-o", out, "--model", model_path, "--format", "plain", "--fps", "30")
    assert r.returncode != 0
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "c_broken.wav" in errors[0], r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["a_16k_mono.csv", "b_44k_stereo.csv", "d_extra.csv"]
    curves = {}
    for name in ("a_16k_mono", "b_44k_stereo", "d_extra"):
        with open(out / f"{name}.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        assert list(rows[0].keys()) == ["time"] + list(ARKIT_52)
        assert len(rows) == math.ceil(_duration(speech_wav) * 30)
        curves[name] = np.array([[float(r[n]) for n in ARKIT_52] for r in rows])
    # 44.1 kHz stereo 24-bit and 48 kHz 6-channel inputs match the 16 kHz mono equivalent.
    for name in ("b_44k_stereo", "d_extra"):
        diff = np.abs(curves[name] - curves["a_16k_mono"])
        assert diff.max() < 2e-3 and diff.mean() < 2e-4, (name, diff.max(), diff.mean())
    assert curves["a_16k_mono"].std(axis=0).max() > 1e-3  # the curves do follow the audio


def test_json_and_missing_output_folder_and_bad_model(tmp_path, speech_wav, model_path):
    from anytalk_rt.cli import main

    out = tmp_path / "s.json"
    assert main(["wav2csv", str(speech_wav), "-o", str(out), "--model", str(model_path),
                 "--format", "json", "--fps", "25", "--no-progress"]) == 0
    doc = json.loads(out.read_text())
    assert doc["fps"] == 25 and doc["shape_names"] == list(ARKIT_52)
    assert doc["n_frames"] == len(doc["frames"]) == math.ceil(_duration(speech_wav) * 25)
    assert doc["source"] == speech_wav.name
    r = _cli(speech_wav, "-o", tmp_path / "missing" / "x.csv", "--model", model_path)
    assert r.returncode == 2 and "does not exist" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "missing").exists()
    junk = tmp_path / "junk.onnx"
    junk.write_text("not a model")
    r = _cli(speech_wav, "-o", tmp_path / "y.csv", "--model", junk)
    assert r.returncode == 2 and "junk.onnx" in r.stderr, r.stderr
    assert not (tmp_path / "y.csv").exists()


def test_output_into_existing_folder_and_no_partial_file_on_bad_audio(tmp_path, speech_wav, model_path):
    folder = tmp_path / "o"
    folder.mkdir()
    r = _cli(speech_wav, "-o", folder, "--model", model_path, "--format", "plain")
    assert r.returncode == 0, r.stderr
    assert [p.name for p in folder.iterdir()] == [speech_wav.stem + ".csv"]
    bad = tmp_path / "nan.wav"
    import soundfile as sf

    sf.write(str(bad), np.full(1600, np.nan, np.float32), 16000, subtype="FLOAT")
    r = _cli(bad, "-o", tmp_path / "nan.csv", "--model", model_path)
    assert r.returncode == 2 and "nan.wav" in r.stderr and "NaN" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.wav", "o"]


def test_argument_errors_are_one_line(tmp_path, speech_wav, capsys):
    from anytalk_rt.cli import main

    assert main(["wav2csv", str(speech_wav), "-o", str(tmp_path / "a.csv"), "--model", "m.onnx",
                 "--lookahead", "low"]) == 2
    assert main(["wav2csv", str(speech_wav), "-o", str(tmp_path / "a.csv"), "--fps", "0"]) == 2
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    assert main(["wav2csv", str(empty), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("error: ") for e in err), err
    assert "--lookahead" in err[0] and "--fps" in err[1] and "no audio files" in err[2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty_dir"]
