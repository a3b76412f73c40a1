"""Model fixtures other areas may reuse: the shipped ONNX models, a random-init run and its export.

``lowlatency_model`` / ``default_model``: paths of the built-in ONNX models shipped in the
package (body step 1 and 3 hops). Runtime tests that only need *a* model use these, so a base
install (no torch) can run them.

``random_run``: a run directory (``checkpoint.pt`` + ``config.json``) holding a seeded,
untrained :class:`~anytalk_rt.train_distill.student.model.Student` whose input normalisation is
set from a speech-like test signal, so its outputs vary with the audio.
``exported_model``: that run exported with :func:`anytalk_rt.export.onnx_export.export_run`
(path of the ``.onnx``; the ``.json`` card lies next to it). Both are session-scoped.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from anytalk_rt.runtime.models import builtin_model_path


@pytest.fixture(scope="session")
def lowlatency_model():
    """Path of the shipped low-latency model (20 ms lookahead, body every hop)."""
    return builtin_model_path("lowlatency")


@pytest.fixture(scope="session")
def default_model():
    """Path of the shipped default model (70 ms lookahead, body once per 3 hops)."""
    return builtin_model_path("default")


def make_random_student(seed: int = 0, **overrides):
    """A seeded random-init Student with data-derived mel normalisation (skips without torch)."""
    torch = pytest.importorskip("torch")

    from anytalk_rt.export.onnx_export import speech_like_signal
    from anytalk_rt.train_distill.student.config import StudentConfig
    from anytalk_rt.train_distill.student.model import Student

    torch.manual_seed(seed)
    model = Student(StudentConfig(**overrides))
    with torch.no_grad():
        frames = model.frames(torch.from_numpy(speech_like_signal(3.0, seed=seed + 1))[None])
        lm = model.frontend.log_mel(frames)[0]
    model.set_normalisation(mel_mean=lm.mean(0).numpy(), mel_std=lm.std(0).clamp_min(1e-3).numpy(),
                            feat_std=np.linspace(0.01, 0.05, 28))
    return model.eval()


@pytest.fixture(scope="session")
def random_run(tmp_path_factory):
    """A run directory with a random-init student checkpoint (and its config.json)."""
    pytest.importorskip("torch")
    from anytalk_rt.train_distill.student.checkpoint import save_checkpoint

    run = tmp_path_factory.mktemp("student_run")
    model = make_random_student(0)
    save_checkpoint(run / "checkpoint.pt", model, {"note": "random init (tests)"})
    (run / "config.json").write_text(json.dumps(model.cfg.to_dict(), indent=2))
    return run


@pytest.fixture(scope="session")
def exported_model(random_run, tmp_path_factory):
    """Path of ``random_run`` exported to ONNX (card ``.json`` next to it)."""
    pytest.importorskip("torch")
    from anytalk_rt.export.onnx_export import export_run

    out = tmp_path_factory.mktemp("student_onnx") / "model.onnx"
    export_run(random_run, out)
    return out


@pytest.fixture(scope="session")
def exported_stride2_model(tmp_path_factory):
    """A random-init student whose body runs once per two hops (``body_stride=2``,
    60 ms lookahead, the shipped layout's FIRs and gate), exported to ONNX."""
    pytest.importorskip("torch")
    from anytalk_rt.export.onnx_export import export_run
    from anytalk_rt.train_distill.student.checkpoint import save_checkpoint

    run = tmp_path_factory.mktemp("student_run_stride2")
    model = make_random_student(5, body_stride=2, lookahead_ms=60, dilations=[1, 2, 4, 8, 16, 16],
                                smooth_on="features", speech_gate=True, gate_weights=True,
                                smooth_sigma_frames=2.0, smooth_half_width=4,
                                smooth_weights_sigma=0.7, smooth_weights_half_width=1)
    save_checkpoint(run / "checkpoint.pt", model, {"note": "random init, stride 2 (tests)"})
    (run / "config.json").write_text(json.dumps(model.cfg.to_dict(), indent=2))
    out = run / "model.onnx"
    export_run(run, out)
    return out
