"""``live`` argument checks (issues 25.6, 25.9): one-line errors, exit 2, before anything
starts (no model load, no recording file)."""
from __future__ import annotations

import pytest

from anytalk_rt.cli import main


def _fails_in_one_line(argv: list[str], capsys, words: str) -> None:
    assert main(["live", *argv]) == 2
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and words in err[0], cap.err
    assert cap.out == ""


@pytest.mark.parametrize("rate", ["-5", "0"])
def test_samplerate_must_be_positive(rate, capsys, tmp_path):
    rec = tmp_path / "rec.csv"
    _fails_in_one_line(["--samplerate", rate, "--record", str(rec)], capsys,
                       f"--samplerate must be a positive rate in Hz (e.g. 48000), got {rate}")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("target", ["", "  "])
def test_empty_osc_target_is_an_error_not_the_default(target, capsys, tmp_path):
    rec = tmp_path / "rec.csv"
    _fails_in_one_line(["--osc", target, "--input-wav", "missing.wav", "--record", str(rec)],
                       capsys, f"--osc {target!r}: empty target; write HOST:PORT")
    assert not list(tmp_path.iterdir())


def test_an_empty_target_among_good_ones_is_refused_too(capsys):
    _fails_in_one_line(["--osc", "127.0.0.1:9000", "--protocol", "osc", "--osc", "",
                        "--protocol", "vmc"], capsys, "--osc '': empty target")


def test_model_takes_a_built_in_name_a_folder_or_a_file_as_wav2csv_does(tmp_path, capsys):
    import argparse

    from anytalk_rt.runtime.cli_live import _model_path
    from anytalk_rt.runtime.models import builtin_model_path

    def path(model, lookahead=None):
        return _model_path(argparse.Namespace(model=model, lookahead=lookahead))

    low = builtin_model_path("lowlatency")
    assert path("lowlatency") == low == path(None, "low")
    assert path(str(low.parent)) == builtin_model_path("default")  # a folder holding default.onnx
    assert path(str(low)) == low
    _fails_in_one_line(["--model", str(tmp_path / "nope.onnx")], capsys, "model file not found")
