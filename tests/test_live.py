"""Live pipeline: ring buffer, frame clock, sources, end-to-end runs, real capture."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.runtime.frame_clock import FrameResampler
from anytalk_rt.runtime.live import LivePipeline, measure_latency
from anytalk_rt.runtime.postprocess import PostConfig
from anytalk_rt.runtime.ringbuffer import RingBuffer
from anytalk_rt.runtime.sinks.csv import CsvRecorder
from anytalk_rt.runtime.sinks.vmc import VmcSink
from anytalk_rt.runtime.stdin_source import StdinSource
from anytalk_rt.runtime.wav_source import WavSource
from fixtures_live import free_udp_port, write_test_wav

OFF = PostConfig(gains={}, smoothing_tau=None, gate=None, blinks=False)


def test_ring_buffer_wraps_and_counts_overruns():
    rb = RingBuffer(100, channels=2)
    x = np.arange(140, dtype=np.float32).reshape(70, 2)
    rb.write(x[:50], wall=1.0)
    rb.write(x[50:], wall=2.0)
    blk = rb.read(30)
    np.testing.assert_array_equal(blk.samples, x[:30])
    assert blk.start == 0 and blk.wall_end == 1.0
    blk = rb.read()
    np.testing.assert_array_equal(blk.samples, x[30:])
    assert blk.wall_end == 2.0 and rb.read() is None
    big = np.ones((250, 2), np.float32)  # writer laps the reader: oldest audio is lost, counted
    rb.write(big[:120], wall=3.0)
    rb.write(big[120:], wall=4.0)
    blk = rb.read()
    assert len(blk.samples) == 100 and rb.overrun_samples == 150
    assert blk.end == rb.total_written


def test_frame_resampler_interpolates_on_audio_time_without_skipping():
    times = np.arange(200) / 100.0
    ramp = np.stack([times, 1 - times], axis=1).astype(np.float32)
    out = []
    fr = FrameResampler(60)
    for a in range(0, 200, 7):  # any chunking
        out += fr.feed(times[a:a + 7], ramp[a:a + 7])
    idx = [j for j, _, _, _ in out]
    assert idx == list(range(len(idx))) and len(idx) == int(1.99 * 60) + 1
    t = np.array([tj for _, tj, _, _ in out])
    np.testing.assert_allclose(t, np.arange(len(idx)) / 60)
    np.testing.assert_allclose(np.stack([w for _, _, w, _ in out])[:, 0], t, atol=1e-6)
    assert all(pose == tj for _, tj, _, pose in out)  # interpolated: the pose is the frame's time


def test_frame_resampler_hold_sends_each_frame_with_the_latest_engine_frame():
    """Held frames: no index skipped, each takes the latest engine frame at or before its
    time (at most one engine hop older), and goes out with that engine frame, not the next."""
    step = 0.01
    times = np.arange(200) * step
    ramp = np.stack([times, 1 - times], axis=1).astype(np.float32)
    fr = FrameResampler(60, "hold", step=step)
    out, due_with = [], []
    for i in range(200):  # one engine frame at a time, as a live run may deliver them
        got = fr.feed(times[i:i + 1], ramp[i:i + 1])
        out += got
        due_with += [i] * len(got)
    idx = [j for j, _, _, _ in out]
    assert idx == list(range(len(idx))) and len(idx) == int(2.0 * 60)  # frames up to 1.99 + step
    t = np.array([tj for _, tj, _, _ in out])
    pose = np.array([p for _, _, _, p in out])
    np.testing.assert_allclose(t, np.arange(len(idx)) / 60)
    np.testing.assert_allclose(pose, np.floor(t / step + 1e-6) * step, atol=1e-9)
    assert np.all(t - pose >= -1e-9) and np.all(t - pose < step)
    np.testing.assert_allclose(np.stack([w for _, _, w, _ in out])[:, 0], pose, atol=1e-6)
    np.testing.assert_array_equal(np.array(due_with), np.round(pose / step).astype(int))
    with pytest.raises(AnyTalkError, match="step"):
        FrameResampler(60, "hold")
    with pytest.raises(AnyTalkError, match="frame sampling"):
        FrameResampler(60, "cubic")


class SimClock:
    """A simulated monotonic clock: ``sleep`` advances it at once (no real waiting)."""

    def __init__(self, now: float = 100.0):
        self.now = now
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.now += s


def _run_to_end(src: WavSource) -> None:
    src.start()
    src._thread.join(5.0)  # simulated time: the pacer finishes at once
    assert src.finished


def test_wav_source_is_paced_in_real_time_and_loops(tmp_path):
    """Blocks leave on the absolute schedule start + samples / rate, each stamped with the
    time it left; naps are at most 50 ms; a loop restarts the file without a gap."""
    wav = write_test_wav(tmp_path / "a.wav", 0.6, sr=16000)
    clock = SimClock()
    src = WavSource(wav, clock=clock, sleep=clock.sleep)
    _run_to_end(src)
    ring = src.ring
    ends = ring._stamp_end[:ring._stamps]
    assert ends == list(range(160, 9601, 160))  # 10 ms blocks
    walls = np.array(ring._stamp_wall[:ring._stamps])
    np.testing.assert_allclose(walls, 100.0 + np.array(ends) / 16000, atol=1e-9)
    assert clock.now == pytest.approx(100.6) and max(clock.slept) <= 0.05
    half = SimClock()
    fast = WavSource(wav, speed=2.0, clock=half, sleep=half.sleep)
    _run_to_end(fast)
    assert half.now == pytest.approx(100.3)  # twice real time
    loop_clock = SimClock()
    loop = WavSource(wav, loop=True, max_seconds=1.5, clock=loop_clock, sleep=loop_clock.sleep)
    _run_to_end(loop)
    assert loop.ring.total_written == 24000 and loop_clock.now == pytest.approx(101.5)
    got = loop.ring.read().samples[:, 0]
    np.testing.assert_array_equal(got, np.tile(src.data[:, 0], 3)[:24000])  # no gap at the wraps


def test_stdin_source_reads_pcm_until_eof():
    r, w = os.pipe()
    x = (np.sin(np.arange(3000) / 10) * 20000).astype("<i2")
    os.write(w, x.tobytes()[:1001])  # odd split mid-sample
    os.write(w, x.tobytes()[1001:])
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        src = StdinSource(16000, 1, "s16le", stream=fh)
        src.start()
        deadline = time.monotonic() + 5
        while not src.finished and time.monotonic() < deadline:
            time.sleep(0.01)
        blk = src.ring.read()
        src.stop()
    assert src.finished
    np.testing.assert_allclose(blk.samples[:, 0], x / 32768.0, atol=1e-7)


def test_pipeline_matches_offline_conversion(lowlatency_model, tmp_path, udp_receiver):
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.audio_io import read_audio, to_mono

    wav = write_test_wav(tmp_path / "s.wav", 1.5, sr=48000, channels=2)
    engine = StreamingEngine(lowlatency_model, frames_per_call=1)
    rec = tmp_path / "rec.csv"
    sinks = [VmcSink("127.0.0.1", udp_receiver.port), CsvRecorder(str(rec), 60)]
    pipe = LivePipeline(WavSource(wav, speed=0), engine, sinks, fps=60, post=OFF)
    stats = pipe.run()
    assert stats.finished_reason == "end of input" and stats.error is None
    n = int(np.ceil(1.5 * 60))
    assert stats.frames == n and stats.drift_frames() == 0 and stats.dropped == 0
    data = udp_receiver.wait_for(n)
    assert len(data) == n
    for raw in data:
        msgs = list(OscBundle(raw))
        assert msgs[-1].address == "/VMC/Ext/Blend/Apply"
        assert all(m.address == "/VMC/Ext/Blend/Val" for m in msgs[:-1])
    # The streamed frames equal the offline conversion of the same file.
    audio, sr = read_audio(wav)
    times, weights, _ = StreamingEngine(lowlatency_model).convert(to_mono(audio), sr, 60)
    rows = [line.split(",") for line in rec.read_text().splitlines()[1:]]
    assert len(rows) == n
    from anytalk_rt.arkit import LLF_SHAPE_ORDER

    live = np.array([[float(v) for v in r[2:54]] for r in rows])
    order = [list(engine.card.shape_names).index(nm) for nm in LLF_SHAPE_ORDER]
    np.testing.assert_allclose(live, weights[:, order], atol=2e-5)


def test_measure_latency_reports_percentiles(lowlatency_model, tmp_path):
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "m.wav", 1.0, sr=16000)
    engine = StreamingEngine(lowlatency_model, frames_per_call=1)
    look = float(engine.card.lookahead_ms)
    out = measure_latency(WavSource(wav), engine, fps=60)
    assert out["measured_frames"] == out["frames"] == 60
    assert out["algorithmic_ms"] >= look + 10  # lookahead + one 10 ms hop at least
    # Measured capture->arrival covers the lookahead and stays near the algorithmic bound.
    assert out["p50_ms"] >= 0.8 * look and out["p99_ms"] < out["algorithmic_ms"] + 100


def _cli(*args, env=None, **kw):
    return subprocess.Popen([sys.executable, "-m", "anytalk_rt", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _apply_count(packets) -> int:
    n = 0
    for raw in packets:
        if OscBundle.dgram_is_bundle(raw):
            n += sum(m.address == "/VMC/Ext/Blend/Apply" for m in OscBundle(raw))
    return n


def test_cli_live_wav_to_vmc_end_to_end(lowlatency_model, live_wav, udp_receiver):
    dead = free_udp_port()  # an unreachable second target must not disturb the first
    p = _cli("live", "--input-wav", str(live_wav), "--model", str(lowlatency_model),
             "--osc", f"127.0.0.1:{udp_receiver.port}", "--protocol", "vmc",
             "--osc", f"127.0.0.1:{dead}", "--protocol", "vmc", "--json")
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    time.sleep(0.1)
    assert _apply_count([d for _, d in udp_receiver.packets]) == 120 == summary["frames"]
    assert summary["finished"] == "end of input" and summary["dropped"] == 0
    assert summary["sinks"][1]["send_errors"] > 0 and "Traceback" not in err


def test_cli_live_sigint_exits_cleanly_with_summary(lowlatency_model, live_wav, udp_receiver):
    p = _cli("live", "--input-wav", str(live_wav), "--loop", "--model", str(lowlatency_model),
             "--osc", f"127.0.0.1:{udp_receiver.port}")
    deadline = time.monotonic() + 30
    while not udp_receiver.packets and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert "frames for" in err and "Traceback" not in err and "interrupted" not in err.split("\n")[-1]


def test_cli_live_bad_arguments_are_one_line_errors(lowlatency_model, tmp_path):
    p = _cli("live", "--input-wav", str(tmp_path / "missing.wav"), "--model", str(lowlatency_model))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and err.strip().splitlines()[-1].startswith("error:")
    assert not list(tmp_path.iterdir())
    p = _cli("live", "--osc", "a:1", "--osc", "b:2", "--protocol", "vmc", "--protocol", "osc",
             "--protocol", "livelink", "--model", str(lowlatency_model))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "--protocol" in err


# ---------------------------------------------------------------- real capture (PulseAudio)
def test_devices_lists_pulse(pulse_null_sink):
    p = _cli("devices", env=pulse_null_sink.env)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "pulse" in out


def test_live_captures_from_pulse_null_sink(lowlatency_model, pulse_null_sink, tmp_path, udp_receiver):
    from anytalk_rt.runtime.audio_io import read_audio, to_mono
    from anytalk_rt.runtime.engine import StreamingEngine

    wav = write_test_wav(tmp_path / "speech.wav", 2.0, sr=48000, seed=3)
    rec = tmp_path / "cap.csv"
    p = _cli("live", "--device", "pulse", "--model", str(lowlatency_model), "--duration", "9",
             "--osc", f"127.0.0.1:{udp_receiver.port}", "--protocol", "livelink",
             "--record", str(rec), "--no-gate", "--smoothing", "0", "--no-blinks",
             "--measure-latency", "--json", env=pulse_null_sink.env)
    deadline = time.monotonic() + 30
    while not udp_receiver.packets and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    time.sleep(2.6)  # > the model's receptive field of silence, as the offline run's padding
    player = pulse_null_sink.play(wav)
    out, err = p.communicate(timeout=60)
    player.wait(timeout=10)
    assert p.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["frames"] > 150 and summary["dropped"] == 0
    assert summary["measured"]["frames"] > 150
    print("pulse capture latency:", summary["measured"], "algorithmic", summary["algorithmic_ms"],
          "cpu", summary["cpu_percent"])
    # The captured stream matches the offline conversion of the WAV at some capture offset.
    from anytalk_rt.arkit import LLF_SHAPE_ORDER

    rows = [line.split(",") for line in rec.read_text().splitlines()[1:]]
    live = np.array([[float(v) for v in r[2:54]] for r in rows])
    eng = StreamingEngine(lowlatency_model)
    order = [list(eng.card.shape_names).index(nm) for nm in LLF_SHAPE_ORDER]

    def best_match(path):
        """Smallest mean error between the live track and the offline conversion of ``path``
        over capture offsets (whole frames and sub-frame shifts)."""
        audio, sr = read_audio(path)
        pad = int(np.ceil(eng.card.receptive_field_ms / 1000 * sr))
        best = (np.inf, 0, 0)
        for sub in range(6):
            lead = np.zeros(pad + int(round(sub * sr / 60 / 6)), np.float32)
            _, offline, _ = eng.convert(np.concatenate([lead, to_mono(audio)]), sr, 60)
            offline = offline[:, order]
            for k in range(0, len(live) - len(offline) + 1):
                e = np.abs(live[k:k + len(offline)] - offline).mean()
                if e < best[0]:
                    best = (e, k, sub)
        return best

    err_best, k, sub = best_match(wav)
    # A decoy: another signal of the same kind. The capture must match its own audio far
    # better than the decoy at the decoy's best offset; this tolerates the odd PulseAudio
    # underrun on a loaded machine but fails if the capture is silent, late or garbled.
    import soundfile as sf

    base, sr0 = read_audio(wav)
    t = np.arange(len(base)) / sr0
    slow = (np.sin(2 * np.pi * 1.3 * t + 1.0) > 0.5).astype(np.float32)  # other syllable rhythm
    decoy = tmp_path / "decoy.wav"
    sf.write(str(decoy), to_mono(base) * slow, sr0, subtype="PCM_16")
    err_decoy = best_match(decoy)[0]
    print("capture offset", k, "+", sub, "/6 frames; error", err_best, "decoy", err_decoy)
    assert err_best < 0.5 * err_decoy, (err_best, err_decoy)


def test_live_device_loss_exits_or_reconnects(lowlatency_model, pulse_null_sink, udp_receiver):
    common = ["live", "--device", "pulse", "--model", str(lowlatency_model),
              "--osc", f"127.0.0.1:{udp_receiver.port}", "--json"]
    # Without --reconnect: a clean one-line error and exit code 2.
    p = _cli(*common, "--duration", "20", env=pulse_null_sink.env)
    deadline = time.monotonic() + 30
    while not udp_receiver.packets and time.monotonic() < deadline:
        time.sleep(0.05)
    pulse_null_sink.stop()
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("error: input device")
    # With --reconnect: the stream resumes once the server is back.
    assert pulse_null_sink.start()
    udp_receiver.packets.clear()
    p = _cli(*common, "--duration", "40", "--reconnect", env=pulse_null_sink.env)
    deadline = time.monotonic() + 30
    while not udp_receiver.packets and time.monotonic() < deadline:
        time.sleep(0.05)
    pulse_null_sink.stop()
    time.sleep(2.5)  # longer than the stall timeout: the loss is noticed while the server is down
    udp_receiver.packets.clear()
    assert pulse_null_sink.start()
    deadline = time.monotonic() + 20
    while len(udp_receiver.packets) < 10 and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["reconnects"] >= 1 and "reconnected" in err
    assert len(udp_receiver.packets) >= 10  # frames flow again after the reconnect


def test_bench_live_reports_the_issue_keys(lowlatency_model, tmp_path):
    from anytalk_rt.bench.live import run_bench

    wav = write_test_wav(tmp_path / "b.wav", 1.0, sr=16000)
    res = run_bench(lowlatency_model, wav, seconds=1.0, simulate_minutes=0.1)
    for key in ("p50_ms", "p95_ms", "p99_ms", "algorithmic_ms", "cpu_percent", "drift_frames"):
        assert res[key] is not None, key
    assert res["simulated_frames"] == 6 * 60 and res["drift_frames"] == 0
    assert res["p50_ms"] <= res["p99_ms"]
    assert 0 < res["cpu_percent_inference"] <= res["cpu_percent_runtime"] <= res["cpu_percent"]
    assert res["cpu_percent_audio_other"] == pytest.approx(
        res["cpu_percent_runtime"] - res["cpu_percent_inference"], abs=0.02)
    # the breakdown per part of the inference thread adds up to its share
    assert set(res["cpu_parts"]) == {"capture", "resample", "inference", "post", "sinks", "other", "wakeups"}
    assert sum(res["cpu_parts"].values()) == pytest.approx(res["cpu_percent_inference"], abs=0.05)
    assert res["cpu_parts"]["inference"] > 0 and res["cpu_parts"]["sinks"] > 0
    assert res["wakeups_per_s"] > 10  # a graph call per 20 ms for the low-latency model
    # the paced WAV is planned as the microphone it stands in for, unless told otherwise
    assert res["max_block_ms"] == 10.0 and res["block_ms"] <= 10.0
    assert res["blocks_on_call_grid"] is True  # the paced WAV keeps the call grid like a microphone
    res = run_bench(lowlatency_model, wav, seconds=0.5, simulate_minutes=0, file_blocks=True)
    assert res["max_block_ms"] == 40.0 and res["block_ms"] > 10.0


def test_bench_live_vmc_adds_a_vmc_sink(lowlatency_model, tmp_path, udp_receiver):
    from anytalk_rt.bench.live import run_bench

    wav = write_test_wav(tmp_path / "b.wav", 1.0, sr=16000)
    res = run_bench(lowlatency_model, wav, seconds=0.5, simulate_minutes=0,
                    vmc=f"127.0.0.1:{udp_receiver.port}")
    assert res["sinks"][0].startswith("livelink") and res["sinks"][1] == f"vmc 127.0.0.1:{udp_receiver.port}"
    packets = udp_receiver.wait_for(10)
    assert len(packets) >= 10
    ref = VmcSink("127.0.0.1", udp_receiver.port)
    assert OscBundle(packets[0]).num_contents == len(ref.names) + 1  # Val..., Apply
    ref.close()


def test_cli_live_stdin_pcm_ends_cleanly_when_stdin_closes(lowlatency_model, udp_receiver):
    pcm = (np.sin(np.arange(16000) / 8.0) * 8000).astype("<i2").tobytes()  # 1 s at 16 kHz
    p = subprocess.run([sys.executable, "-m", "anytalk_rt", "live", "--stdin-rate", "16000",
                        "--model", str(lowlatency_model), "--osc", f"127.0.0.1:{udp_receiver.port}",
                        "--json"], input=pcm, capture_output=True, timeout=60)
    assert p.returncode == 0, p.stderr.decode()
    summary = json.loads(p.stdout.decode().strip().splitlines()[-1])
    assert summary["finished"] == "end of input" and summary["frames"] == 60


# ---------------------------------------------------------------- models with their own names
OWN_NAMES = ["aa", "ih", "ou", "ee", "oh", "blinkLeft", "blinkRight", "tongueCurl"]


@pytest.fixture(scope="module")
def own_names_model(tmp_path_factory):
    """A small random-init student exported with VRM 1.0 expression names (not ARKit),
    like a model retargeted to a VRM's expressions (docs/RETARGET.md)."""
    import json as _json

    pytest.importorskip("torch")
    from anytalk_rt.export.onnx_export import export_run
    from anytalk_rt.train_distill.student.checkpoint import save_checkpoint
    from fixtures_model import make_random_student

    run = tmp_path_factory.mktemp("own_names_run")
    model = make_random_student(3, n_shapes=len(OWN_NAMES), shape_names=OWN_NAMES, rig_id="vrm-test")
    save_checkpoint(run / "checkpoint.pt", model, {"note": "random init, own names (tests)"})
    (run / "config.json").write_text(_json.dumps(model.cfg.to_dict(), indent=2))
    out = tmp_path_factory.mktemp("own_names_onnx") / "model.onnx"
    export_run(run, out)
    return out


def test_live_model_with_own_shape_names(own_names_model, tmp_path, udp_receiver):
    """VMC sends the model's names (VRM presets in VMC's VRM0 spelling), plain OSC its own
    names, the recording is plain CSV with the model's names, Live Link is refused."""
    from pythonosc.osc_message import OscMessage

    from anytalk_rt.errors import AnyTalkError
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.sinks.livelink import LiveLinkSink
    from anytalk_rt.runtime.sinks.osc import OscSink

    wav = write_test_wav(tmp_path / "s.wav", 1.0, sr=16000)
    engine = StreamingEngine(own_names_model, frames_per_call=1)
    osc_rx = type(udp_receiver)()
    rec = tmp_path / "rec.csv"
    try:
        sinks = [VmcSink("127.0.0.1", udp_receiver.port),
                 OscSink("127.0.0.1", osc_rx.port, mode="single"), CsvRecorder(str(rec), 60)]
        stats = LivePipeline(WavSource(wav, speed=0), engine, sinks, fps=60, post=OFF).run()
        assert stats.error is None and stats.frames == 60
        vmc = udp_receiver.wait_for(60)
        single = osc_rx.wait_for(60)
    finally:
        osc_rx.close()
    assert len(vmc) == 60 and len(single) == 60
    want = ["A", "I", "U", "E", "O", "Blink_L", "Blink_R", "tongueCurl"]
    from anytalk_rt.runtime.audio_io import read_audio, to_mono

    audio, sr = read_audio(wav)
    offline = StreamingEngine(own_names_model).convert(to_mono(audio), sr, 60)[1]
    for k, raw in enumerate(vmc):
        msgs = list(OscBundle(raw))
        assert [m.params[0] for m in msgs[:-1]] == want and msgs[-1].address == "/VMC/Ext/Blend/Apply"
        np.testing.assert_allclose([m.params[1] for m in msgs[:-1]], offline[k], atol=2e-5)
    m = OscMessage(single[5])
    assert m.address == "/anytalk/weights" and len(m.params) == len(OWN_NAMES)
    np.testing.assert_allclose(m.params, offline[5], atol=2e-5)
    lines = rec.read_text().splitlines()
    assert lines[0] == ",".join(["time"] + OWN_NAMES) and len(lines) == 61
    row = [float(v) for v in lines[11].split(",")]
    assert row[0] == pytest.approx(10 / 60, abs=1e-6)
    np.testing.assert_allclose(row[1:], offline[10], atol=2e-5)
    # Live Link carries only the 52 ARKit shapes: a clear one-line refusal.
    with pytest.raises(AnyTalkError, match="Live Link Face carries the 52 ARKit") as err:
        LivePipeline(WavSource(wav, speed=0), engine, [LiveLinkSink("127.0.0.1", udp_receiver.port)])
    assert "\n" not in str(err.value)
    p = _cli("live", "--input-wav", str(wav), "--model", str(own_names_model.parent),
             "--protocol", "livelink")
    _, errtxt = p.communicate(timeout=60)
    assert p.returncode == 2 and "error:" in errtxt and "Traceback" not in errtxt


def test_cli_live_stops_on_sigint_even_when_started_with_sigint_ignored(lowlatency_model, live_wav, udp_receiver):
    """A shell starts background jobs with SIGINT ignored; `live` must still stop on it."""
    p = _cli("live", "--input-wav", str(live_wav), "--loop", "--model", str(lowlatency_model),
             "--osc", f"127.0.0.1:{udp_receiver.port}",
             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 30
    while not udp_receiver.packets and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=20)
    finally:
        p.kill()
    assert p.returncode == 0 and "frames for" in err, err
