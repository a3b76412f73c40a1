"""The Feat2BS refit sees its output as the student's graph makes it (gate, weight FIR) and
charges open lips where the closure check looks (issue 24)."""
from __future__ import annotations

import numpy as np

from anytalk_rt.timebase import FPS, SAMPLE_RATE


def test_refit_rows_reproduce_the_graphs_output():
    """index/coef windows over per-frame Feat2BS weights give the exported graph's weights."""
    import torch

    from anytalk_rt.export.retarget import load_source_run
    from anytalk_rt.export.retarget_post import combine, gates_weights, graph_windows, post_taps

    src, _ = load_source_run(None)  # the shipped checkpoint: gated weights and a 3-tap FIR
    taps = post_taps(src)
    assert len(taps) > 1 and gates_weights(src)
    rng = np.random.default_rng(0)
    t = np.arange(SAMPLE_RATE) / SAMPLE_RATE
    pcm = (0.2 * np.sin(2 * np.pi * 180 * t) * (t > 0.3) + 0.01 * rng.standard_normal(len(t))).astype(np.float32)
    n = len(pcm) // (SAMPLE_RATE // FPS)
    with torch.no_grad():
        feat, weights, gate_logit = src(torch.from_numpy(pcm)[None], n_frames=n, return_gate=True)
        z = feat[0].reshape(n, -1) / src.feat_std.reshape(-1)
        per_frame = torch.sigmoid(src.feat2bs(z)).numpy()
    index, coef = graph_windows(n, taps, torch.sigmoid(gate_logit[0]).numpy())
    graph = weights[0].numpy()
    rows = combine(per_frame[index], coef)
    k = len(taps) - 1  # the first frames' history is the graph's own lead-in, counted as 0 here
    np.testing.assert_allclose(rows[k:], graph[k:], atol=2e-5)
    np.testing.assert_allclose(rows[:k], graph[:k], atol=1e-3)
    # the per-frame map alone is not what the model outputs (the old refit's assumption)
    assert np.abs(per_frame - graph).max() > 1e-2


def test_graph_windows_zero_history_and_identity_rows():
    from anytalk_rt.export.retarget_post import frame_windows, graph_windows

    taps = np.array([0.25, 0.5, 0.25], np.float32)
    index, coef = graph_windows(4, taps, np.array([1.0, 0.5, 1.0, 0.0]))
    np.testing.assert_array_equal(index[0], [0, 0, 0])
    np.testing.assert_allclose(coef[0], [0.0, 0.0, 0.25])  # nothing before the first frame
    np.testing.assert_array_equal(index[3], [1, 2, 3])
    np.testing.assert_allclose(coef[3], [0.125, 0.5, 0.0])
    index, coef = frame_windows(3, 3)
    np.testing.assert_array_equal(index[:, -1], [0, 1, 2])
    np.testing.assert_allclose(coef.sum(1), 1.0)


def test_closure_hinge_rows_are_the_checks_midpoints():
    from anytalk_rt.export.retarget_fit import _bilabial_middles
    from anytalk_rt.train_distill.teacher.metrics import _midframe

    phones = [("sil", 0.0, 0.1), ("P", 0.1, 0.15), ("AA", 0.15, 0.3), ("M", 0.3, 0.42)]
    m = _bilabial_middles(phones, 50, 100.0)
    for s, e in ((0.1, 0.15), (0.3, 0.42)):
        k = _midframe(s, e, 100.0, 50)
        assert m[k - 1:k + 2].tolist() == [1.0, 1.0, 1.0]
    assert m.sum() == 6


def test_closure_hinge_closes_the_fit_where_the_check_looks(second_rig, tiny_teacher_set, random_run, tmp_path):
    from anytalk_rt.export.retarget import retarget
    from anytalk_rt.export.retarget_config import RetargetConfig

    def fit(close_weight: float) -> dict:
        cfg = RetargetConfig(minutes=0.0, min_steps=60, max_steps=60, max_clips=6, close_weight=close_weight)
        return retarget(second_rig, tiny_teacher_set, tmp_path / f"c{close_weight}", random_run, cfg,
                        progress=False).report["fit"]

    base, closed = fit(0.0), fit(20.0)
    assert closed["closure_gap_rel"] < 0.8 * base["closure_gap_rel"], (closed, base)
