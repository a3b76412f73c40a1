"""Teacher set store: round trip, crash repair, resampling, verification."""
from __future__ import annotations

import json

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.timebase import FPS
from anytalk_rt.timebase import SAMPLE_RATE as SR
from anytalk_rt.train_distill.teacher.store import DatasetError, TeacherSet, n_frames_for, resample_frames
from anytalk_rt.train_distill.teacher.store_writer import TeacherSetWriter


def _clip(seed: int, duration: float = 1.234):
    rng = np.random.default_rng(seed)
    n = n_frames_for(duration, FPS)
    audio = (0.1 * rng.standard_normal(int(round(duration * SR)))).astype(np.float32)
    ramp = np.linspace(0, 1, n, dtype=np.float32)
    w = np.zeros((n, len(ARKIT_52)), np.float32)
    w[:, ARKIT_52.index("jawOpen")] = ramp
    feat = np.stack([np.outer(ramp, np.ones(14)), -np.outer(ramp, np.ones(14))], axis=-1).astype(np.float32)
    phones = [("sil", 0.0, 0.2), ("M", 0.2, 0.3), ("AA", 0.3, duration)]
    return audio, feat, w, w * 0.9, phones


def _writer(d, **kw):
    args = dict(rig_id="facecap", shape_names=ARKIT_52, fps=FPS, seed=0, source="phonetic")
    args.update(kw)
    return TeacherSetWriter(d, **args)


def _write(w, cid, seed=0, **meta):
    audio, feat, wt, wr, phones = _clip(seed)
    return w.write_clip(cid, audio, feat, wt, wr, phones,
                        {"engine": "espeak", "voice": "v1", "speaker": "s1", "split": "train",
                         "text": "hi", "rate": 175, **meta})


def test_round_trip(tmp_path):
    d = tmp_path / "set"
    w = _writer(d)
    e = _write(w, "espeak-v1-000000", provenance={"note": "x"})
    _write(w, "espeak-v1-000001", seed=1, split="val")
    info = json.loads((d / "set.json").read_text())
    assert info["format"] == "anytalk-teacher-set" and info["version"] == 1
    assert info["shape_names"] == list(ARKIT_52) and info["sample_rate"] == 16000
    for k in ("clip_id", "file", "source", "engine", "voice", "speaker", "split", "text", "duration",
              "n_frames", "fps", "sample_rate", "rig_id", "sha256", "rate"):
        assert k in e, k
    ts = TeacherSet(d)
    assert ts.ids() == ["espeak-v1-000000", "espeak-v1-000001"]
    assert ts.ids("val") == ["espeak-v1-000001"]
    c = ts.clip("espeak-v1-000000")
    audio, feat, wt, wr, phones = _clip(0)
    np.testing.assert_array_equal(c.audio, audio)
    np.testing.assert_array_equal(c.feat, feat)
    np.testing.assert_array_equal(c.weights, wt)
    np.testing.assert_array_equal(c.weights_resolved, wr)
    assert c.phones == phones and c.provenance["note"] == "x"
    assert c.n_frames == e["n_frames"] == 124
    with np.load(d / e["file"], allow_pickle=False) as z:  # no pickled objects anywhere
        assert z["phone_labels"].dtype.kind == "U"
    assert ts.verify() == []


def test_refuses_other_set_and_bad_clips(tmp_path):
    d = tmp_path / "set"
    w = _writer(d)
    _write(w, "a-000000")
    with pytest.raises(DatasetError, match="seed"):
        _writer(d, seed=1)
    with pytest.raises(DatasetError, match="shape_names"):
        _writer(d, shape_names=ARKIT_52[:-1])
    with pytest.raises(DatasetError, match="already"):
        _write(w, "a-000000")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(DatasetError, match="not empty"):
        _writer(tmp_path / "junk")
    audio, feat, wt, wr, phones = _clip(0)
    bad = wt.copy()
    bad[3, 5] = np.nan
    with pytest.raises(DatasetError, match="NaN"):
        w.write_clip("a-000001", audio, feat, bad, wr, phones, {})
    with pytest.raises(DatasetError, match="shape"):
        w.write_clip("a-000002", audio, feat[:-1], wt, wr, phones, {})
    with pytest.raises(DatasetError, match="safe"):
        w.write_clip("../evil", audio, feat, wt, wr, phones, {})
    assert sorted(p.name for p in (d / "clips").iterdir()) == ["a-000000.npz"]  # nothing partial


def test_repair_torn_line_orphan_and_missing(tmp_path):
    d = tmp_path / "set"
    w = _writer(d)
    for i in range(3):
        _write(w, f"c-{i:06d}", seed=i)
    man = d / "manifest.jsonl"
    lines = man.read_text().splitlines(keepends=True)
    # Kill mid-append of the last line: a torn line whose npz exists.
    man.write_text("".join(lines[:2]) + lines[2][: len(lines[2]) // 2])
    # Kill between rename and append: an npz with no line at all.
    audio, feat, wt, wr, phones = _clip(9)
    (d / "clips" / "c-000009.npz").write_bytes((d / "clips" / "c-000000.npz").read_bytes())
    # A temp file from a kill mid-write.
    (d / "clips" / ".c-000010.npz.abc.tmp").write_bytes(b"partial")
    with pytest.raises(DatasetError, match="another build"):
        _writer(d)  # one writer at a time
    w.close()
    assert any("orphan" in p for p in TeacherSet(d).verify())
    assert any("torn" in p for p in TeacherSet(d).verify())
    w2 = _writer(d)
    assert w2.done_ids() == {"c-000000", "c-000001"}
    assert w2.repaired == {"torn_or_duplicate_lines": 1, "missing_npz": 0, "orphan_npz": 2}
    assert sorted(p.name for p in (d / "clips").iterdir()) == ["c-000000.npz", "c-000001.npz"]
    assert TeacherSet(d).verify() == []
    # A clip whose file vanished is dropped from the manifest and can be rebuilt.
    (d / "clips" / "c-000001.npz").unlink()
    w2.close()
    w3 = _writer(d)
    assert w3.done_ids() == {"c-000000"} and w3.repaired["missing_npz"] == 1
    _write(w3, "c-000001", seed=1)
    ts = TeacherSet(d)
    assert ts.ids() == ["c-000000", "c-000001"] and ts.verify() == []


def test_frames_at_other_fps(tmp_path):
    d = tmp_path / "set"
    w = _writer(d)
    _write(w, "c-000000")
    ts = TeacherSet(d)
    c = ts.clip("c-000000")
    j = ARKIT_52.index("jawOpen")
    n100 = c.n_frames
    for fps in (30, 50, 60, 200):
        fr = ts.frames(c, fps)
        n = n_frames_for(c.duration, fps)
        assert fr.weights.shape == (n, len(ARKIT_52)) and fr.feat.shape == (n, 14, 2)
        # The jaw ramp is linear in frame time: interpolation must reproduce it exactly.
        expect = np.minimum(fr.times * 100 / (n100 - 1), 1.0)
        np.testing.assert_allclose(fr.weights[:, j], expect, atol=1e-5)
        np.testing.assert_allclose(fr.feat[:, 0, 1], -expect, atol=1e-5)
    same = ts.frames("c-000000", 100)
    np.testing.assert_array_equal(same.weights, c.weights)
    x = np.arange(10.0)[:, None]
    np.testing.assert_allclose(resample_frames(x, 100, 50, 5)[:, 0], [0, 2, 4, 6, 8])


def test_verify_finds_corruption(tmp_path):
    d = tmp_path / "set"
    w = _writer(d)
    e = _write(w, "c-000000")
    _write(w, "c-000001", seed=1)
    p = d / e["file"]
    b = bytearray(p.read_bytes())
    b[-40] ^= 0xFF
    p.write_bytes(bytes(b))
    problems = TeacherSet(d).verify()
    assert any("c-000000" in x and "sha256" in x for x in problems)
    assert not any("c-000001" in x for x in problems)
    from anytalk_rt.cli import main

    assert main(["teacher", "verify", str(d)]) == 1
    assert main(["teacher", "verify", str(tmp_path / "nope")]) == 2
