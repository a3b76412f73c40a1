"""Live latency plan (from the model card), threshold wake-ups of the ring, batched live runs."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.modelcard import ModelCard
from anytalk_rt.runtime.live import LivePipeline, measure_latency
from anytalk_rt.runtime.live_plan import (BLOCK_COST, CALL_COST, algorithmic_latency_ms, latency_budget_ms,
                                          latency_ms_for, plan_cost, plan_live)
from anytalk_rt.runtime.postprocess import PostConfig
from anytalk_rt.runtime.ringbuffer import RingBuffer
from anytalk_rt.runtime.sinks.csv import CsvRecorder
from anytalk_rt.runtime.wav_source import WavSource
from fixtures_live import write_test_wav

OFF = PostConfig(gains={}, smoothing_tau=None, gate=None, blinks=False)
CARD_JSON = Path(__file__).resolve().parents[1] / "anytalk_rt" / "models" / "default.json"


def _card(lookahead_ms: int, frames_per_call: int = 4, body_stride: int = 1) -> ModelCard:
    """The shipped card with another lookahead and body step (the planner reads nothing
    else from it); validated, so the combination is one a graph could have."""
    base = ModelCard.load(CARD_JSON)
    la = lookahead_ms // 10
    card = dataclasses.replace(base, lookahead_ms=float(lookahead_ms), lookahead_frames=la,
                               output_delay_frames=la - body_stride, frames_per_call=frames_per_call,
                               body_stride=body_stride)
    card.validate()
    return card


# The planner minimises wake-ups: one graph call per audio block, with the longest block
# that fits. Held output frames do not wait for the next engine frame, which buys a
# 10 ms longer block in the same latency.
@pytest.mark.parametrize("lookahead,sr,k,sampling,block,res,alg", [
    (60, 48000, 1, "hold", 38.0, "low-delay", 99.29),  # the default model
    (60, 44100, 1, "hold", 38.0, "low-delay", 99.28),
    (60, 16000, 1, "hold", 40.0, "standard", 100.0),  # no resampler: 40 ms blocks fit exactly
    (70, 48000, 1, "hold", 28.0, "low-delay", 99.29),
    (20, 48000, 1, "hold", 18.0, "low-delay", 39.29),  # low latency
    (20, 44100, 1, "hold", 18.0, "low-delay", 39.28),
    (20, 16000, 1, "hold", 20.0, "standard", 40.0),
    (20, 8000, 1, "hold", 17.0, "low-delay", 39.69),  # upsampling 8 kHz: a longer resampler delay
])
def test_plan_from_card(lookahead, sr, k, sampling, block, res, alg):
    card = _card(lookahead)
    plan = plan_live(card, sr)
    assert (plan.frames_per_call, plan.sampling, plan.block_ms, plan.resampler) == (k, sampling, block, res)
    assert plan.algorithmic_ms == pytest.approx(alg, abs=0.01) and plan.fits
    assert plan.budget_ms == latency_budget_ms(card) == min(100.0, 2 * lookahead)
    assert plan.algorithmic_ms == pytest.approx(latency_ms_for(card, sr, k, block, res, sampling))


# A microphone's blocks stay short (MicSource.max_block_ms): there the planner batches
# hops into calls instead.
@pytest.mark.parametrize("lookahead,sr,k,block,res,alg", [
    (60, 48000, 4, 8.0, "low-delay", 99.29),  # the default model
    (60, 44100, 4, 8.0, "low-delay", 99.28),
    (60, 16000, 4, 10.0, "standard", 100.0),
    (20, 48000, 2, 8.0, "low-delay", 39.29),  # low latency: every other hop
])
def test_plan_for_a_microphone(lookahead, sr, k, block, res, alg):
    from anytalk_rt.runtime.mic_source import MicSource
    from anytalk_rt.runtime.wav_source import WavSource

    card = _card(lookahead)
    assert MicSource.max_block_ms == 10.0 and WavSource.max_block_ms == 40.0
    plan = plan_live(card, sr, max_block_ms=MicSource.max_block_ms)
    assert (plan.frames_per_call, plan.sampling, plan.block_ms, plan.resampler) == (k, "hold", block, res)
    assert plan.algorithmic_ms == pytest.approx(alg, abs=0.01) and plan.fits


@pytest.mark.parametrize("lookahead,sr,k,block,res,alg", [
    (60, 48000, 1, 28.0, "low-delay", 99.29),
    (60, 16000, 1, 30.0, "standard", 100.0),
    (70, 48000, 1, 18.0, "low-delay", 99.29),
    (20, 48000, 1, 8.0, "low-delay", 39.29),
    (20, 8000, 1, 7.0, "low-delay", 39.69),
])
def test_plan_with_interpolated_frames(lookahead, sr, k, block, res, alg):
    """``--frame-sampling linear`` keeps interpolation: one engine hop more per frame."""
    card = _card(lookahead)
    plan = plan_live(card, sr, sampling="linear")
    assert (plan.frames_per_call, plan.sampling, plan.block_ms, plan.resampler) == (k, "linear", block, res)
    assert plan.algorithmic_ms == pytest.approx(alg, abs=0.01) and plan.fits
    hop_ms = 1000.0 * card.hop / card.sample_rate
    assert latency_ms_for(card, sr, k, block, res, "linear") == pytest.approx(
        latency_ms_for(card, sr, k, block, res, "hold") + hop_ms)


def test_plan_cost_counts_calls_and_blocks():
    """Graph calls happen at most once per block; short blocks share a call."""
    card = _card(60)
    assert plan_cost(card, 1, 38.0) == pytest.approx((CALL_COST + BLOCK_COST) * 1000 / 38)
    assert plan_cost(card, 4, 8.0) == pytest.approx(CALL_COST * 25 + BLOCK_COST * 125)  # a call per 5 blocks
    assert plan_cost(card, 1, 5.0) == pytest.approx(CALL_COST * 100 + BLOCK_COST * 200)
    # 2 hops per call with 18 ms blocks: a part hop is left after each call, so calls
    # come on most blocks, not every other one
    assert plan_cost(card, 2, 18.0) > (CALL_COST * 0.5 + BLOCK_COST) * 1000 / 18


def test_plan_keeps_given_values_and_reports_misses():
    card = _card(60)
    p = plan_live(card, 48000, frames_per_call=4, sampling="linear")  # does not fit: lowest latency
    assert p.frames_per_call == 4 and not p.fits and p.block_ms == 1.0 and p.resampler == "low-delay"
    p = plan_live(card, 48000, block_ms=5.0, resampler="standard")  # short blocks: batch hops
    assert p.block_ms == 5.0 and p.resampler == "standard" and p.frames_per_call == 4  # 98 ms held
    # the card's frames_per_call is the export's default, not a cap: a 50 ms model spends
    # its spare 10 ms on a fifth hop per call (20 calls a second from a microphone)
    p = plan_live(_card(50, frames_per_call=2), 48000, max_block_ms=10)
    assert (p.frames_per_call, p.block_ms) == (5, 8.0) and p.algorithmic_ms == pytest.approx(99.29, abs=0.01)
    assert plan_live(_card(60, frames_per_call=2), 48000, block_ms=5.0).frames_per_call == 4
    assert "99.3 ms" in plan_live(card, 48000).describe()
    assert "held output frames" in plan_live(card, 48000).describe()
    # fewer wake-ups beat interpolation, which beats the standard resampler
    p = plan_live(card, 48000, frames_per_call=2)
    assert (p.sampling, p.block_ms, p.resampler) == ("hold", 28.0, "low-delay")
    assert p.algorithmic_ms == pytest.approx(99.29, abs=0.01)
    p = plan_live(card, 48000, frames_per_call=1, block_ms=20.0)  # the same cost either way
    assert (p.sampling, p.resampler) == ("linear", "standard")
    with pytest.raises(AnyTalkError, match="frame sampling"):
        plan_live(card, 48000, sampling="nearest")


def test_plan_applies_to_engine_and_source(lowlatency_model, tmp_path):
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "a.wav", 0.5, sr=48000)
    engine, src = StreamingEngine(lowlatency_model), WavSource(wav)
    plan = plan_live(engine.card, src.sample_rate, frames_per_call=1, block_ms=5.0, resampler="low-delay")
    plan.apply(engine, src)
    assert engine.frames_per_call == 1 and engine.resampler == "low-delay" and src.block == 240
    assert algorithmic_latency_ms(engine, src) == pytest.approx(plan.algorithmic_ms)


def test_ring_wakes_reader_only_at_the_mark():
    rb = RingBuffer(10000)
    woke: list[tuple[bool, int]] = []

    def reader():
        woke.append((rb.wait(5.0, 300), rb.available))

    t = threading.Thread(target=reader)
    t.start()
    time.sleep(0.05)
    rb.write(np.zeros(100, np.float32))
    rb.write(np.zeros(100, np.float32))
    time.sleep(0.1)
    assert not woke  # two writes below the mark: no wake-up
    rb.write(np.zeros(100, np.float32))
    t.join(2.0)
    assert woke == [(True, 300)]
    assert rb.read().end == 300
    # wake() ends a wait early (end of input, stop) with False
    t = threading.Thread(target=reader)
    t.start()
    time.sleep(0.05)
    rb.wake()
    t.join(2.0)
    assert woke[-1] == (False, 0)
    assert rb.wait(0.0, 1) is False and rb.wait(0.0, 10 ** 9) is False


@pytest.mark.parametrize("k,block_ms", [(2, 10.0), (1, 5.0), (3, 5.0), (1, 38.0)])
def test_batched_live_run_matches_offline(lowlatency_model, tmp_path, k, block_ms):
    """Any plan (frames per call, block length) sends every frame, equal to offline."""
    from anytalk_rt.arkit import LLF_SHAPE_ORDER
    from anytalk_rt.runtime.audio_io import read_audio, to_mono
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "s.wav", 1.2, sr=48000)
    engine = StreamingEngine(lowlatency_model, frames_per_call=k)
    src = WavSource(wav, speed=0, block_ms=block_ms)
    rec = tmp_path / "rec.csv"
    stats = LivePipeline(src, engine, [CsvRecorder(str(rec), 60)], fps=60, post=OFF).run()
    n = int(np.ceil(1.2 * 60))
    assert stats.error is None and stats.frames == n and stats.drift_frames() == 0
    audio, sr = read_audio(wav)
    _, weights, _ = StreamingEngine(lowlatency_model).convert(to_mono(audio), sr, 60)
    rows = [line.split(",") for line in rec.read_text().splitlines()[1:]]
    live = np.array([[float(v) for v in r[2:54]] for r in rows])
    order = [list(engine.card.shape_names).index(nm) for nm in LLF_SHAPE_ORDER]
    np.testing.assert_allclose(live, weights[:, order], atol=2e-5)


def test_held_live_run_sends_the_latest_engine_frame(lowlatency_model, tmp_path):
    """Held frames (the default plan's): every frame is sent, each equal to the offline
    100 Hz engine frame at or before its time."""
    from anytalk_rt.arkit import LLF_SHAPE_ORDER
    from anytalk_rt.runtime.audio_io import read_audio, to_mono
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "h.wav", 1.2, sr=48000)
    engine = StreamingEngine(lowlatency_model, frames_per_call=1)
    src = WavSource(wav, speed=0, block_ms=38.0)
    rec = tmp_path / "rec.csv"
    stats = LivePipeline(src, engine, [CsvRecorder(str(rec), 60)], fps=60, post=OFF, sampling="hold").run()
    n = int(np.ceil(1.2 * 60))
    assert stats.error is None and stats.frames == n and stats.drift_frames() == 0
    audio, sr = read_audio(wav)
    offline = StreamingEngine(lowlatency_model).frames(to_mono(audio), sr)
    rows = [line.split(",") for line in rec.read_text().splitlines()[1:]]
    live = np.array([[float(v) for v in r[2:54]] for r in rows])
    order = [list(engine.card.shape_names).index(nm) for nm in LLF_SHAPE_ORDER]
    held = np.minimum(np.floor(np.arange(n) * 100 / 60 + 1e-6).astype(int), len(offline.weights) - 1)
    np.testing.assert_allclose(live, offline.weights[held][:, order], atol=2e-5)

    # A length whose last engine frame covers a 60 fps frame past the end: still
    # ceil(duration x fps) frames, as wav2csv writes.
    n_samples = 23120  # 0.48167 s: 49 engine frames reach 0.49 s, 28.9 -> 29 output frames
    short = write_test_wav(tmp_path / "short.wav", (n_samples + 0.5) / 48000, sr=48000)
    assert read_audio(short)[0].shape[0] == n_samples
    for k, block_ms in ((1, 38.0), (4, 8.0)):
        stats = LivePipeline(WavSource(short, speed=0, block_ms=block_ms),
                             StreamingEngine(lowlatency_model, frames_per_call=k), [], fps=60, post=OFF,
                             sampling="hold").run()
        assert stats.frames == int(np.ceil(n_samples / 48000 * 60)) == 29


def test_real_time_latency_stays_within_the_plan(lowlatency_model, tmp_path):
    """Real-time run with 5 ms blocks: measured latency tracks the algorithmic bound
    (the median below it; generous p99 margin for a loaded machine)."""
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "m.wav", 1.5, sr=48000)
    engine, src = StreamingEngine(lowlatency_model), WavSource(wav)
    plan_live(engine.card, src.sample_rate, frames_per_call=1, block_ms=5.0).apply(engine, src)
    out = measure_latency(src, engine, fps=60)
    assert out["measured_frames"] == out["frames"] == 90
    assert out["p50_ms"] <= out["algorithmic_ms"] + 5
    assert out["p99_ms"] < out["algorithmic_ms"] + 100
    # The receiver is a child process: its CPU is reported apart, never in cpu_percent.
    assert out["cpu_percent_probe"] >= 0 and out["cpu_percent_runtime"] == out["cpu_percent"]


def test_held_frames_latency_counts_from_the_pose_shown(lowlatency_model, tmp_path):
    """With held frames latency is measured from the sample whose pose is shown (up to a
    hop before the frame's time), so the default plan's bound is still checked honestly."""
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "m.wav", 1.5, sr=48000)
    engine, src = StreamingEngine(lowlatency_model), WavSource(wav)
    plan = plan_live(engine.card, src.sample_rate, frames_per_call=2, block_ms=5.0, sampling="hold")
    plan.apply(engine, src)
    out = measure_latency(src, engine, fps=60, sampling=plan.sampling)
    assert out["algorithmic_ms"] == pytest.approx(plan.algorithmic_ms, abs=0.01)
    assert out["measured_frames"] == out["frames"] == 90
    # The engine frame is out (lookahead + block + batching) after its pose's sample; a
    # measurement from the nominal frame time would read up to 6.7 ms less.
    assert out["p50_ms"] >= engine.card.lookahead_ms
    assert out["p50_ms"] <= out["algorithmic_ms"] + 5
    assert out["p99_ms"] < out["algorithmic_ms"] + 100


def test_cli_live_prints_the_plan(exported_model, tmp_path):
    wav = write_test_wav(tmp_path / "c.wav", 0.5, sr=48000)
    p = subprocess.run([sys.executable, "-m", "anytalk_rt", "live", "--input-wav", str(wav), "--speed", "0",
                        "--model", str(exported_model), "--frames-per-call", "2", "--block-ms", "5",
                        "--osc", "127.0.0.1:9", "--json"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    # 2 hops fit with interpolated frames, which the planner prefers for a given K
    assert "2 frame(s) per call, 5 ms blocks" in p.stderr and "interpolated output frames" in p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 30
    bad = subprocess.run([sys.executable, "-m", "anytalk_rt", "live", "--input-wav", str(wav),
                          "--model", str(exported_model), "--block-ms", "0"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("error:")
    lin = subprocess.run([sys.executable, "-m", "anytalk_rt", "live", "--input-wav", str(wav), "--speed", "0",
                          "--model", str(exported_model), "--frame-sampling", "hold",
                          "--osc", "127.0.0.1:9", "--json"], capture_output=True, text=True, timeout=60)
    assert lin.returncode == 0, lin.stderr
    assert "held output frames" in lin.stderr and json.loads(lin.stdout.strip().splitlines()[-1])["frames"] == 30


# ---------------------------------------------------------------- blocks on the call grid
def test_blocks_align_only_in_whole_hops_that_divide_the_call():
    from anytalk_rt.runtime.live_plan import blocks_align, hop_input_samples

    card = _card(50)
    assert hop_input_samples(card, 48000) == 480 and hop_input_samples(card, 22050) is None
    assert blocks_align(card, 48000, 5, 10.0) and blocks_align(card, 44100, 5, 10.0)
    assert blocks_align(card, 48000, 4, 20.0) and blocks_align(card, 16000, 6, 30.0)
    assert not blocks_align(card, 48000, 5, 8.0)  # 8 ms blocks straddle hops
    assert not blocks_align(card, 48000, 5, 20.0)  # 2-hop blocks, 5-hop calls: the grid drifts
    assert not blocks_align(card, 22050, 5, 10.0)  # 220.5 samples per hop


def test_a_microphone_plan_on_the_call_grid_drops_the_block_wait():
    card = _card(50)
    old = plan_live(card, 48000, max_block_ms=10)
    new = plan_live(card, 48000, max_block_ms=10, can_align=True)
    assert (old.frames_per_call, old.block_ms, old.aligned) == (5, 8.0, False)
    assert (new.frames_per_call, new.block_ms, new.aligned, new.resampler) == (5, 10.0, True, "standard")
    # lookahead + 4 hops + the standard resampler's 3.2 ms: no block term
    assert new.algorithmic_ms == pytest.approx(latency_ms_for(card, 48000, 5, 10.0, "standard", "hold",
                                                             aligned=True))
    assert new.algorithmic_ms == pytest.approx(
        latency_ms_for(card, 48000, 5, 10.0, "standard", "hold") - 10.0)
    assert new.algorithmic_ms < old.algorithmic_ms <= 100.0
    assert plan_cost(card, 5, 10.0) < plan_cost(card, 5, 8.0)  # 100 blocks a second, not 125
    assert "on the call grid" in new.describe()
    # 22.05 kHz has no whole-sample hop: the old plan
    assert not plan_live(card, 22050, max_block_ms=10, can_align=True).aligned


def _block_ends(src: WavSource) -> list[int]:
    ring = src.ring
    return [ring._stamp_end[k] for k in range(ring._stamps)]


def test_a_file_source_ends_its_blocks_on_the_grid(tmp_path):
    wav = write_test_wav(tmp_path / "g.wav", 0.3, sr=48000)  # 14400 samples
    src = WavSource(wav, speed=0)
    src.set_block_ms(10.0, phase=149)
    assert src.block_phase == 149
    src.start()
    src._thread.join(5.0)  # speed 0 and a ring that holds the whole file: no reader needed
    assert src.finished
    ends = _block_ends(src)
    assert ends[0] == 149 and ends[-1] == 14400
    assert all(e % 480 == 149 for e in ends[:-1]) and sorted(ends) == ends
    with pytest.raises(AnyTalkError, match="grid"):  # a pipe cannot keep a grid
        from anytalk_rt.runtime.stdin_source import StdinSource

        StdinSource(16000, stream=open(wav, "rb")).set_block_ms(10.0, phase=3)


def test_a_microphone_drops_the_head_of_its_first_block_to_reach_the_grid():
    from anytalk_rt.runtime.mic_source import MicSource

    mic = MicSource.__new__(MicSource)  # the callback and the grid arithmetic, no device
    mic.channels, mic.ring, mic.status_flags = 1, RingBuffer(48000), 0
    mic.block, mic.block_phase = 480, 149
    mic._drop = mic.block - mic._samples_to_grid(mic.ring.total_written)
    assert mic._drop == 480 - 149
    block = np.arange(480, dtype=np.float32)
    for _ in range(3):
        mic._callback(memoryview(block).cast("B"), 480, None, 0)
    assert _block_ends(mic) == [149, 149 + 480, 149 + 960]
    np.testing.assert_array_equal(mic.ring.read(max_samples=149).samples[:, 0], block[480 - 149:])
    # after a reconnect the grid is kept from the ring's total on
    mic._drop = mic.block - mic._samples_to_grid(mic.ring.total_written)
    assert mic._drop == 0


def test_a_live_run_on_the_grid_calls_the_graph_once_per_call_and_matches_the_old_blocks(
        lowlatency_model, tmp_path):
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "s.wav", 1.0, sr=48000)
    out = {}
    for aligned in (False, True):  # paced in real time, as a microphone delivers
        engine, src = StreamingEngine(lowlatency_model), WavSource(wav)
        plan = plan_live(engine.card, 48000, frames_per_call=3, block_ms=10.0 if aligned else 8.0,
                         sampling="hold", can_align=True)
        assert plan.aligned == aligned
        plan.apply(engine, src)
        pushes = []
        push = engine.push

        def counted(x, sr, push=push, engine=engine, pushes=pushes):
            r = push(x, sr)
            pushes.append(engine.samples_needed(sr))  # what the next call still needs
            return r

        engine.push = counted
        frames = []
        LivePipeline(src, engine, [], fps=60, post=OFF, sampling="hold",
                     on_frame=lambda f, t: frames.append(f.weights.copy())).run()
        out[aligned] = (np.array(frames), pushes)
    # On the grid every read ends exactly where a call's audio is complete: the next call
    # needs a whole call (3 hops of 480 input samples), however many blocks a read held.
    assert len(out[True][1]) > 10 and set(out[True][1][:-1]) == {3 * 480}
    assert len(set(out[False][1])) > 1  # 8 ms blocks end anywhere in a hop
    np.testing.assert_allclose(out[True][0], out[False][0], atol=1e-6)  # blocks change no frame


@pytest.mark.parametrize("sr,max_block,align,k,block,sampling,alg", [
    (48000, 10, True, 3, 10.0, "linear", 83.17),  # a 48 kHz microphone on the call grid
    (22050, 10, False, 3, 10.0, "linear", 93.2),  # no whole-sample hop: the block counts
    (48000, 40, True, 3, 30.0, "linear", 83.17),  # a file: one 30 ms block per call
])
def test_plan_for_a_body_of_three_hops(sr, max_block, align, k, block, sampling, alg):
    """The shipped default's layout (70 ms lookahead, body once per 3 hops): calls take whole
    body steps, and a call's batching costs only the hops beyond its first step."""
    card = _card(70, frames_per_call=6, body_stride=3)
    plan = plan_live(card, sr, max_block_ms=max_block, can_align=align)
    assert (plan.frames_per_call, plan.block_ms, plan.sampling) == (k, block, sampling)
    assert plan.algorithmic_ms == pytest.approx(alg, abs=0.05) and plan.fits
    assert latency_ms_for(card, sr, 6, 10.0, "standard", "hold") == pytest.approx(
        latency_ms_for(card, sr, 3, 10.0, "standard", "hold") + 30.0)
    with pytest.raises(AnyTalkError, match="multiple of 3"):
        plan_live(card, sr, frames_per_call=4)
