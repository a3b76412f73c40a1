"""Student network: config, shapes, size, causality/lookahead, streaming == offline, checkpoints."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from anytalk_rt.errors import ModelError  # noqa: E402
from anytalk_rt.export.onnx_export import speech_like_signal as speechlike  # noqa: E402
from anytalk_rt.train_distill.student.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from anytalk_rt.train_distill.student.config import StudentConfig  # noqa: E402
from anytalk_rt.train_distill.student.model import CausalSmoother, Student, smoothing_taps  # noqa: E402
from anytalk_rt.train_distill.student.streaming import StreamingStudent  # noqa: E402
from fixtures_model import make_random_student  # noqa: E402


def test_config_roundtrip_and_unknown_keys():
    cfg = StudentConfig(lookahead_ms=40, dilations=[1, 2])
    assert StudentConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ModelError, match="unknown key"):
        StudentConfig.from_dict({**cfg.to_dict(), "chanels": 3})
    with pytest.raises(ModelError, match="multiple of the hop"):
        StudentConfig.from_dict({**cfg.to_dict(), "lookahead_ms": 45})
    with pytest.raises(ModelError, match="shape_names"):
        StudentConfig.from_dict({**cfg.to_dict(), "n_shapes": 3})


def test_defaults_and_low_latency_variant():
    cfg, low = StudentConfig(), StudentConfig.low_latency()
    assert cfg.sample_rate == 16000 and cfg.frame_rate == 100 and cfg.n_mels == 80
    assert (cfg.lookahead_ms, low.lookahead_ms) == (60, 20)
    # live algorithmic latency = lookahead + ~23 ms of capture/batching must stay <= 100 ms
    assert cfg.lookahead_ms + 23 <= 100 and low.lookahead_ms + 23 <= 45
    assert (cfg.lookahead_frames, cfg.output_delay) == (6, 5)
    assert (low.lookahead_frames, low.output_delay) == (2, 1)
    assert (cfg.smooth_sigma_frames, cfg.smooth_half_width, cfg.smooth_taps) == (1.0, 2, 5)
    assert cfg.receptive_field_frames == cfg.body_receptive_field + 4


def test_shapes_range_and_param_count():
    m = make_random_student(0)
    x = torch.from_numpy(speechlike(1.0))[None].repeat(2, 1)[:, :16000 - 70]
    with torch.no_grad():
        feat, w = m(x)
        feat_c, w_c = m(x, n_frames=100)
    assert feat.shape == (2, 99, 14, 2) and w.shape == (2, 99, 52)
    assert w_c.shape == (2, 100, 52)
    assert float((w_c[:, :99] - w).abs().max()) < 1e-6  # the extra frame only appends
    assert float(w.min()) >= 0.0 and float(w.max()) <= 1.0
    assert float(w.std(dim=1).mean()) > 1e-4  # output follows the audio
    n = m.n_parameters()
    assert 80_000 <= n <= 500_000, n
    assert n * 4 < 2_000_000


@pytest.mark.parametrize("n_fft", [320, 400])
def test_front_end_matches_librosa_power_mel(n_fft):
    """Only bins the filterbank gives zero weight are dropped from the DFT."""
    librosa = pytest.importorskip("librosa")
    m = make_random_student(0, n_fft=n_fft)
    cfg = m.cfg
    x = speechlike(0.5, seed=2)
    with torch.no_grad():
        lm = m.frontend.log_mel(m.frames(torch.from_numpy(x)[None]))[0].numpy()  # (F, n_mels)
    padded = np.concatenate([np.zeros(cfg.n_fft - cfg.hop, np.float32), x, np.zeros(cfg.output_delay * cfg.hop, np.float32)])
    ref = librosa.feature.melspectrogram(y=padded, sr=cfg.sample_rate, n_fft=cfg.n_fft, hop_length=cfg.hop,
                                         center=False, power=2.0, n_mels=cfg.n_mels, fmin=cfg.fmin, fmax=cfg.fmax)
    ref = np.log(ref.T + cfg.log_eps)
    n = min(len(ref), len(lm))
    assert n >= len(x) // cfg.hop
    np.testing.assert_allclose(lm[:n], ref[:n], atol=2e-3)


@pytest.mark.parametrize("lookahead_ms,stride", [(70, 1), (20, 1), (60, 2), (20, 2), (80, 4)])
def test_lookahead_is_exact(lookahead_ms, stride):
    """Frame i changes when audio at i*hop + lookahead - 1 changes, never for later audio
    (at stride s, frame 40 is the first frame of its body step: it sees the most)."""
    m = make_random_student(1, lookahead_ms=lookahead_ms, body_stride=stride)
    assert m.cfg.output_delay == m.cfg.lookahead_frames - stride
    hop, la = m.cfg.hop, m.cfg.lookahead_frames * m.cfg.hop
    x = torch.from_numpy(speechlike(1.0, seed=4))[None]
    i = 40
    with torch.no_grad():
        _, w0 = m(x)
        late = x.clone()
        late[0, i * hop + la:] += 0.3
        _, w1 = m(late)
        edge = x.clone()
        edge[0, i * hop + la - 1] += 0.5
        _, w2 = m(edge)
    assert torch.equal(w0[0, :i + 1], w1[0, :i + 1])
    assert not torch.equal(w0[0, i + 1:], w1[0, i + 1:])
    assert not torch.equal(w0[0, i], w2[0, i])


def test_gate_weights_multiplies_the_weights_by_the_speech_gate():
    plain = make_random_student(3, smooth_on="features", speech_gate=True)
    gated = make_random_student(3, smooth_on="features", speech_gate=True, gate_weights=True)
    gated.load_state_dict(plain.state_dict())
    x = torch.from_numpy(speechlike(0.8, seed=2))[None]
    with torch.no_grad():
        _, w0, g = plain(x, return_gate=True)
        _, w1, g1 = gated(x, return_gate=True)
    assert torch.equal(g, g1)
    assert float((w1 - w0 * torch.sigmoid(g)[..., None]).abs().max()) < 1e-6
    assert float((w1 - w0).abs().max()) > 1e-3
    with pytest.raises(ModelError, match="gate_weights needs speech_gate"):
        StudentConfig(gate_weights=True).validate()


@pytest.mark.parametrize("overrides", [
    {}, {"n_fft": 400, "lookahead_ms": 20}, {"n_fft": 256}, {"n_fft": 240, "lookahead_ms": 20},
    {"smooth_on": "features", "speech_gate": True, "smooth_sigma_frames": 2.0, "smooth_half_width": 4},
    {"smooth_on": "features", "speech_gate": True, "smooth_sigma_frames": 1.5, "smooth_half_width": 3,
     "smooth_weights_sigma": 1.0, "smooth_weights_half_width": 2},
    {"smooth_on": "features", "speech_gate": True, "gate_weights": True, "smooth_sigma_frames": 2.0,
     "smooth_half_width": 4, "smooth_weights_sigma": 0.7, "smooth_weights_half_width": 1},
    {"lookahead_ms": 20, "smooth_on": "features", "speech_gate": True, "smooth_weights_sigma": 1.0,
     "smooth_weights_half_width": 3}])
def test_streaming_matches_offline_in_torch(overrides):
    """Both streaming framings (PCM blocks as frame halves, n_fft = 2 hop, and general frames),
    the feature-smoothing + speech-gate layout, and the weight FIR (also with a history
    longer than the output delay, where offline pads it with zeros as a fresh stream does)."""
    m = make_random_student(2, **overrides)
    cfg = m.cfg
    x = torch.from_numpy(speechlike(1.3, seed=5))[None]
    T = x.shape[1]
    with torch.no_grad():
        f_ref, w_ref = m(x)
        s = StreamingStudent(m)
        st = s.initial_state()
        total = T // cfg.hop + cfg.output_delay
        xp = torch.cat([x, torch.zeros(1, total * cfg.hop)], 1)[:, :total * cfg.hop]
        rng = np.random.default_rng(0)
        pos, ws, fs = 0, [], []
        while pos < total:
            k = int(min(rng.integers(1, 12), total - pos))
            out = s(xp[:, pos * cfg.hop:(pos + k) * cfg.hop], *st)
            fs.append(out[0])
            ws.append(out[1])
            st = list(out[2:])
            pos += k
    d = cfg.output_delay
    w = torch.cat(ws, 1)[:, d:]
    f = torch.cat(fs, 1)[:, d:]
    assert w.shape == w_ref.shape
    assert float((w - w_ref).abs().max()) < 1e-5
    assert float((f - f_ref).abs().max()) < 1e-5
    shapes = s.state_shapes()
    assert shapes["state_pcm"] == (1, cfg.history_samples)
    assert [shapes[f"state_{i}"][2] for i in range(len(cfg.dilations))] == \
        [(cfg.kernel_size - 1) * d for d in cfg.dilations]
    smooth_channels = 28 if cfg.smooth_on == "features" else cfg.channels
    assert shapes["state_smooth"] == (1, smooth_channels, 2 * cfg.smooth_half_width)
    if cfg.smooth_weights_sigma > 0:
        assert list(shapes)[-2:] == ["state_smooth", "state_smooth_weights"]
        assert shapes["state_smooth_weights"] == (1, cfg.n_shapes, 2 * cfg.smooth_weights_half_width)
        assert cfg.receptive_field_frames == (cfg.body_receptive_field + 2 * cfg.smooth_half_width
                                              + 2 * cfg.smooth_weights_half_width)
    else:
        assert list(shapes)[-1] == "state_smooth"


def test_weight_smoothing_validation_frozen_and_smoother():
    for bad in ({"smooth_weights_sigma": -1.0}, {"smooth_weights_sigma": float("nan")},
                {"smooth_weights_half_width": 2.5}, {"smooth_weights_half_width": 99}):
        with pytest.raises(ModelError, match="smooth_weights"):
            StudentConfig.from_dict({**StudentConfig().to_dict(), **bad})
    assert Student(StudentConfig()).smooth_weights is None  # off by default: older models unchanged
    on = make_random_student(4, smooth_weights_sigma=1.0, smooth_weights_half_width=2)
    off = make_random_student(4)
    assert list(on.smooth_weights.parameters()) == [] and on.n_parameters() == off.n_parameters()
    assert not any(k.startswith("smooth") for k in on.state_dict())
    x = torch.from_numpy(speechlike(2.0, seed=6))[None]
    with torch.no_grad():
        (f_on, w_on), (f_off, w_off) = on(x), off(x)
    # the features are untouched; the weights are the causal FIR of the unsmoothed weights
    assert torch.equal(f_on, f_off)
    taps = torch.from_numpy(smoothing_taps(1.0, 2))
    with torch.no_grad():  # every body frame, unsmoothed (no frames dropped)
        w_full = off.heads(off.trunk(off.project_in(off.frontend.log_mel(off.frames(x)))))[1]
    d = off.cfg.output_delay
    ref = sum(taps[j] * w_full[:, d - 4 + j: w_full.shape[1] - 4 + j] for j in range(5))
    assert float((w_on - ref).abs().max()) < 1e-6
    assert float(w_on.min()) >= 0.0 and float(w_on.max()) <= 1.0
    j3 = lambda w: float(np.abs(np.diff(w[0].numpy(), n=3, axis=0)).mean())  # noqa: E731
    assert j3(w_on) < 0.5 * j3(w_off), (j3(w_on), j3(w_off))


def test_smoothing_config_validation_and_off():
    with pytest.raises(ModelError, match="smooth_sigma_frames"):
        StudentConfig.from_dict({**StudentConfig().to_dict(), "smooth_sigma_frames": -1})
    with pytest.raises(ModelError, match="smooth_half_width"):
        StudentConfig.from_dict({**StudentConfig().to_dict(), "smooth_half_width": 1.5})
    for off in ({"smooth_sigma_frames": 0.0}, {"smooth_half_width": 0}):
        cfg = StudentConfig(**off)
        m = Student(cfg)
        assert m.smooth is None and cfg.smooth_taps == 1
        assert cfg.receptive_field_frames == cfg.body_receptive_field
        assert "state_smooth" not in StreamingStudent(m).state_shapes()


def test_smoothing_taps_are_causal_gaussian_and_keep_closures():
    taps = smoothing_taps(1.0, 2)
    assert taps.shape == (5,) and abs(float(taps.sum()) - 1.0) < 1e-6
    np.testing.assert_allclose(taps, taps[::-1], atol=1e-7)  # linear phase: delay exactly 2 frames
    np.testing.assert_allclose(taps / taps[2], np.exp(-0.5 * np.arange(-2, 3) ** 2), rtol=1e-5)
    # A 60 ms bilabial closure (6 frames at 100 Hz) still reaches full closure.
    for n_closed in (6, 10):
        gap = np.ones(40, np.float32)
        gap[15:15 + n_closed] = 0.0
        out = np.convolve(gap, taps[::-1])[: len(gap)]  # causal: y[t] = sum_j taps[j] gap[t-4+j]
        closed = np.flatnonzero(out < 1e-6)
        assert len(closed) == n_closed - 4, (n_closed, out.min())
        assert closed.mean() - (15 + (n_closed - 1) / 2) == pytest.approx(2.0)  # group delay w = 2 frames


def test_smoothing_stage_is_frozen_and_reduces_high_frequencies():
    smooth, raw = make_random_student(5), make_random_student(5, smooth_sigma_frames=0.0)
    assert isinstance(smooth.smooth, CausalSmoother) and raw.smooth is None
    assert list(smooth.smooth.parameters()) == []  # nothing for the optimiser to move
    assert smooth.n_parameters() == raw.n_parameters()
    assert not any(k.startswith("smooth") for k in smooth.state_dict())  # rebuilt from the config
    # same seed, same weights: the smoother draws no random numbers
    assert all(torch.equal(a, b) for a, b in zip(smooth.state_dict().values(), raw.state_dict().values()))
    smooth.train()
    x = torch.from_numpy(speechlike(2.0, seed=6))[None]
    smooth(x)[1].sum().backward()
    assert smooth.smooth.weight.grad is None and not smooth.smooth.weight.requires_grad
    smooth.eval()

    def hf_fraction(w):  # share of the (mean-removed) weight-track energy above 25 Hz
        w = w[0].numpy().astype(np.float64)
        spec = np.abs(np.fft.rfft(w - w.mean(0), axis=0)) ** 2
        freqs = np.fft.rfftfreq(w.shape[0], d=0.01)
        return spec[freqs > 25].sum() / spec.sum()

    def jerk(w):
        return float(np.abs(np.diff(w[0].numpy(), n=3, axis=0)).mean())

    with torch.no_grad():
        ws, wr = smooth(x)[1], raw(x)[1]
        fs, fr = smooth(x)[0], raw(x)[0]
    assert hf_fraction(ws) < 0.2 * hf_fraction(wr), (hf_fraction(ws), hf_fraction(wr))
    assert jerk(ws) < 0.3 * jerk(wr), (jerk(ws), jerk(wr))
    assert float(np.abs(np.diff(fs[0].numpy(), n=3, axis=0)).mean()) < \
        0.3 * float(np.abs(np.diff(fr[0].numpy(), n=3, axis=0)).mean())


def test_checkpoint_roundtrip_and_errors(tmp_path):
    m = make_random_student(3)
    save_checkpoint(tmp_path / "run" / "checkpoint.pt", m, {"epoch": 7})
    m2, cfg, extra = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert cfg == m.cfg and extra["epoch"] == 7 and extra["shape_names"] == list(cfg.shape_names)
    x = torch.from_numpy(speechlike(0.5))[None]
    with torch.no_grad():
        assert torch.equal(m(x)[1], m2(x)[1])
    assert not list((tmp_path / "run").glob("*.tmp"))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="bad.pt"):
        load_checkpoint(bad)
    with pytest.raises(ModelError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    other = Student(StudentConfig(channels=32))
    payload = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    payload["state_dict"] = other.state_dict()
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(ModelError, match="do not match"):
        load_checkpoint(tmp_path / "mismatch.pt")


def test_version1_checkpoint_loads_without_smoothing(tmp_path):
    """Students saved before the smoothing stage existed keep behaving as trained."""
    m = make_random_student(4)
    save_checkpoint(tmp_path / "checkpoint.pt", m)
    payload = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    payload["version"] = 1
    for k in ("smooth_sigma_frames", "smooth_half_width"):
        payload["config"].pop(k)
    torch.save(payload, tmp_path / "v1.pt")
    old, cfg, _ = load_checkpoint(tmp_path / "v1.pt")
    assert old.smooth is None and cfg.smooth_sigma_frames == 0.0
    new, cfg2, _ = load_checkpoint(tmp_path / "checkpoint.pt")
    assert new.smooth is not None and cfg2 == m.cfg


def test_warped_filterbanks_move_a_tone_up_by_the_factor():
    """Vocal-tract-length augmentation: a 1 kHz tone read through a 1.1x warp peaks in
    the mel band of ~1.1 kHz; a factor of 1 is the plain filterbank, bit for bit."""
    import librosa

    m = Student(StudentConfig())
    fe = m.frontend
    centres = librosa.mel_frequencies(n_mels=m.cfg.n_mels + 2, fmin=m.cfg.fmin, fmax=m.cfg.fmax)[1:-1]
    t = np.arange(16000) / 16000
    x = torch.tensor(np.sin(2 * np.pi * 1000.0 * t)[None].astype(np.float32))
    fr = m.frames(x, 50)
    peaks = {}
    for f in (1.0, 0.9, 1.1):
        band = int(fe.log_mel(fr, fe.warped_filterbanks(np.full(1, f)))[0, 20:40].mean(0).argmax())
        peaks[f] = centres[band]
    assert peaks[1.1] / peaks[1.0] == pytest.approx(1.1, abs=0.04)
    assert peaks[0.9] / peaks[1.0] == pytest.approx(0.9, abs=0.04)
    assert torch.equal(fe.warped_filterbanks(np.ones(1))[0], fe.mel_t[fe.lo:fe.hi])


@pytest.mark.parametrize("stride,overrides", [
    (2, {"lookahead_ms": 60, "dilations": [1, 2, 4, 8, 16, 16]}),
    (2, {"lookahead_ms": 20, "smooth_on": "features", "speech_gate": True, "gate_weights": True,
         "smooth_sigma_frames": 2.0, "smooth_half_width": 4, "smooth_weights_sigma": 0.7,
         "smooth_weights_half_width": 1}),
    (4, {"lookahead_ms": 80, "n_fft": 256, "dilations": [1, 2, 4, 8], "smooth_on": "features",
         "speech_gate": True, "smooth_sigma_frames": 2.0, "smooth_half_width": 4}),
    (3, {"lookahead_ms": 70, "dilations": [1, 2, 4, 8, 10, 10], "smooth_on": "features",
         "speech_gate": True, "gate_weights": True, "smooth_weights_sigma": 0.7,
         "smooth_weights_half_width": 1})])
def test_strided_body_streams_in_whole_steps_like_offline(stride, overrides):
    """At body_stride s the body runs once per s hops: streaming calls of any multiple of s
    give the offline frames, for a frame count that is not a multiple of s too (the last
    step is padded)."""
    m = make_random_student(4, body_stride=stride, **overrides)
    cfg = m.cfg
    x = torch.from_numpy(speechlike(1.27, seed=6))[None]
    n = x.shape[1] // cfg.hop  # 127 frames: odd
    with torch.no_grad():
        f_ref, w_ref, g_ref, h_ref = m(x, return_gate=True, return_hidden=True)
        s = StreamingStudent(m)
        st = s.initial_state()
        total = -(-(n + cfg.output_delay) // stride) * stride
        xp = torch.cat([x, torch.zeros(1, total * cfg.hop)], 1)[:, :total * cfg.hop]
        rng = np.random.default_rng(1)
        pos, ws = 0, []
        while pos < total:
            k = int(min(stride * rng.integers(1, 6), total - pos))
            out = s(xp[:, pos * cfg.hop:(pos + k) * cfg.hop], *st)
            ws.append(out[1])
            st = list(out[2:])
            pos += k
    d = cfg.output_delay
    w = torch.cat(ws, 1)[:, d:d + n]
    assert w_ref.shape == (1, n, cfg.n_shapes) and f_ref.shape == (1, n, 14, 2)
    assert (g_ref is None or g_ref.shape == (1, n)) and h_ref.shape == (1, cfg.channels, n)
    step = (np.arange(n) + d) // stride  # output frame i comes from body step (i + d) // s
    same = np.flatnonzero(step[1:] == step[:-1])
    assert len(same) >= (n - stride) * (stride - 1) // stride and torch.equal(h_ref[:, :, same], h_ref[:, :, same + 1])
    assert float((w - w_ref).abs().max()) < 1e-5
    assert m.in_proj.in_channels == stride * cfg.n_mels
    assert cfg.body_receptive_field == stride * (1 + sum((cfg.kernel_size - 1) * d for d in cfg.dilations))


def test_stride_config_validation():
    with pytest.raises(ModelError, match="body_stride must be one of"):
        StudentConfig(body_stride=5).validate()
    with pytest.raises(ModelError, match="shorter than one body step"):
        StudentConfig(body_stride=2, lookahead_ms=10).validate()
    with pytest.raises(ModelError, match="feat2bs_skip needs body_stride 1"):
        StudentConfig(body_stride=2, feat2bs_skip=True).validate()
    with pytest.raises(ModelError, match="multiple of 4"):
        StudentConfig(n_fft=322).validate()


def test_logit_bound_keeps_the_weight_gradient_alive_and_off_is_the_plain_sigmoid():
    from anytalk_rt.train_distill.student.model import weights_from_logits

    x = torch.tensor([-22.0, -3.0, 0.0, 3.0, 22.0], requires_grad=True)
    assert torch.equal(weights_from_logits(x, 0.0), torch.sigmoid(x))
    w = weights_from_logits(x, 8.0)
    v = w.detach()
    assert float(v.min()) > float(torch.sigmoid(torch.tensor(-8.0))) * 0.999 and float(v.max()) < 1.0
    assert abs(float(v[2]) - 0.5) < 1e-7 and abs(float(v[1]) - float(torch.sigmoid(torch.tensor(-3.0)))) < 0.02
    w[0].backward()
    plain = torch.tensor(-22.0, requires_grad=True)
    torch.sigmoid(plain).backward()
    # a saturated logit: the plain sigmoid's gradient is below Adam's eps; the bounded one is not
    assert float(plain.grad) < 1e-8 < 1e-6 < float(x.grad[0])
    cfg = StudentConfig(logit_bound=8.0)
    model = Student(cfg).eval()
    z = torch.full((1, 28, 5), -50.0)
    with torch.no_grad():
        model.feat2bs[2].bias.fill_(-30.0)
        assert float(model.decode(z)[1].min()) >= float(torch.sigmoid(torch.tensor(-8.0))) * 0.999
