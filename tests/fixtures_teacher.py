"""Teacher-set fixtures shared with the training / export / runtime tests.

``tiny_teacher_set``: a real 20-clip phonetic teacher set (espeak-ng + flite, seed 0, with a
held-out val voice), built once per session by :func:`build_phonetic_set` — the same code
path as ``anytalk-rt teacher build``. Sentences come from :data:`TEST_SENTENCES` (written for
these tests) so the fixture does not depend on the sentence generator's speed.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

#: Short sentences rich in bilabials, open and rounded vowels (written for these tests).
TEST_SENTENCES = """\
Bob made a big map of the warm pool by the mill.
Peter bought blue boots for the moody zoo keeper.
My mother maybe brought a bowl of plums home.
Father saw a large dog walking on the path by the farm.
The awful cow shouted loudly about the brown house.
Five vivid violins played every evening in the valley.
We should choose the cheap shoes and measure the beige chair.
Thin feathers weather the north wind with ease.
A happy man put the map back on the top shelf.
Ruby wore a woolen hood while the wind blew.
Mark and Pam swam past the palm trees at noon.
The hot pot of soup sat upon a marble table.
Please bring my brown bag up to the bus stop.
Tom often walked along the harbour with his father.
A small boy jumped over the puddle and laughed.
""".replace("harbour", "harbor")

#: Engines fast enough for test builds.
FAST_ENGINES = ("espeak", "flite")


def fast_engines_available() -> list[str]:
    """The fast TTS engines installed here."""
    try:
        from anytalk_rt.train_distill.teacher.speech.engines import available_engines

        return [e.name for e in available_engines(list(FAST_ENGINES), quiet=True)]
    except Exception:  # speech package missing or broken: tests needing TTS skip
        return []


def write_test_sentences(path: Path) -> Path:
    """Write :data:`TEST_SENTENCES` to ``path`` and return it."""
    path.write_text(TEST_SENTENCES, encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def tiny_teacher_set(tmp_path_factory) -> Path:
    """Path of a 20-clip phonetic teacher set (espeak + flite, seed 0, includes val clips)."""
    engines = fast_engines_available()
    if len(engines) < 1:
        pytest.skip("no fast TTS engine (espeak-ng, flite) installed")
    from anytalk_rt.train_distill.teacher.build import build_phonetic_set

    root = tmp_path_factory.mktemp("teacher")
    text = write_test_sentences(root / "sentences.txt")
    out = root / "tiny_set"
    try:
        build_phonetic_set(out, clips=20, engines=engines, seed=0, workers=1, text_file=text,
                           progress=False)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return out
