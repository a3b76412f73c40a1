"""Viseme model and phonetic checks: closure on P/B/M, opening on vowels, neutral silence."""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.train_distill.teacher import metrics as M
from anytalk_rt.train_distill.teacher.speech.phones import SCORED_OPEN_VOWELS
from anytalk_rt.train_distill.teacher.viseme import VisemeModel

J = ARKIT_52.index("jawOpen")
C = ARKIT_52.index("mouthClose")


@pytest.fixture(scope="module")
def rig():
    from anytalk_rt.rig_io import load_rig

    return load_rig("builtin")


def _seq(spec: str, start: float = 0.3, tail: float = 0.4):
    """'M:80 AA:120 ...' -> phone segments after a leading silence, plus total duration."""
    phones, t = [("sil", 0.0, start)], start
    for tok in spec.split():
        p, ms = tok.split(":")
        phones.append((p, t, t + int(ms) / 1000))
        t += int(ms) / 1000
    phones.append(("sil", t, t + tail))
    return phones, t + tail


def _gap(rig, w):
    return M.inner_lip_gap(M.rig_landmarks(rig), w) / M.jaw_gap(rig)


def test_bilabial_seal_anticipation_and_smoothness(rig):
    phones, dur = _seq("HH:60 AA:140 M:90 AA:130 P:70 UW:150 B:60 AE:120 T:70")
    n = int(np.ceil(dur * 100))
    audio = np.zeros(int(dur * 16000), np.float32)
    w = VisemeModel().animate(phones, audio, n, variety="clip-a")
    assert w.shape == (n, 52) and w.dtype == np.float32 and w.min() >= 0 and w.max() <= 1
    g = _gap(rig, w)
    t = np.arange(n) / 100
    for p, s, e in phones:
        if p in "M P B".split():
            inside = (t >= s) & (t <= e)
            assert g[inside].max() <= M.CLOSED_FRACTION, (p, g[inside].max())  # sealed throughout
            # mouthClose is tied to the jaw: it cancels it (≈ jawOpen on facecap)
            k = int(round(0.5 * (s + e) * 100))
            assert w[k, C] == pytest.approx(w[k, J], abs=0.03) and w[k, J] > 0.02
        if p in SCORED_OPEN_VOWELS:
            k = int(round(0.5 * (s + e) * 100))
            assert g[k] >= M.OPEN_FRACTION, (p, g[k])
    # anticipation: 30 ms before each closure the lips are already closing, compared with the
    # same utterance where the bilabials are replaced by N (tongue closure, lips free)
    alt = [("N" if p in ("M", "P", "B") else p, s, e) for p, s, e in phones]
    g_alt = _gap(rig, VisemeModel().animate(alt, audio, n, variety="clip-a"))
    for p, s, e in phones:
        if p in ("M", "P", "B"):
            k = int(round((s - 0.03) * 100))
            assert g[k] < 0.8 * g_alt[k], (p, g[k], g_alt[k])
    # no snapping: frame-to-frame steps stay small (100 fps)
    assert np.abs(np.diff(w, axis=0)).max() < 0.12
    # silence -> exactly neutral away from speech
    assert np.all(w[t < 0.2] == 0) and np.all(w[t > dur - 0.3] == 0)


def test_rounding_spread_and_variety(rig):
    rl = M.rig_landmarks(rig)
    phones, dur = _seq("S:80 T:60 R:60 UW:160 D:60 IY:160 T:60")
    n = int(np.ceil(dur * 100))
    w = VisemeModel().animate(phones, None, n)
    width = M.mouth_width(rl, w)
    mid = {p: int(round(0.5 * (s + e) * 100)) for p, s, e in phones}
    assert width[mid["UW"]] < 0.85 < 1.0 < width[mid["IY"]]
    # rounding is anticipated across the preceding consonants (S T R) ...
    pk = ARKIT_52.index("mouthPucker")
    assert w[mid["R"], pk] > 0.1
    # ... and variety depends only on the clip id
    a = VisemeModel().animate(phones, None, n, variety="x-1")
    b = VisemeModel().animate(phones, None, n, variety="x-1")
    c = VisemeModel().animate(phones, None, n, variety="x-2")
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.01


def test_loudness_scales_the_jaw():
    phones, dur = _seq("AA:150 T:60 AA:150")
    n = int(np.ceil(dur * 100))
    sr = 16000
    audio = np.zeros(int(dur * sr), np.float32)
    s1, e1 = phones[1][1], phones[1][2]
    s2, e2 = phones[3][1], phones[3][2]
    tt = np.arange(len(audio)) / sr
    audio[(tt >= s1) & (tt < e1)] = 0.05 * np.sin(2 * np.pi * 150 * tt[(tt >= s1) & (tt < e1)])
    audio[(tt >= s2) & (tt < e2)] = 0.4 * np.sin(2 * np.pi * 150 * tt[(tt >= s2) & (tt < e2)])
    w = VisemeModel().animate(phones, audio, n)
    k1, k2 = int(round(50 * (s1 + e1))), int(round(50 * (s2 + e2)))
    assert w[k2, J] > w[k1, J] * 1.2


def test_metrics_on_other_rig_and_failures(rig):
    """The checks see a mouth that never closes / never opens, on a renamed, reordered rig."""
    from anytalk_rt.rig import Rig

    order = list(reversed(range(52)))
    names = [n.replace("Left", "_L").replace("Right", "_R") for n in np.array(ARKIT_52)[order]]
    other = Rig(rig.neutral, rig.deltas[order], names, rig.faces, rig.landmark_vertices, rig_id="x")
    phones, dur = _seq("M:90 AA:140 P:80 AA:140", tail=0.5)
    n = int(np.ceil(dur * 100))
    good = VisemeModel().animate(phones, None, n)
    r = M.phonetic_report(good, ARKIT_52, phones, 100, other)
    assert r["closure"] == {**r["closure"], "n": 2, "pass": 2}
    assert r["opening"]["pass"] == 2 and r["silence"]["fraction"] == 1.0
    frozen = np.zeros_like(good)
    frozen[:, J] = 0.4  # mouth always open: no closure, no stillness-closed silence
    r = M.phonetic_report(frozen, ARKIT_52, phones, 100, other, reference=good)
    assert r["closure"]["pass"] == 0 and r["opening"]["pass"] == 2 and r["silence"]["pass"] == 0
    noisy = good + np.random.default_rng(0).uniform(0, 0.05, good.shape).astype(np.float32)
    r2 = M.phonetic_report(noisy, ARKIT_52, phones, 100, rig, reference=good)
    assert r2["jerk"]["relative_to_reference"] > 2
    merged = M.merge_reports([r, r2])
    assert merged["closure"]["n"] == 4 and merged["closure"]["pass"] == r2["closure"]["pass"]


def test_teacher_set_checks_per_engine(tiny_teacher_set, rig):
    """On real TTS clips from >= 2 engines: closed on P/B/M, open on vowels, neutral silence."""
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ts = TeacherSet(tiny_teacher_set)
    by_engine: dict[str, list] = {}
    for c in ts.clips():
        rep = M.phonetic_report(c.weights, ts.shape_names, c.phones, c.fps, rig)
        by_engine.setdefault(c.meta["engine"], []).append(rep)
        t = np.arange(c.n_frames) / c.fps
        for p, s, e in c.phones:  # deep inside long pauses the face is exactly neutral
            if p == "sil" and e - s >= 0.3:
                deep = (t > s + 0.1) & (t < e - 0.1)
                assert np.all(c.weights[deep] == 0), c.clip_id
    if len(by_engine) < 2:
        pytest.skip("needs two TTS engines")
    for eng, reps in by_engine.items():
        r = M.merge_reports(reps)
        assert r["closure"]["n"] >= 5 and r["closure"]["fraction"] >= 0.95, (eng, r["closure"])
        assert r["opening"]["n"] >= 5 and r["opening"]["fraction"] >= 0.95, (eng, r["opening"])
        assert r["silence"]["n"] > 0 and r["silence"]["fraction"] >= 0.95, (eng, r["silence"])
