"""Reproducible teacher builds: a clip depends on its plan entry only (issue 25.9).

Two clean builds with the same seed gave different audio for piper (unseeded noise in the
ONNX graph) and espeak-ng (library state carried from the previous utterance), so their
manifests' sha256 differed. Each engine is checked on its own (an utterance said after
others equals the same utterance said first), then whole builds: one worker vs two.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fixtures_teacher import write_test_sentences

A = "Bob made a big map of the warm pool by the mill."
B = "Five vivid violins played every evening in the valley!"


def _engine(name: str):
    from anytalk_rt.train_distill.teacher.speech.engines import get_engine

    eng = get_engine(name)
    if not eng.available():
        pytest.skip(f"{name}: {eng.unavailable_reason()}")
    return eng


def _available(names: tuple[str, ...]) -> list[str]:
    from anytalk_rt.train_distill.teacher.speech.engines import available_engines

    return [e.name for e in available_engines(list(names), quiet=True)]


@pytest.mark.parametrize("name", ["espeak", "piper", "flite", "festival"])
def test_an_utterance_does_not_depend_on_what_was_said_before(name):
    eng = _engine(name)
    vs = eng.voices()
    v, other = vs[1 % len(vs)], vs[5 % len(vs)]
    first = eng.synthesize(A, v)
    eng.synthesize(B, other)
    eng.synthesize(A, v)
    again = eng.synthesize(A, v)
    assert first.audio.tobytes() == again.audio.tobytes()
    assert first.phones == again.phones
    assert first.meta["reproducible"] is True and "not_reproducible" not in first.meta


def test_piper_noise_is_seeded_by_text_and_voice():
    eng = _engine("piper")
    v = eng.voices()[0]
    a, b = eng.synthesize(A, v), eng.synthesize(B, v)
    assert a.meta["noise_seed"] != b.meta["noise_seed"]
    # other settings of the same voice draw other noise (not merely a rescaled copy)
    c = eng.synthesize(A, v.with_settings(noise_scale=0.45))
    assert c.meta["noise_seed"] != a.meta["noise_seed"]
    assert np.isfinite(a.audio).all() and 0.05 < float(np.abs(a.audio).max()) <= 1.0


def _entries(d: Path) -> list[dict]:
    return [json.loads(x) for x in (d / "manifest.jsonl").read_text().splitlines()]


def test_two_builds_give_identical_manifests_whatever_the_workers(tmp_path):
    from anytalk_rt.train_distill.teacher.build import build_phonetic_set

    engines = _available(("piper", "espeak", "flite", "festival"))
    if not {"piper", "espeak"} & set(engines):
        pytest.skip("neither piper nor espeak-ng installed (the engines that were not reproducible)")
    text = write_test_sentences(tmp_path / "s.txt")
    kw = {"clips": 8, "engines": engines, "seed": 0, "text_file": text, "progress": False}
    # one worker twice in one process (engine state carried over), then two spawned workers
    for d, workers in (("a", 1), ("b", 1), ("c", 2)):
        build_phonetic_set(tmp_path / d, workers=workers, **kw)
    ea, eb, ec = (_entries(tmp_path / d) for d in "abc")
    assert len(ea) >= 6 and {e["engine"] for e in ea} == set(engines)
    assert [(e["clip_id"], e["sha256"]) for e in ea] == [(e["clip_id"], e["sha256"]) for e in eb]
    assert [(e["clip_id"], e["sha256"]) for e in ea] == [(e["clip_id"], e["sha256"]) for e in ec]
    assert (tmp_path / "a" / "manifest.jsonl").read_bytes() == (tmp_path / "c" / "manifest.jsonl").read_bytes()
    assert all(e["reproducible"] is True and "not_reproducible" not in e for e in ea)


def test_aligned_builds_are_reproducible_too(tmp_path):
    import soundfile as sf
    from anytalk_rt.train_distill.teacher.build import build_aligned_set

    eng = _engine("espeak")
    corpus = tmp_path / "corpus" / "spk1"
    corpus.mkdir(parents=True)
    for i, text in enumerate((A, B)):
        sf.write(corpus / f"u{i}.wav", eng.synthesize(text, eng.voices()[i]).audio, 16000)
        (corpus / f"u{i}.txt").write_text(text)
    for d in "ab":
        build_aligned_set(tmp_path / d, tmp_path / "corpus", progress=False)
    ea, eb = _entries(tmp_path / "a"), _entries(tmp_path / "b")
    assert len(ea) >= 1 and ea == eb  # (a take pocketsphinx rejects is skipped in both)
    assert all(e["reproducible"] is True for e in ea)
