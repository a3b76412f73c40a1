"""The shipped built-in models: present, small, honest cards, and the README main command."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52, LLF_CSV_COLUMNS
from anytalk_rt.runtime.models import BUILTIN_MODELS, builtin_model_path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "anytalk_rt" / "data" / "example.wav"


@pytest.mark.parametrize("name,max_lookahead", [("default", 100), ("lowlatency", 40)])
def test_builtin_model_card(name, max_lookahead):
    from anytalk_rt.runtime.engine import StreamingEngine

    path = builtin_model_path(name)
    assert path.stat().st_size <= 2 * 1024 * 1024, "ONNX model must stay <= 2 MB"
    card = StreamingEngine(path).card
    assert card.lookahead_ms <= max_lookahead
    assert list(card.shape_names) == list(ARKIT_52)
    assert card.rig_id == "facecap"
    # The validation report that goes with the model is shipped next to it.
    report = json.loads(path.with_suffix(".metrics.json").read_text())
    assert report["headline"]


def test_readme_main_command_converts_the_example(tmp_path):
    """`anytalk-rt wav2csv anytalk_rt/data/example.wav -o example.csv` on the default model."""
    readme = (ROOT / "README.md").read_text()
    assert "anytalk-rt wav2csv anytalk_rt/data/example.wav -o example.csv" in readme
    out = tmp_path / "example.csv"
    p = subprocess.run([sys.executable, "-m", "anytalk_rt", "wav2csv", str(EXAMPLE), "-o", str(out),
                        "--no-progress"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    import soundfile as sf

    duration = sf.info(str(EXAMPLE)).duration
    with out.open(newline="") as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == list(LLF_CSV_COLUMNS)
        rows = list(reader)
    assert len(rows) == math.ceil(duration * 60)
    jaw = np.array([float(r["JawOpen"]) for r in rows])
    assert ((jaw >= 0) & (jaw <= 1)).all()
    # Speech in the middle opens the jaw; the silent lead-in (0.3 s) leaves it nearly shut.
    assert jaw.max() > 0.2
    assert jaw[:6].max() < 0.1


def test_builtin_models_are_listed():
    assert set(BUILTIN_MODELS) == {"default", "lowlatency"}
