"""Shared pytest set-up.

Fixtures shared between test files live in ``tests/fixtures_<area>.py`` (one owner per
area); every such module is imported here so its fixtures are visible everywhere.

The runtime's test files (:data:`RUNTIME_TEST_FILES`) carry the ``runtime`` marker: they need
only a base install (no torch, no librosa; ``pytest -m runtime`` in one), and use the shipped
ONNX models; their tests that need torch skip without it.
"""
from __future__ import annotations

import importlib
import os
import pathlib
import sys

import pytest

# Deterministic and polite on 2-core CI machines.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
# Tests that import onnxruntime directly leave no telemetry files in the user's home either.
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

_here = pathlib.Path(__file__).parent
sys.path.insert(0, str(_here))
for _p in sorted(_here.glob("fixtures_*.py")):
    _mod = importlib.import_module(_p.stem)
    globals().update({k: v for k, v in vars(_mod).items() if not k.startswith("_")})

#: Test files of the base install (core + runtime): ``pytest -m runtime`` selects them.
RUNTIME_TEST_FILES = frozenset({
    "test_atomic.py", "test_audio_io.py", "test_builtin_models.py", "test_engine.py",
    "test_latency_probe.py", "test_layout.py", "test_live.py", "test_live_plan.py",
    "test_postprocess.py", "test_resample.py", "test_sinks.py", "test_wav2csv.py",
    "test_base_install.py", "test_sink_ifacialmocap.py", "test_sink_vtubestudio.py",
    "test_post_chain.py",
})


def pytest_collection_modifyitems(config, items):
    """Mark every test of :data:`RUNTIME_TEST_FILES` with ``runtime``."""
    for item in items:
        if item.path.name in RUNTIME_TEST_FILES:
            item.add_marker(pytest.mark.runtime)


def pytest_ignore_collect(collection_path, config):
    """With ``-m runtime``, do not even import the other test files.

    A base install (``.venv-base``) lacks torch and librosa, which those files may import at
    module level; collecting them would be an error before the marker filter applies.
    """
    if (config.getoption("markexpr", "") or "").strip() != "runtime":
        return None
    path = pathlib.Path(str(collection_path))
    if path.is_file() and path.name.startswith("test_") and path.suffix == ".py":
        return path.name not in RUNTIME_TEST_FILES or None
    return None
