"""Live post-processing: gains, silence gate hysteresis, closure-safe smoothing, blinks."""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.filters import blink_ramp
from anytalk_rt.runtime.postprocess import (BlinkGenerator, ClosureSmoother, GateConfig, LevelMeter,
                                            PostConfig, PostProcessor, SilenceGate, gain_vector,
                                            parse_gains, rms_db)

J = ARKIT_52.index
FPS = 60.0
DT = 1.0 / FPS


def test_gains_parse_and_apply_by_group():
    g = parse_gains(["jaw=1.5", "smile=0", "all=2"])
    vec = gain_vector(list(ARKIT_52), g)
    assert vec[J("jawOpen")] == pytest.approx(3.0)
    assert vec[J("mouthSmileLeft")] == 0 and vec[J("cheekSquintRight")] == 0
    assert vec[J("mouthClose")] == pytest.approx(2.0)
    for bad in (["jaw"], ["teeth=1"], ["jaw=x"], ["jaw=-1"]):
        with pytest.raises(AnyTalkError):
            parse_gains(bad)


def _run_gate(levels, gate=None):
    gate = gate or SilenceGate(GateConfig())
    gains = [gate.step(lv, DT) for lv in levels]
    return gate, np.array(gains)


def test_gate_hysteresis_open_hold_close():
    quiet, speech, between = -80.0, -20.0, -50.0
    levels = [quiet] * 30 + [speech] * 60 + [between] * 60 + [quiet] * 60
    gate, gains = _run_gate(levels)
    assert gains[29] == 0  # silence at start: neutral
    assert gains[31] > 0 and gains[40] == pytest.approx(1.0)  # opens at once, fades in (attack)
    assert np.all(gains[90:150] == 1.0)  # levels between the thresholds keep it open
    hold_frames = int(round(GateConfig().hold * FPS))
    assert gains[150 + hold_frames - 2] == 1.0  # still open during the hold time
    assert gains[-1] == 0.0  # then relaxes to neutral
    assert gate.transitions == 2


def test_gate_short_pauses_do_not_close_and_noise_does_not_chatter():
    rng = np.random.default_rng(0)
    # Speech with 100 ms pauses (shorter than the 200 ms hold): one opening, no closing.
    levels = []
    for _ in range(8):
        levels += [-20.0] * 30 + [-75.0] * 6
    gate, _ = _run_gate(levels)
    assert gate.transitions == 1 and gate.is_open
    # Room noise hovering around -50 dB, right between the thresholds, for 10 s.
    noise = rng.normal(-50.0, 1.5, int(10 * FPS))
    gate, gains = _run_gate(noise)
    assert gate.transitions <= 1
    naive_flips = int(np.sum(np.diff((noise > -50.0).astype(int)) != 0))
    assert naive_flips > 100  # a single threshold would have chattered


def test_gate_relaxes_mouth_to_neutral_but_blinks_continue():
    post = PostProcessor(list(ARKIT_52), PostConfig(smoothing_tau=None, blinks=True, blink_seed=1,
                                                    blink_interval=(0.5, 0.5)))
    w = np.zeros(52, np.float32)
    w[J("jawOpen")] = 0.8
    outs = [post.process(i * DT, w, level_db=-90.0) for i in range(int(2 * FPS))]
    jaw = np.array([o[J("jawOpen")] for o in outs])
    blink = np.array([o[J("eyeBlinkLeft")] for o in outs])
    assert np.all(jaw == 0)  # silent input: no mouth movement at all
    assert blink.max() > 0.9  # but the avatar still blinks


def test_level_meter_sine_level():
    sr = 16000
    t = np.arange(sr) / sr
    x = 0.1 * np.sin(2 * np.pi * 440 * t)
    m = LevelMeter(sr)
    for k in range(0, len(x), 333):  # odd chunking
        m.push(x[k:k + 333])
    assert m.level(0.2, 0.5) == pytest.approx(-23.0, abs=0.2)
    assert rms_db(x) == pytest.approx(-23.0, abs=0.05)
    assert rms_db(np.zeros(10)) == -120.0


def test_level_meter_same_levels_whatever_the_chunking():
    """Live reads span several hops and start anywhere in one: the per-hop levels must
    not depend on how the stream was cut (including silence at the -120 dB floor)."""
    rng = np.random.default_rng(3)
    sr = 48000
    x = (0.05 * rng.standard_normal(sr)).astype(np.float32)
    x[10000:20000] = 0.0
    whole = LevelMeter(sr)
    whole.push(x)
    for size in (1, 7, 480, 1440, 1441, 5000):
        m = LevelMeter(sr)
        for k in range(0, len(x), size):
            m.push(x[k:k + size])
        assert len(m._levels) == len(whole._levels) == len(x) // m.hop
        np.testing.assert_allclose(m._levels, whole._levels, atol=1e-6)
    assert min(whole._levels) == pytest.approx(-120.0)
    assert whole.latest == whole._levels[-1]


def _closure_signal(closure_s=0.06, fps=FPS):
    n = int(1.0 * fps)
    jaw = np.full(n, 0.5, np.float32)
    a = int(0.5 * fps)
    b = a + int(round(closure_s * fps))
    jaw[a:b] = 0.0
    return jaw, a, b


def test_smoothing_keeps_a_60ms_closure_closed():
    jaw, a, b = _closure_signal()
    sm = ClosureSmoother(list(ARKIT_52), tau=0.03)
    out = []
    for v in jaw:
        w = np.zeros(52, np.float32)
        w[J("jawOpen")] = v
        out.append(sm.step(w, DT)[J("jawOpen")])
    out = np.array(out)
    assert out[a:b].max() <= 0.01  # fully closed for the whole closure
    assert 0.0 < out[b] < 0.45  # the reopening is smoothed, not instant
    # The same signal on a shape without the closure rule is blurred: it never closes.
    plain = ClosureSmoother(["mouthSmileLeft"], tau=0.03)
    blurred = np.array([plain.step(np.array([v], np.float32), DT)[0] for v in jaw])
    assert blurred[a:b].min() > 0.05


def test_smoothing_seals_lips_at_once():
    sm = ClosureSmoother(list(ARKIT_52), tau=0.05)
    w = np.zeros(52, np.float32)
    w[J("jawOpen")] = 0.3
    sm.step(w, DT)
    w2 = w.copy()
    w2[J("mouthClose")] = 0.3  # bilabial closure: mouthClose cancels the jaw
    out = sm.step(w2, DT)
    assert out[J("mouthClose")] == pytest.approx(0.3)
    w3 = w.copy()
    w3[J("mouthSmileLeft")] = 1.0
    assert sm.step(w3, DT)[J("mouthSmileLeft")] < 0.5  # ordinary shapes are smoothed


def test_blink_ramp_is_the_papers_triangle():
    gen = BlinkGenerator(seed=7, interval=(2.0, 6.0), duration=0.3, peak=1.0)
    t = np.arange(0, 20, 0.001)
    v = np.array([gen.value(x) for x in t])
    starts = np.flatnonzero((v[1:] > 0) & (v[:-1] == 0))
    assert len(starts) >= 3
    s = t[starts[0]]
    assert 2.0 <= s <= 6.0
    seg = (t >= s - 0.001) & (t < s + 0.3)
    np.testing.assert_allclose(v[seg], blink_ramp(t[seg], s, 0.3), atol=0.005)
    assert v.max() == pytest.approx(0.5, abs=0.01)  # the formula's apex at s + d/2
    gaps = np.diff(t[starts])
    assert np.all(gaps >= 2.0 + 0.3 - 0.01) and np.all(gaps <= 6.0 + 0.3 + 0.01)
    # the live path's scalar form is the same triangle, edges included
    for x in (s - 0.01, s, s + 0.1, s + 0.15, s + 0.2, s + 0.3, s + 0.31):
        assert blink_ramp(float(x), s, 0.3) == pytest.approx(float(blink_ramp(np.array([x]), s, 0.3)[0]))
    again = BlinkGenerator(seed=7, interval=(2.0, 6.0), duration=0.3, peak=1.0)
    np.testing.assert_array_equal(v, [again.value(x) for x in t])  # seeded
    full = BlinkGenerator(seed=7, interval=(2.0, 6.0), duration=0.3, peak=2.0)
    assert max(full.value(x) for x in t) == pytest.approx(1.0, abs=0.01)
    with pytest.raises(AnyTalkError):
        BlinkGenerator(interval=(3.0, 1.0))


def test_gate_config_validation():
    with pytest.raises(AnyTalkError):
        SilenceGate(GateConfig(open_db=-60, close_db=-40))
