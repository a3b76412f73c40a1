"""Model card refusals: real card files and a real ONNX model with a tampered embedded card,
through the CLI (one-line error, exit 2, no output file)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from anytalk_rt.cli import main
from anytalk_rt.errors import ModelError
from anytalk_rt.modelcard import CARD_VERSION, METADATA_KEY, ModelCard

MODELS = Path(__file__).resolve().parents[1] / "anytalk_rt" / "models"
EXAMPLE_WAV = Path(__file__).resolve().parents[1] / "anytalk_rt" / "data" / "example.wav"


def _card_dict() -> dict:
    return json.loads((MODELS / "default.json").read_text(encoding="utf-8"))


def _newer(d: dict) -> dict:
    return {**d, "format_version": CARD_VERSION + 1}


def _duplicate(d: dict) -> dict:
    names = list(d["shape_names"])
    names[3] = names[0]  # same length, one name twice
    return {**d, "shape_names": names}


def _one_line(msg: str) -> str:
    assert "\n" not in msg.strip(), msg
    return msg


def test_card_file_with_newer_format_version_is_refused(tmp_path):
    p = tmp_path / "card.json"
    p.write_text(json.dumps(_newer(_card_dict())), encoding="utf-8")
    with pytest.raises(ModelError) as e:
        ModelCard.load(p)
    msg = _one_line(str(e.value))
    assert str(p) in msg and f"format_version {CARD_VERSION + 1}" in msg
    assert "upgrade anytalk-rt" in msg


def test_card_file_with_duplicate_shape_names_is_refused(tmp_path):
    d = _duplicate(_card_dict())
    p = tmp_path / "card.json"
    p.write_text(json.dumps(d), encoding="utf-8")
    with pytest.raises(ModelError) as e:
        ModelCard.load(p)
    msg = _one_line(str(e.value))
    assert str(p) in msg and repr(d["shape_names"][0]) in msg and "distinct" in msg


@pytest.mark.parametrize("tamper, words", [(_newer, "newer than this anytalk-rt"),
                                           (_duplicate, "must be distinct")])
def test_wav2csv_refuses_a_model_with_a_bad_embedded_card(tmp_path, capsys, tamper, words):
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(MODELS / "default.onnx"))
    for prop in model.metadata_props:
        if prop.key == METADATA_KEY:
            prop.value = json.dumps(tamper(json.loads(prop.value)))
    bad = tmp_path / "bad.onnx"
    onnx.save(model, str(bad))
    shutil.copy(EXAMPLE_WAV, tmp_path / "in.wav")
    out = tmp_path / "out.csv"
    assert main(["wav2csv", str(tmp_path / "in.wav"), "--model", str(bad), "-o", str(out),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and words in err[0], err
    assert "bad.onnx" in err[0]
    assert not out.exists()
