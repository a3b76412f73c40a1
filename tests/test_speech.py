"""Speech with phone timings: inventory, engine adapters, forced alignment, sentences."""
from __future__ import annotations

import difflib
from collections import Counter

import numpy as np
import pytest
import soundfile as sf

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.train_distill.teacher.speech import phones as ph
from anytalk_rt.train_distill.teacher.speech import engine_base as EB
from anytalk_rt.train_distill.teacher.speech import engines as E

# A sentence touching every English vowel class, affricates, dentals and syllabic l/n.
COVERAGE_TEXT = ("Bob made a map; who could view those toys? Our hair, the pure idea of air, "
                 "bottle, button, little water, judge the thin wash, hungry yes, measure "
                 "the cheese, boy, cow, kite, nurse, north, thought, bath, cloth.")


def _engine(name: str) -> EB.Engine:
    eng = E.get_engine(name)
    if not eng.available():
        pytest.skip(f"{name} not installed: {eng.unavailable_reason()}")
    return eng


# --- phones ---------------------------------------------------------------------------

def test_inventory_and_categories():
    assert len(ph.ARPABET) == 39 and ph.INVENTORY[-1] == "sil"
    for cat in (ph.VOWELS, ph.OPEN_VOWELS, ph.ROUNDED, ph.BILABIAL, ph.LABIODENTAL,
                ph.DENTAL, ph.ALVEOLAR, ph.POSTALVEOLAR, ph.VELAR, ph.CONSONANTS, ph.SPREAD):
        assert cat <= set(ph.ARPABET)
    assert ph.OPEN_VOWELS <= ph.VOWELS and not (ph.OPEN_VOWELS & ph.CLOSE_VOWELS)
    assert ph.VOWELS | ph.CONSONANTS == set(ph.ARPABET)
    assert ph.BILABIAL == {"P", "B", "M"}


@pytest.mark.parametrize("engine", list(ph.TABLES))
def test_tables_map_into_inventory(engine):
    for sym, target in ph.TABLES[engine].items():
        assert target.split() and all(ph.is_phone(p) for p in target.split()), (engine, sym)



def test_one_home_for_each_phone_set():
    """The checks' classes are the categories narrowed on purpose; silence labels match any case."""
    from anytalk_rt.train_distill.teacher.viseme import DIPHTHONG_TARGETS

    assert ph.SCORED_OPEN_VOWELS == ph.OPEN_VOWELS - ph.DIPHTHONGS == {"AA", "AE", "AH", "AO"}
    assert ph.SCORED_ROUNDED == ph.ROUNDED - {"AO", "AW"}
    assert set(DIPHTHONG_TARGETS) == ph.DIPHTHONGS
    assert all(ph.is_silence_label(x) for x in ("sil", "SIL", "sp", "SPN", "pau", ""))
    assert not any(ph.is_silence_label(x) for x in ("S", "SH", "P"))

def test_engine_specific_symbols():
    assert ph.to_arpabet("espeak", "tS") == ["CH"]
    assert ph.to_arpabet("espeak", "@L") == ["AH", "L"]
    assert ph.to_arpabet("piper", "aɪ") == ["AY"]
    assert ph.to_arpabet("flite", "pau") == ["sil"]
    assert ph.to_arpabet("pocketsphinx", "SIL") == ["sil"]
    # 'uh' means different vowels in festival's two phone sets.
    assert ph.to_arpabet("festival", "uh") == ["UH"]
    assert ph.to_arpabet("festival_mrpa", "uh") == ["AH"]


def test_unknown_symbols_are_counted_not_fatal():
    seen: Counter = Counter()
    assert ph.to_arpabet("pocketsphinx", "AH1", seen) == ["AH"]  # nearest: stress stripped
    assert ph.to_arpabet("espeak", "§§", seen) == ["sil"]
    assert seen == Counter({"AH1": 1, "§§": 1})
    assert ph.unknown_symbols[("espeak", "§§")] >= 1
    with pytest.raises(KeyError):
        ph.to_arpabet("nope", "a")


def test_finalize_phones_makes_contiguous_cover():
    segs = [("B", 0.1, 0.2), ("AA", 0.25, 0.5), ("P", 0.5, 0.9), ("sil", 0.9, 1.4)]
    out = EB.finalize_phones(segs, 1.2)
    assert out[0] == ("sil", 0.0, 0.1)
    assert ("sil", 0.2, 0.25) in out
    assert out[-1] == ("sil", 0.9, 1.2)  # reported tail past the audio is clipped
    assert all(abs(a[2] - b[1]) < 1e-9 for a, b in zip(out, out[1:]))


def test_resample_has_antialiasing():
    sr = 22050
    t = np.arange(sr) / sr
    tone = np.sin(2 * np.pi * 10000 * t).astype(np.float32)  # above the 8 kHz Nyquist
    y = EB.to_16k(tone, sr)
    assert y.dtype == np.float32 and abs(len(y) - 16000) <= 1
    assert np.sqrt(np.mean(y[200:-200] ** 2)) < 0.02


# --- engines --------------------------------------------------------------------------

@pytest.mark.parametrize("name", E.ENGINE_NAMES)
def test_engine_bob_made_a_map(name):
    eng = _engine(name)
    voices = eng.voices()
    assert voices and len({v.id for v in voices}) == len(voices)
    utt = eng.synthesize("Bob made a map.", voices[0])
    assert EB.check_utterance(utt) == []
    assert 0.6 < utt.duration < 3.0 and utt.sample_rate == 16000
    assert np.abs(utt.audio).max() > 0.05
    labels = [p for p, _, _ in utt.phones]
    assert labels[0] == "sil" and labels[-1] == "sil"
    assert [p for p in labels if p in ph.BILABIAL] == ["B", "B", "M", "M", "P"]
    # The bilabial closure of "map" sits where the audio is quiet-ish vs the vowels.
    assert any(p in ph.OPEN_VOWELS for p in labels)


@pytest.mark.parametrize("name", E.ENGINE_NAMES)
def test_mapping_covers_emitted_symbols(name):
    eng = _engine(name)
    utt = eng.synthesize(COVERAGE_TEXT, eng.voices()[0])
    assert EB.check_utterance(utt) == []
    emitted = set(utt.meta["raw_symbols"])
    table = ph.TABLES[utt.meta.get("phoneset") == "mrpa" and "festival_mrpa" or name]
    assert emitted - set(table) == set(), f"{name} emitted unmapped symbols"
    assert utt.meta["unknown_symbols"] == {}
    covered = {p for p, _, _ in utt.phones}
    assert len(covered & ph.VOWELS) >= 12


def test_espeak_voices_spread_gender_and_settings():
    eng = _engine("espeak")
    voices = eng.voices()
    assert len(voices) > 100
    assert {v.gender for v in voices} >= {"male", "female"}
    assert len({(v.settings["rate"], v.settings["pitch"]) for v in voices}) >= 5
    a = eng.synthesize("Bob made a map.", voices[0])
    b = eng.synthesize("Bob made a map.", voices[0].with_settings(rate=120))
    assert b.duration > a.duration * 1.2  # the rate setting is applied


# --- alignment ------------------------------------------------------------------------

def _matched_start_errors(ref, hyp):
    la, lb = [p for p, _, _ in ref], [p for p, _, _ in hyp]
    sm = difflib.SequenceMatcher(a=la, b=lb, autojunk=False)
    errs = [abs(ref[b.a + k][1] - hyp[b.b + k][1])
            for b in sm.get_matching_blocks() for k in range(b.size)]
    return errs, len(la)


def test_alignment_matches_piper_timings():
    from anytalk_rt.train_distill.teacher.speech.align import align

    piper = _engine("piper")
    text = "Please bring me my blue boots before the movie begins."
    utt = piper.synthesize(text)
    phones = align(utt.audio, text)
    assert phones[0][1] == 0.0 and abs(phones[-1][2] - utt.duration) < 1e-6
    errs, n = _matched_start_errors(utt.phones, phones)
    assert len(errs) >= 0.8 * n
    assert np.median(errs) < 0.05


def test_scan_corpus_reports_bad_files_and_continues(tmp_path):
    from anytalk_rt.train_distill.teacher.speech.align import scan_corpus

    # piper: the neural voice is closest to real speech (formant voices align less well).
    good = "the boy made a map"
    u = _engine("piper").synthesize(good)
    sf.write(tmp_path / "good.wav", u.audio, 16000)
    (tmp_path / "good.txt").write_text(good)
    sf.write(tmp_path / "wrong.wav", u.audio, 16000)
    (tmp_path / "wrong.txt").write_text("hello world")
    sf.write(tmp_path / "oov.wav", u.audio, 16000)
    (tmp_path / "oov.txt").write_text("the boy made a zzqxv")
    (tmp_path / "broken.wav").write_bytes(b"RIFF\x00\x00not a wav at all")
    (tmp_path / "broken.txt").write_text(good)
    sf.write(tmp_path / "notext.wav", u.audio, 16000)
    # LibriSpeech layout in a sub-folder.
    ls = tmp_path / "19" / "198"
    ls.mkdir(parents=True)
    sf.write(ls / "19-198-0001.flac", u.audio, 16000)
    (ls / "19-198.trans.txt").write_text("19-198-0001 THE BOY MADE A MAP\n")

    results = {r.audio_path.split("/")[-1]: r for r in scan_corpus(tmp_path, keep_audio=True)}
    assert results["good.wav"].ok and results["19-198-0001.flac"].ok
    assert EB.check_utterance(results["good.wav"].to_utterance()) == []
    assert results["19-198-0001.flac"].speaker == "19"
    bil = [p for p, _, _ in results["good.wav"].phones if p in ph.BILABIAL]
    assert bil == ["B", "M", "M", "P"]
    assert not results["wrong.wav"].ok and "does not match" in results["wrong.wav"].reason
    assert not results["oov.wav"].ok and "zzqxv" in results["oov.wav"].reason
    assert not results["broken.wav"].ok and "unreadable" in results["broken.wav"].reason
    assert not results["notext.wav"].ok and "no transcript" in results["notext.wav"].reason


def test_align_errors_are_user_errors():
    from anytalk_rt.train_distill.teacher.speech.align import AlignmentError, align, scan_corpus

    with pytest.raises(AlignmentError, match="empty transcript"):
        align(np.zeros(16000, np.float32), "  ")
    with pytest.raises(AnyTalkError, match="not a folder"):
        scan_corpus("/nonexistent/folder")


# --- sentences ------------------------------------------------------------------------

def test_generated_sentences_are_seeded_and_cover_phones():
    from anytalk_rt.train_distill.teacher.speech import sentences as S

    a = S.generate_sentences(60, seed=3)
    assert a == S.generate_sentences(60, seed=3)
    assert a != S.generate_sentences(60, seed=4)
    lex = S.load_lexicon()
    for s in a:
        words = s.rstrip(".").replace(",", "").split()
        assert 3 <= len(words) <= 14
        assert 2.0 <= S.estimate_seconds(S.sentence_phones(words, lex)) <= 12.0
    rep = S.coverage_report(a)
    assert rep["phone_coverage"] == 1.0 and rep["unknown_words"] == 0
    # Greedy picking beats random draws of the same lengths on diphone coverage.
    rand = S.generate_sentences(60, seed=3, candidates=1)
    assert rep["diphones_covered"] > S.coverage_report(rand)["diphones_covered"]


def test_read_text_file(tmp_path):
    from anytalk_rt.train_distill.teacher.speech.sentences import TextFileError, read_text_file

    empty = tmp_path / "empty.txt"
    empty.write_text("\n  \n")
    with pytest.raises(TextFileError, match="empty"):
        read_text_file(empty)
    with pytest.raises(TextFileError, match="not found"):
        read_text_file(tmp_path / "missing.txt")
    f = tmp_path / "text.txt"
    f.write_text("Bob made a zorblaxt map.\n\nqwxzt vrrpt\nThe boy's blue boat.\n")
    res = read_text_file(f)
    assert res.sentences == ["Bob made a map.", "The boy's blue boat."]
    assert res.skipped_words == {1: ["zorblaxt"], 3: ["qwxzt", "vrrpt"]}
    assert res.skipped_lines == [3]
    assert "2 sentences" in res.report()


def test_shared_fixture(utterances):
    assert len({u.engine for u in utterances}) == 2
    for u in utterances:
        assert EB.check_utterance(u) == []
