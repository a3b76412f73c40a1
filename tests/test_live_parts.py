"""The live loop's CPU breakdown per part (``bench live``): PartTimer and a real run."""
from __future__ import annotations

import time

import pytest

from anytalk_rt.runtime.live import LivePipeline
from anytalk_rt.runtime.live_parts import CAPTURE, INFERENCE, PARTS, POST, PartTimer
from anytalk_rt.runtime.postprocess import PostConfig
from anytalk_rt.runtime.wav_source import WavSource
from fixtures_live import write_test_wav


def _busy(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_part_timer_splits_a_burst_by_wall_time_and_leaves_the_rest_to_wakeups(monkeypatch):
    """On fake clocks (a loaded machine's preemption made the wall/CPU ratio of real busy
    loops vary): 80 ms of thread CPU over a burst of 20 + 60 ms wall splits 1 : 3."""
    from anytalk_rt.runtime import live_parts

    wall = iter([0, 20_000_000, 80_000_000])  # begin, mark(CAPTURE), mark(INFERENCE)
    cpu = iter([5_000_000, 85_000_000])  # begin, end
    monkeypatch.setattr(live_parts.time, "perf_counter_ns", lambda: next(wall))
    monkeypatch.setattr(live_parts.time, "thread_time_ns", lambda: next(cpu))
    pt = PartTimer()
    pt.begin()
    pt.mark(CAPTURE)
    pt.mark(INFERENCE)
    pt.end()
    monkeypatch.undo()
    assert sum(pt.cpu_ns) == 80_000_000
    assert pt.cpu_ns[CAPTURE] == 20_000_000 and pt.cpu_ns[INFERENCE] == 60_000_000
    assert pt.cpu_ns[POST] == 0 and pt.bursts == 1
    pct = pt.percent(thread_cpu_s=0.09, wall_s=1.0)
    assert list(pct) == [*PARTS, "wakeups"]
    assert pct["wakeups"] == pytest.approx(1.0, abs=1e-9)  # 10 ms of 1 s outside the burst
    assert pct["inference"] == pytest.approx(6.0, abs=1e-9)


def test_part_timer_on_real_clocks_charges_the_busy_part():
    pt = PartTimer()
    pt.begin()
    _busy(0.03)
    pt.mark(INFERENCE)
    pt.end()
    assert pt.cpu_ns[INFERENCE] == sum(pt.cpu_ns) >= 25_000_000


def test_a_timed_pipeline_charges_every_part_and_sends_the_same_frames(lowlatency_model, tmp_path):
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "a.wav", 1.0, sr=48000)
    # No gate, and the last frame left out: both depend on how the run's last blocks fell
    # (on main too, timed or not: the stream's final frame varies between untimed runs).
    post = PostConfig(gate=None)
    got = {}
    for timed in (False, True):
        frames = []
        parts = PartTimer() if timed else None
        pipe = LivePipeline(WavSource(wav, speed=10), StreamingEngine(lowlatency_model), [],
                            post=post, warn=lambda m: None, parts=parts,
                            on_frame=lambda fr, sent, out=frames: out.append(fr.weights.tobytes()))
        stats = pipe.run()
        got[timed] = frames
    assert stats.frames == 60 and got[True][:-1] == got[False][:-1]
    assert parts.bursts >= 2
    pct = parts.percent(stats.inference_cpu_s, stats.wall_seconds())
    for name in ("capture", "resample", "inference", "post", "other"):
        assert pct[name] > 0, name
    assert sum(pct.values()) == pytest.approx(100 * stats.inference_cpu_s / stats.wall_seconds(), rel=0.02)
