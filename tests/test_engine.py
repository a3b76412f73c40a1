"""Runtime engine: chunk-size invariance, offline == streaming == PyTorch, convert(), bad models.

Runs on the shipped ONNX models (a base install tests itself); the PyTorch comparisons skip
without torch.
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from anytalk_rt.errors import AudioError, ModelError
from anytalk_rt.runtime.engine import StreamingEngine


def _clip(seconds=1.5, seed=3):
    from anytalk_rt.export.onnx_export import speech_like_signal

    x = speech_like_signal(seconds, seed=seed)
    return x[: len(x) - 37]  # not a whole number of hops


def _stream(engine, x, chunk, sr=16000):
    parts = [engine.push(x[i:i + chunk], sr) for i in range(0, len(x), chunk)] + [engine.flush()]
    idx = np.concatenate([p.index for p in parts])
    return idx, np.concatenate([p.weights for p in parts]), np.concatenate([p.feat for p in parts]), \
        np.concatenate([p.times for p in parts])


@pytest.fixture(scope="module")
def engine(lowlatency_model):
    return StreamingEngine(lowlatency_model)


def test_offline_matches_pytorch(exported_model, random_run):
    torch = pytest.importorskip("torch")
    from anytalk_rt.train_distill.student.checkpoint import load_checkpoint

    engine = StreamingEngine(exported_model)
    model, _, _ = load_checkpoint(random_run / "checkpoint.pt")
    x = _clip()
    fr = engine.frames(x, 16000)
    with torch.no_grad():
        f, w = model(torch.from_numpy(x)[None], n_frames=math.ceil(len(x) / 160))
    assert len(fr) == math.ceil(len(x) / 160)
    assert np.abs(fr.weights - w[0].numpy()).max() <= 1e-5
    assert np.abs(fr.feat - f[0].numpy()).max() <= 1e-5


@pytest.mark.parametrize("chunk", [1, 160, 1000, 16000])
def test_chunk_size_invariance(engine, chunk):
    x = _clip()
    ref = engine.frames(x, 16000)
    idx, w, f, t = _stream(engine, x, chunk)
    assert np.array_equal(idx, np.arange(len(ref)))
    np.testing.assert_allclose(t, np.arange(len(ref)) / 100.0)
    assert np.abs(w - ref.weights).max() <= 1e-5
    assert np.abs(f - ref.feat).max() <= 1e-5


def test_frames_appear_after_exactly_the_lookahead(engine):
    la = engine.card.lookahead_frames * engine.card.hop
    x = _clip(1.0)
    engine.reset()
    got = engine.push(x[: 50 * 160 + la], 16000)
    # every frame whose lookahead is complete is out (batching may hold back < frames_per_call)
    assert got.index[-1] >= 50 - engine.frames_per_call + 1 and got.index[-1] <= 50
    engine.reset()


def test_resampled_stream_matches_offline(engine):
    from anytalk_rt.runtime.resample import resample

    x16 = _clip(1.0)
    x44 = resample(x16, 16000, 44100).astype(np.float32)
    ref = engine.frames(x44, 44100)
    assert len(ref) == math.ceil(math.ceil(len(x44) * 16000 / 44100) / 160)
    for chunk in (441, 1000):
        _, w, _, _ = _stream(engine, x44, chunk, sr=44100)
        assert w.shape == ref.weights.shape and np.abs(w - ref.weights).max() <= 1e-5


def test_stereo_and_int16_inputs(engine):
    x = _clip(0.5)
    ref = engine.frames(x, 16000).weights
    stereo = np.stack([x, x], axis=1)
    assert np.abs(engine.frames(stereo, 16000).weights - ref).max() <= 1e-6
    pcm16 = np.round(np.clip(x, -1, 1) * 32767).astype(np.int16)
    assert np.abs(engine.frames(pcm16, 16000).weights - ref).max() < 1e-2


@pytest.mark.parametrize("seconds,fps", [(1.234, 60), (0.5, 30), (2.0, 29.97), (0.013, 60)])
def test_convert_row_count_and_range(engine, seconds, fps):
    x = _clip(3.0)[: int(round(seconds * 16000))]
    times, w, f = engine.convert(x, 16000, fps)
    n = math.ceil(len(x) / 16000 * fps - 1e-9)
    assert len(times) == w.shape[0] == f.shape[0] == n
    assert w.shape[1] == engine.card.n_shapes and f.shape[1:] == (14, 2)
    np.testing.assert_allclose(times, np.arange(n) / fps)
    assert w.min() >= 0 and w.max() <= 1


def test_convert_interpolates_the_100hz_track(engine):
    x = _clip(1.0)
    fr = engine.frames(x, 16000)
    _, w, _ = engine.convert(x, 16000, 50)  # 50 fps lands on every other 100 Hz frame
    np.testing.assert_allclose(w, fr.weights[::2][: len(w)], atol=1e-6)


def test_bad_audio(engine):
    with pytest.raises(AudioError, match="empty"):
        engine.convert(np.zeros(0, np.float32), 16000)
    bad = _clip(0.2)
    bad[5] = np.nan
    with pytest.raises(AudioError, match="NaN"):
        engine.push(bad, 16000)
    engine.reset()
    engine.push(_clip(0.1), 16000)
    with pytest.raises(AudioError, match="changed mid-stream"):
        engine.push(_clip(0.1), 22050)
    engine.reset()


def test_bad_model_files(tmp_path, lowlatency_model):
    import json
    import shutil

    txt = tmp_path / "not_a_model.onnx"
    txt.write_text("hello")
    with pytest.raises(ModelError, match="not a readable ONNX"):
        StreamingEngine(txt)
    with pytest.raises(ModelError, match="not found"):
        StreamingEngine(tmp_path / "missing.onnx")
    # a sidecar card that disagrees with the embedded one
    bad_dir = tmp_path / "mismatch"
    bad_dir.mkdir()
    shutil.copy(lowlatency_model, bad_dir / "model.onnx")
    card = json.loads(lowlatency_model.with_suffix(".json").read_text())
    card["shape_names"] = card["shape_names"][::-1]
    (bad_dir / "model.json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match="disagrees.*shape_names"):
        StreamingEngine(bad_dir)  # a folder resolves to its model.onnx
    # an embedded card whose states do not match the graph
    onnx = pytest.importorskip("onnx")
    from anytalk_rt.modelcard import METADATA_KEY

    proto = onnx.load(str(lowlatency_model))
    card2 = json.loads(lowlatency_model.with_suffix(".json").read_text())
    card2["states"]["state_0"] = [1, 64, 99]
    onnx.helper.set_model_props(proto, {METADATA_KEY: json.dumps(card2)})
    onnx.save(proto, str(tmp_path / "badstate.onnx"))
    with pytest.raises(ModelError, match="state_0"):
        StreamingEngine(tmp_path / "badstate.onnx")
    # no card at all
    proto.ClearField("metadata_props")
    onnx.save(proto, str(tmp_path / "nocard.onnx"))
    with pytest.raises(ModelError, match="no AnyTalk-RT model card"):
        StreamingEngine(tmp_path / "nocard.onnx")


def test_runtime_imports_no_torch_or_librosa():
    code = ("import sys, anytalk_rt.runtime.engine, anytalk_rt.runtime.models, anytalk_rt.modelcard; "
            "print(sorted(m for m in ('torch', 'librosa') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("sr,k", [(16000, 1), (16000, 2), (48000, 1), (48000, 2), (44100, 3)])
def test_samples_needed_is_exact(lowlatency_model, sr, k):
    """Pushing samples_needed() - 1 samples yields no frames, samples_needed() does."""
    from anytalk_rt.runtime.resample import resample

    eng = StreamingEngine(lowlatency_model, frames_per_call=k)
    x = resample(_clip(1.0), 16000, sr).astype(np.float32) if sr != 16000 else _clip(1.0)
    pos, calls = 0, 0
    while pos < len(x) // 2:
        need = eng.samples_needed(sr)
        assert need >= 1
        if need > 1:
            assert len(eng.push(x[pos:pos + need - 1], sr)) == 0
            pos += need - 1
            assert eng.samples_needed(sr) == 1
        got = eng.push(x[pos:pos + 1], sr)
        pos += 1
        calls += 1
        assert eng._stream.fill < eng.card.hop  # a call ran: only a partial hop is left
        # k hops per call (the first calls' frames before time 0 are dropped)
        assert len(got) == k or eng._stream.n_body <= eng.card.output_delay_frames + k
    assert calls > 3


@pytest.mark.parametrize("resampler", ["standard", "low-delay"])
def test_batched_and_low_delay_streams_equal_offline(lowlatency_model, resampler):
    """Bound k-hop calls (IO binding) and the low-delay resampler keep stream == offline."""
    from anytalk_rt.runtime.resample import resample

    x48 = resample(_clip(1.0), 16000, 48000).astype(np.float32)
    for k in (1, 2, 3):
        eng = StreamingEngine(lowlatency_model, frames_per_call=k, resampler=resampler)
        ref = eng.frames(x48, 48000)
        for chunk in (480, 240, 1111):
            _, w, f, _ = _stream(eng, x48, chunk, sr=48000)
            assert w.shape == ref.weights.shape
            assert np.abs(w - ref.weights).max() <= 1e-5 and np.abs(f - ref.feat).max() <= 1e-5
    std = StreamingEngine(lowlatency_model).frames(x48, 48000).weights
    if resampler == "low-delay":  # a different (shorter) filter: close, not identical
        assert 0 < np.abs(ref.weights - std).max() < 0.2


def test_a_push_runs_all_its_whole_hops_in_one_bound_call(lowlatency_model):
    """However many hops an audio block completes, the live loop's push makes one graph
    call (through an IO binding for that call size), and the frames equal offline."""
    x = _clip(1.0)
    eng = StreamingEngine(lowlatency_model, frames_per_call=1)
    ref = eng.frames(x, 16000)
    calls = []
    stream = eng._stream
    run = stream._run
    stream._run = lambda pcm: calls.append(len(pcm) // eng.card.hop) or run(pcm)
    block = 38 * 16  # a 38 ms block: 3 or 4 whole hops per push
    parts = []
    for i in range(0, len(x), block):
        before = len(calls)
        parts.append(eng.push(x[i:i + block]))
        assert len(calls) - before <= 1
    assert set(calls[:-1]) <= {3, 4} and len(calls) >= 20  # the last block is short
    assert sorted(stream._bound) == sorted(set(calls))  # each size bound once, then reused
    parts.append(eng.flush())
    w = np.concatenate([p.weights for p in parts])
    assert w.shape == ref.weights.shape and np.abs(w - ref.weights).max() <= 1e-5


def test_configure_rejects_bad_values(lowlatency_model):
    eng = StreamingEngine(lowlatency_model)
    assert eng.frames_per_call == eng.card.frames_per_call and eng.resampler == "standard"
    for bad in (0, -1, 1.5):
        with pytest.raises(ModelError, match="frames_per_call"):
            eng.configure(frames_per_call=bad)
    with pytest.raises(ModelError, match="resampler"):
        eng.configure(resampler="fast")
    eng.configure(frames_per_call=2, resampler="low-delay")
    assert eng.frames_per_call == 2 and eng.resampler == "low-delay"
    assert eng.resampler_latency_ms(48000) < 1.5  # low-delay design
    assert eng.resampler_latency_ms(16000) == 0.0


def test_stride_two_model_streams_like_offline_and_pytorch(exported_stride2_model):
    """A model whose body runs once per two hops: offline equals PyTorch, and any push size
    (a single sample, odd hop counts) gives the offline frames, pairs of hops per call."""
    torch = pytest.importorskip("torch")
    from anytalk_rt.train_distill.student.checkpoint import load_checkpoint

    eng = StreamingEngine(exported_stride2_model)
    assert eng.card.body_stride == 2 and eng.card.output_delay_frames == eng.card.lookahead_frames - 2
    x = _clip()
    ref = eng.frames(x, 16000)
    model, _, _ = load_checkpoint(exported_stride2_model.parent / "checkpoint.pt")
    with torch.no_grad():
        _, w = model(torch.from_numpy(x)[None], n_frames=math.ceil(len(x) / 160))
    assert len(ref) == math.ceil(len(x) / 160) and np.abs(ref.weights - w[0].numpy()).max() <= 1e-5
    for k in (2, 4, 6):
        eng.configure(frames_per_call=k)
        for chunk in (1, 160, 333, 1000, 16000):
            idx, wk, fk, _ = _stream(eng, x, chunk)
            assert np.array_equal(idx, np.arange(len(ref)))
            assert np.abs(wk - ref.weights).max() <= 1e-5 and np.abs(fk - ref.feat).max() <= 1e-5


def test_stride_three_model_needs_whole_steps_per_call(default_model):
    eng = StreamingEngine(default_model)
    assert eng.card.body_stride == 3
    for bad in (1, 2, 4):
        with pytest.raises(ModelError, match="multiple of 3 for this model"):
            eng.configure(frames_per_call=bad)
    with pytest.raises(ModelError, match="multiple of 3 for this model"):
        StreamingEngine(default_model, frames_per_call=1)
    eng.configure(frames_per_call=3)
    x = _clip(0.5)
    assert len(eng.push(x[:eng.samples_needed() - 1])) == 0  # 3 hops minus one sample: no call
    assert eng._stream.n_body == 0
    eng.push(x[479:480])
    assert eng._stream.n_body == 3  # one body step = three hops


def test_card_rejects_an_inconsistent_stride(default_model):
    from anytalk_rt.modelcard import ModelCard

    card = ModelCard.load(default_model.with_suffix(".json")).to_dict()
    for change, match in (({"frames_per_call": 4}, "multiple of body_stride"),
                          ({"output_delay_frames": card["lookahead_frames"] - 1}, "inconsistent"),
                          ({"body_stride": 5}, "body_stride must be one of")):
        with pytest.raises(ModelError, match=match):
            ModelCard.from_dict({**card, **change})


def test_long_clip_through_the_builtin_default_runs_whole_body_steps_per_call():
    """A clip longer than one offline call (MAX_CALL_FRAMES hops) through the shipped
    default model (whose body step is 3 hops): every call is whole steps, and offline
    equals a stream pushed in 0.5 s blocks."""
    from anytalk_rt.export.onnx_export import speech_like_signal
    from anytalk_rt.runtime.engine import MAX_CALL_FRAMES

    eng = StreamingEngine()
    x = speech_like_signal(MAX_CALL_FRAMES / 100.0 + 1.37, seed=8)
    ref = eng.frames(x, 16000)
    assert len(ref) == math.ceil(len(x) / 160)
    idx, w, _, _ = _stream(eng, x, 8000)
    assert np.array_equal(idx, np.arange(len(ref))) and np.abs(w - ref.weights).max() <= 1e-5


def test_push_halves_equal_push_and_the_finite_check(lowlatency_model):
    """``to_model_rate`` + ``push_model_rate`` (the live loop times them apart) give push's
    frames; NaN/Inf are refused and huge finite samples
    are not."""
    x = _clip(0.8)
    x48 = np.repeat(x, 3)  # 48 kHz: the resampler runs
    a, b = StreamingEngine(lowlatency_model), StreamingEngine(lowlatency_model)
    pa, pb = [], []
    for i in range(0, len(x48), 1440):
        pa.append(a.push(x48[i:i + 1440], 48000))
        pb.append(b.push_model_rate(b.to_model_rate(x48[i:i + 1440], 48000)))
    wa = np.concatenate([p.weights for p in pa])
    wb = np.concatenate([p.weights for p in pb])
    assert len(wa) > 0 and np.array_equal(wa, wb)
    for bad in (np.inf, -np.inf, np.nan):
        y = x[:1600].copy()
        y[7] = bad
        with pytest.raises(AudioError, match="NaN or Inf"):
            a.to_model_rate(y, 16000)
    a.reset()
    huge = np.full(1600, 3e19, np.float32)  # finite: accepted as it is
    assert np.array_equal(a.to_model_rate(huge, 16000), huge)
