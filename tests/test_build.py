"""Teacher build: deterministic plan, resume after SIGKILL, bad input, the `teacher` CLI."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from anytalk_rt.crashpoint import ENV
from anytalk_rt.train_distill.teacher.build_plan import BuildError, load_text_file, plan_phonetic
from anytalk_rt.train_distill.teacher.speech.engine_base import Voice
from anytalk_rt.train_distill.teacher.store import TeacherSet

from fixtures_teacher import fast_engines_available, write_test_sentences


def _voices() -> list[Voice]:
    out = [Voice(f"a:joe:r={r}", "a", "a:joe", "male", {"length_scale": r}) for r in (0.9, 1.0)]
    for i, g in enumerate(["male", "female", "male", "female"]):
        out += [Voice(f"b:s{i}:p={p}", "b", f"b:s{i}", g, {"pitch": p}) for p in (40, 60)]
    out += [Voice(f"c:k{i}", "c", f"c:k{i}", g, {}) for i, g in enumerate(["male", "female", None])]
    return out


def test_plan_is_deterministic_and_holds_out_whole_speakers():
    texts = [f"sentence number {i} about a warm pool" for i in range(50)]
    p1 = plan_phonetic(60, _voices(), texts, seed=5)
    p2 = plan_phonetic(60, _voices(), texts, seed=5)
    assert [(p.clip_id, p.text, p.voice.id, p.split) for p in p1] == \
           [(p.clip_id, p.text, p.voice.id, p.split) for p in p2]
    assert [p.clip_id for p in plan_phonetic(60, _voices(), texts, seed=6)] != [p.clip_id for p in p1]
    assert len({p.clip_id for p in p1}) == 60
    val = [p for p in p1 if p.split == "val"]
    train = [p for p in p1 if p.split == "train"]
    assert len(val) == 6
    assert not {p.voice.speaker for p in val} & {p.voice.speaker for p in train}
    assert {p.voice.gender for p in val} == {"male", "female"}
    assert "a:joe" not in {p.voice.speaker for p in val}  # a single-speaker engine stays in training
    assert {p.voice.engine for p in train} == {"a", "b", "c"}
    # train clips are spread over speakers evenly within an engine
    b = [p.voice.speaker for p in train if p.voice.engine == "b"]
    counts = [b.count(s) for s in set(b)]
    assert max(counts) - min(counts) <= 1
    with pytest.raises(BuildError):
        plan_phonetic(10, [], texts)


def test_per_engine_val_speakers_span_the_engines():
    """``--val-speakers per-engine``: one held-out speaker of every engine with several."""
    texts = [f"sentence number {i} about a warm pool" for i in range(50)]
    plans = plan_phonetic(60, _voices(), texts, seed=5, val_speakers="per-engine")
    val = [p for p in plans if p.split == "val"]
    train = [p for p in plans if p.split == "train"]
    spk = {p.voice.speaker for p in val}
    assert len(val) == 6 and len(spk) == 2
    assert {p.voice.engine for p in val} == {"b", "c"}  # engine a has one speaker
    assert {p.voice.gender for p in val} == {"male", "female"}  # alternating where possible
    assert not spk & {p.voice.speaker for p in train}
    assert {p.voice.engine for p in train} == {"a", "b", "c"}
    with pytest.raises(BuildError, match="val-speakers"):
        plan_phonetic(60, _voices(), texts, val_speakers="random")


def test_named_val_speakers_are_held_out_exactly():
    """``--val-speakers b:s1,c:k0``: those speakers and no others, whatever else the set holds."""
    texts = [f"sentence number {i} about a warm pool" for i in range(50)]
    plans = plan_phonetic(60, _voices(), texts, seed=5, val_speakers="b:s1, c:k0")
    assert {p.voice.speaker for p in plans if p.split == "val"} == {"b:s1", "c:k0"}
    assert not {"b:s1", "c:k0"} & {p.voice.speaker for p in plans if p.split == "train"}
    with pytest.raises(BuildError, match="no voice of speaker 'b:s9' here"):
        plan_phonetic(60, _voices(), texts, val_speakers="b:s1,b:s9")


def test_text_file_bad_input(tmp_path):
    from anytalk_rt.errors import AnyTalkError

    empty = tmp_path / "empty.txt"
    empty.write_text("\n\n")
    with pytest.raises(AnyTalkError, match="empty"):
        load_text_file(empty)
    with pytest.raises(AnyTalkError, match="not found"):
        load_text_file(tmp_path / "missing.txt")
    f = tmp_path / "oov.txt"
    f.write_text("The blorptastic zzyzxqk sat on a warm mat.\nqqqxz vvbrrt\n")
    sents, rep = load_text_file(f)
    assert sents == ["The sat on a warm mat."]
    assert rep["dropped_words"] == 4 and "blorptastic" in rep["dropped_examples"]
    assert rep["dropped_lines"] == [2]


def _cli(args, **kw):
    return subprocess.run([sys.executable, "-m", "anytalk_rt", "teacher", *args], capture_output=True,
                          text=True, timeout=180, env={**os.environ, "OMP_NUM_THREADS": "1"}, **kw)


def test_cli_empty_text_file_fails_cleanly(tmp_path):
    empty = tmp_path / "e.txt"
    empty.write_text("")
    r = _cli(["build", "--clips", "4", "--out", str(tmp_path / "out"), "--text", str(empty),
              "--engines", "espeak,flite", "--workers", "1"])
    assert r.returncode == 2 and "error:" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()


def test_resume_after_sigkill_matches_uninterrupted_build(tmp_path):
    # flite alone keeps this test fast; every engine's reproducibility (piper, espeak-ng
    # included, one or two workers) is tested in test_build_reproducible.py.
    if "flite" not in fast_engines_available():
        pytest.skip("flite not installed")
    text = write_test_sentences(tmp_path / "s.txt")
    common = ["build", "--clips", "10", "--seed", "3", "--text", str(text), "--workers", "1",
              "--engines", "flite", "--quiet"]
    a, b = tmp_path / "a", tmp_path / "b"
    # The build kills itself (SIGKILL) at the 4th clip, after its npz is renamed into place
    # and before its manifest line: the worst moment, reached exactly, with no timing.
    proc = subprocess.run([sys.executable, "-m", "anytalk_rt", "teacher", *common, "--out", str(a)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1", ENV: "teacher-set.npz-written:4"})
    assert proc.returncode == -signal.SIGKILL
    man = a / "manifest.jsonl"
    assert man.read_bytes().count(b"\n") == 3 and len(list((a / "clips").glob("*.npz"))) == 4
    r = _cli([*common[:-1], "--out", str(a)])
    assert r.returncode == 0 and "repaired an interrupted build: orphan npz 1" in r.stderr, r.stderr
    r = _cli([*common, "--out", str(b)])
    assert r.returncode == 0, r.stderr
    ea = [json.loads(x) for x in man.read_text().splitlines()]
    eb = [json.loads(x) for x in (b / "manifest.jsonl").read_text().splitlines()]
    # (a clip an engine cannot make is skipped identically in both builds)
    assert len(ea) >= 8 and len({e["clip_id"] for e in ea}) == len(ea)
    assert [(e["clip_id"], e["sha256"]) for e in ea] == [(e["clip_id"], e["sha256"]) for e in eb]
    assert ea == eb
    assert sorted(p.name for p in (a / "clips").iterdir()) == sorted(p.name for p in (b / "clips").iterdir())
    assert TeacherSet(a).verify() == []
    # a finished set: re-running builds nothing
    r = _cli([*common[:-1], "--out", str(a)])
    assert r.returncode == 0 and f"0 new, {len(ea)} already done" in r.stderr
    # the stored plan refuses a different request instead of mixing two sets
    r = _cli([*common[:2], "11", *common[3:], "--out", str(a)])
    assert r.returncode == 2 and "planned with clips=10" in r.stderr


def test_info_plot_and_verify_on_tiny_set(tiny_teacher_set, tmp_path):
    from anytalk_rt.cli import main
    from anytalk_rt.train_distill.teacher.cli_teacher import set_info

    ts = TeacherSet(tiny_teacher_set)
    assert len(ts) == 20 and ts.ids("val") and ts.ids("train")
    val_spk = {ts.entry(i)["speaker"] for i in ts.ids("val")}
    assert not val_spk & {ts.entry(i)["speaker"] for i in ts.ids("train")}
    assert all(2.0 <= e["duration"] <= 12.0 for e in ts.manifest)
    info = set_info(str(tiny_teacher_set))
    assert info["clips"] == 20 and info["checks"]["closure"]["fraction"] >= 0.95
    assert info["resolve"]["landmark_rmse_px"] < 2.0
    assert "M" in info["phones"]["covered"] and info["weights"]["jawOpen"]["max"] > 0.3
    assert main(["teacher", "verify", str(tiny_teacher_set)]) == 0
    out = tmp_path / "clip.png"
    assert main(["teacher", "plot", str(tiny_teacher_set), ts.ids()[0], "-o", str(out)]) == 0
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"
    assert main(["teacher", "plot", str(tiny_teacher_set), "no-such-clip", "-o", str(out)]) == 2
    # every stored feature is the rig projection of the stored teacher weights
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.rig_io import load_rig

    rl = RigLandmarks(load_rig("builtin"))
    c = ts.clip(ts.ids()[0])
    np.testing.assert_allclose(rl.features(c.weights), c.feat, atol=1e-5)


def _align_available() -> bool:
    try:
        from anytalk_rt.train_distill.teacher.speech import align  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _align_available(), reason="speech.align not available")
def test_align_corpus_reports_bad_files_and_continues(tmp_path):
    import soundfile as sf

    from anytalk_rt.train_distill.teacher.build import build_aligned_set
    from anytalk_rt.train_distill.teacher.speech.engines import available_engines

    engines = available_engines(["espeak"], quiet=True)
    if not engines:
        pytest.skip("espeak-ng needed to make test speech")
    corpus = tmp_path / "corpus" / "spk1"
    corpus.mkdir(parents=True)
    good = "my mother brought a bowl of plums home"
    utt = engines[0].synthesize(good, engines[0].voices()[0])
    sf.write(corpus / "good.wav", utt.audio, 16000)
    (corpus / "good.txt").write_text(good)
    (corpus / "broken.wav").write_bytes(b"RIFF\x00\x00junk" * 10)
    (corpus / "broken.txt").write_text("anything at all")
    sf.write(corpus / "mismatch.wav", np.zeros(16000 * 3, np.float32), 16000)  # silence vs words
    (corpus / "mismatch.txt").write_text("five vivid violins played every evening in the valley")
    sf.write(corpus / "notext.wav", utt.audio, 16000)
    s = build_aligned_set(tmp_path / "out", tmp_path / "corpus", progress=False)
    failed = dict(s.failed)
    assert s.clips >= 1 and "align-spk1-good" in TeacherSet(tmp_path / "out").ids()
    assert any("broken" in k for k in failed) and any("notext" in k for k in failed)
    assert any("mismatch" in k for k in failed)
    assert TeacherSet(tmp_path / "out").verify() == []
