"""Speech fixtures other areas may reuse: short synthesized utterances with phone timings."""
from __future__ import annotations

import pytest

UTTERANCE_TEXTS = ("Bob made a map.", "Who would move the blue boat?")


@pytest.fixture(scope="session")
def utterances():
    """A few short :class:`~anytalk_rt.train_distill.teacher.speech.engines.Utterance` objects
    from two engines (espeak-ng male + female, and piper or else flite/festival).

    Skips if fewer than two TTS engines are installed.
    """
    from anytalk_rt.train_distill.teacher.speech.engines import available_engines

    engines = {e.name: e for e in available_engines(quiet=True)}
    first = engines.get("espeak")
    second = next((engines[n] for n in ("piper", "flite", "festival") if n in engines), None)
    if first is None or second is None:
        pytest.skip("needs espeak-ng and one of piper/flite/festival")
    voices = first.voices()
    female = next((v for v in voices if v.gender == "female"), voices[-1])
    out = []
    for text in UTTERANCE_TEXTS:
        out.append(first.synthesize(text, voices[0]))
        out.append(first.synthesize(text, female))
        out.append(second.synthesize(text, second.voices()[0]))
    return out
