"""``bench student``: keys, the streaming-vs-offline split of the speedup, streamed == offline."""
from __future__ import annotations

import argparse

import pytest


def test_bench_student_reports_both_speedups(exported_model):
    pytest.importorskip("torch")
    from anytalk_rt.bench.student import add_arguments, measure

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--model", str(exported_model), "--seconds", "0.5", "--repeats", "1",
                         "--frames-per-call", "2"])
    res = measure(args)
    assert res["frames_per_call"] == 2
    assert res["speedup_vs_torch"] == res["speedup_vs_torch_streaming"]  # the paper's setting
    for key in ("speedup_vs_torch_offline", "speedup_vs_torch_streaming_k1", "rtf_onnx", "rtf_torch",
                "streaming_ms_per_hop", "streaming_ms_per_hop_torch", "streaming_ms_per_hop_k1"):
        assert res[key] > 0, key
    assert res["speedup_vs_torch_offline"] == pytest.approx(res["rtf_onnx"] / res["rtf_torch"])
    assert res["streaming_max_abs_diff"] <= 1e-5  # streaming output equals offline
    assert res["runtime_imports_torch"] is False and res["runtime_imports_librosa"] is False
    assert set(res["resampler_us_per_10ms"]) == {"48000", "44100"}
    assert all(v > 0 for v in res["resampler_us_per_10ms"].values())
    assert res["targets"] == {"rtf_onnx": 2000, "speedup_vs_torch": 5, "streaming_ms_per_hop": 0.1}
