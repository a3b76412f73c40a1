"""The Feat2BS refit sees its output as the student's graph makes it (gate, weight FIR), as the
run's own Feat2BS was trained (issue 24)."""
from __future__ import annotations

import numpy as np

from anytalk_rt.timebase import FPS, SAMPLE_RATE


def test_refit_rows_reproduce_the_graphs_output():
    """index/coef windows over per-frame Feat2BS weights give the exported graph's weights."""
    import torch

    from anytalk_rt.export.retarget import load_source_run
    from anytalk_rt.export.retarget_post import combine, gates_weights, graph_windows, post_taps
    from anytalk_rt.train_distill.student.model import weights_from_logits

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
        per_frame = weights_from_logits(src.feat2bs(z), src.cfg.logit_bound).numpy()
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
