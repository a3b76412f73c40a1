"""ONNX export: checker, size, card in metadata and next to the graph, parity, loud failures, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
torch = pytest.importorskip("torch")

from anytalk_rt.errors import ModelError  # noqa: E402
from anytalk_rt.export.onnx_export import (  # noqa: E402
    PARITY_ATOL, _session, export_run, parity_check, stream_onnx, speech_like_signal)
from anytalk_rt.modelcard import METADATA_KEY, ModelCard  # noqa: E402
from anytalk_rt.train_distill.student.checkpoint import load_checkpoint  # noqa: E402


def test_exported_graph_is_valid_small_and_carries_its_card(exported_model, random_run):
    proto = onnx.load(str(exported_model))
    onnx.checker.check_model(proto)
    assert exported_model.stat().st_size <= 2_000_000
    props = {p.key: p.value for p in proto.metadata_props}
    embedded = ModelCard.from_json(props[METADATA_KEY])
    side = ModelCard.load(exported_model.with_suffix(".json"))
    assert embedded == side
    _, cfg, _ = load_checkpoint(random_run / "checkpoint.pt")
    assert side.sample_rate == 16000 and side.hop == 160 and side.output_rate == 100
    assert side.lookahead_ms == cfg.lookahead_ms and side.lookahead_frames == cfg.lookahead_frames
    assert side.shape_names == cfg.shape_names and side.rig_id == cfg.rig_id
    assert side.feature_std == pytest.approx(cfg.feat_std)
    assert side.receptive_field_frames == cfg.receptive_field_frames == cfg.body_receptive_field + 4
    assert side.states["state_smooth"] == [1, cfg.channels, 4]
    assert side.states["state_pcm"] == [1, cfg.history_samples]
    names_in = [i.name for i in proto.graph.input]
    names_out = [o.name for o in proto.graph.output]
    assert names_in == ["pcm", *side.states] and names_out == ["feat", "weights", *side.state_output_names]
    assert "anytalk_rt.export_args" in props


def test_parity_holds_for_any_chunking(exported_model, random_run):
    model, _, _ = load_checkpoint(random_run / "checkpoint.pt")
    card = ModelCard.load(exported_model.with_suffix(".json"))
    sess = _session(exported_model.read_bytes())
    x = speech_like_signal(2.0, seed=9)
    with torch.no_grad():
        ref = model(torch.from_numpy(x)[None])[1][0].numpy()
    for chunks in ([1], [7], [3, 50, 1], [400]):
        _, w = stream_onnx(sess, card, x, chunks)
        assert np.abs(w - ref).max() <= PARITY_ATOL / 10


def test_parity_check_fails_loudly_for_a_different_model(exported_model, random_run):
    model, _, _ = load_checkpoint(random_run / "checkpoint.pt")
    with torch.no_grad():
        model.feat2bs[2].bias.add_(0.05)  # the graph no longer matches this model
    card = ModelCard.load(exported_model.with_suffix(".json"))
    with pytest.raises(ModelError, match="differs from PyTorch"):
        parity_check(model, _session(exported_model.read_bytes()), card)


def test_export_errors_leave_nothing(tmp_path, random_run):
    with pytest.raises(ModelError, match="does not exist"):
        export_run(random_run, tmp_path / "missing" / "m.onnx")
    with pytest.raises(ModelError, match="no checkpoint.pt"):
        export_run(tmp_path, tmp_path / "m.onnx")
    with pytest.raises(ModelError, match="needs --data"):
        export_run(random_run, tmp_path / "m.onnx", int8=True)
    with pytest.raises(ModelError, match=r"\.onnx"):
        export_run(random_run, tmp_path / "m.bin")
    assert list(tmp_path.iterdir()) == []


def test_cli_export(tmp_path, random_run, capsys):
    from anytalk_rt.cli import main

    out = tmp_path / "cli.onnx"
    assert main(["export", str(random_run), "-o", str(out)]) == 0
    assert out.is_file() and json.loads(out.with_suffix(".json").read_text())["format"] == "anytalk-rt-student"
    assert "parity" in capsys.readouterr().out
    assert main(["export", str(tmp_path / "nope"), "-o", str(out)]) == 2


def test_weight_smoothing_layout_exports_and_streams_like_offline(tmp_path):
    """The features FIR + gate + weight FIR layout: export (its parity check runs inside),
    the extra state in the card and graph, and the runtime engine == PyTorch offline."""
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.train_distill.student.checkpoint import save_checkpoint
    from fixtures_model import make_random_student

    model = make_random_student(7, smooth_on="features", speech_gate=True, gate_weights=True,
                                smooth_sigma_frames=1.5, smooth_half_width=3, smooth_weights_sigma=1.0,
                                smooth_weights_half_width=2)
    run = tmp_path / "run"
    save_checkpoint(run / "checkpoint.pt", model, {"note": "random init (tests)"})
    out = tmp_path / "m.onnx"
    export_run(run, out)
    card = ModelCard.load(out.with_suffix(".json"))
    assert card.states["state_smooth_weights"] == [1, 52, 4]
    assert card.receptive_field_frames == model.cfg.body_receptive_field + 6 + 4
    x = speech_like_signal(2.0, seed=11)
    with torch.no_grad():
        ref = model(torch.from_numpy(x)[None], n_frames=len(x) // 160)[1][0].numpy()
    eng = StreamingEngine(out)
    assert np.abs(eng.frames(x, 16000).weights - ref).max() <= 1e-5
    parts = [eng.push(x[i:i + 333], 16000).weights for i in range(0, len(x), 333)]
    w = np.concatenate(parts + [eng.flush().weights])
    assert w.shape == ref.shape
    assert np.abs(w - ref).max() <= 1e-5
