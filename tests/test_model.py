"""Student network: config, shapes, size, causality/lookahead, streaming == offline, checkpoints."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from anytalk_rt.errors import ModelError  # noqa: E402
from anytalk_rt.export.onnx_export import speech_like_signal as speechlike  # noqa: E402
from anytalk_rt.train_distill.model import (  # noqa: E402
    StreamingStudent, Student, StudentConfig, load_checkpoint, save_checkpoint)
from fixtures_model import make_random_student  # noqa: E402


def test_config_roundtrip_and_unknown_keys():
    cfg = StudentConfig(lookahead_ms=40, dilations=[1, 2])
    assert StudentConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ModelError, match="unknown keys"):
        StudentConfig.from_dict({**cfg.to_dict(), "chanels": 3})
    with pytest.raises(ModelError, match="multiple of the hop"):
        StudentConfig.from_dict({**cfg.to_dict(), "lookahead_ms": 45})
    with pytest.raises(ModelError, match="shape_names"):
        StudentConfig.from_dict({**cfg.to_dict(), "n_shapes": 3})


def test_defaults_and_low_latency_variant():
    cfg, low = StudentConfig(), StudentConfig.low_latency()
    assert cfg.sample_rate == 16000 and cfg.frame_rate == 100 and cfg.n_mels == 80
    assert cfg.lookahead_ms <= 100 and low.lookahead_ms <= 40
    assert (cfg.lookahead_frames, cfg.output_delay) == (8, 7)
    assert (low.lookahead_frames, low.output_delay) == (4, 3)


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


def test_front_end_matches_librosa_power_mel():
    librosa = pytest.importorskip("librosa")
    m = make_random_student(0)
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


@pytest.mark.parametrize("lookahead_ms", [80, 40])
def test_lookahead_is_exact(lookahead_ms):
    """Frame i changes when audio at i*hop + lookahead - 1 changes, never for later audio."""
    m = make_random_student(1, lookahead_ms=lookahead_ms)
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


def test_streaming_matches_offline_in_torch():
    m = make_random_student(2)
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
