"""Training recipes as data and ``--set`` overrides: the shipped recipes reproduce the shipped
checkpoints' recorded configs, every key is checked, and the CLI reports bad input in one line."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from types import SimpleNamespace

import pytest

torch = pytest.importorskip("torch")

from anytalk_rt.cli import main as cli_main  # noqa: E402
from anytalk_rt.train_distill.student import train as T  # noqa: E402
from anytalk_rt.train_distill.student.recipe import (RECIPES_DIR, RecipeError, all_keys, apply_recipe,  # noqa: E402
                                                     apply_set, load_recipe, recipe_names)
from anytalk_rt.train_distill.student.train_config import TrainConfig, TrainError  # noqa: E402

MODELS = Path(__file__).resolve().parents[1] / "anytalk_rt" / "models"
#: Recorded, but settings of the machine and the run, not knobs of the recipe.
RUN_SETTINGS = {"data", "out", "progress", "threads", "batch_workers"}
#: Knobs removed because both shipped configs left them off: the value they recorded.
REMOVED_OFF = {"gap_weight": 0.0, "gap_asym": 3.0, "vel_weight": 0.0, "jerk_mode": "absolute", "jerk_window": 5,
               "ema_decay": 0.0, "soft_targets": None, "soft_mix": 0.5, "feat2bs_fit_epochs": 0,
               "freeze_feat2bs": False, "focus_rounded": False}
#: Knobs newer than a shipped model (its checkpoint does not record them): its recipe leaves
#: them at their defaults, which are "off", i.e. what the code it was trained with did. Both
#: models were retrained with the current code (2026-12-24), so they record every knob.
PREDATES = {"default": {"train": set(), "student": set()},
            "lowlatency": {"train": set(), "student": set()}}
#: StudentConfig fields that come from the data, not from a recipe.
FROM_DATA = {"mel_mean", "mel_std", "feat_std", "n_shapes", "shape_names", "rig_id"}
#: A small student and batch so a run takes seconds on one thread (as tests/test_train.py).
TINY_RECIPE = {"recipe": "tiny", "version": 1,
               "train": {"epochs": 2, "batch": 16, "crop_s": 1.0, "context_s": 0.3, "val_crops": 16, "lr_max": 0.004},
               "student": {"channels": 32, "expand": 64, "dilations": [1, 2, 4, 1, 2, 4]}}


def _resolved(name: str) -> TrainConfig:
    return TrainConfig.from_dict({**apply_recipe(TrainConfig().to_dict(), load_recipe(name)), "data": "d", "out": "o"})


@pytest.mark.parametrize("name", ["default", "lowlatency"])
def test_the_shipped_recipes_resolve_to_the_shipped_checkpoints_configs(name):
    ck = torch.load(MODELS / f"{name}.checkpoint.pt", weights_only=False, map_location="cpu")
    recorded, cfg = ck["train_config"], _resolved(name)
    got = cfg.to_dict()
    predates = PREDATES[name]
    for key, value in recorded.items():
        if key in RUN_SETTINGS:
            continue
        if key in REMOVED_OFF:
            assert value == REMOVED_OFF[key], (name, key)
        else:
            assert got[key] == value, (name, key, got[key], value)
    defaults = TrainConfig().to_dict()
    assert set(got) - set(recorded) - RUN_SETTINGS == predates["train"]
    for key in predates["train"] - {"recipe"}:
        assert got[key] == defaults[key], (name, key)
    # the resolved student: every recorded architecture field, the newer ones at their (off) defaults
    data = SimpleNamespace(shape_names=ck["shape_names"], rig_id=ck["rig_id"])
    student = T.student_config(data, cfg).to_dict()
    card = json.loads((MODELS / f"{name}.json").read_text())["student_config"]  # the exported model's
    for recorded_student in (ck["config"], card):
        for key, value in recorded_student.items():
            if key not in FROM_DATA:
                assert student[key] == value, (name, key, student[key], value)
    from anytalk_rt.train_distill.student.config import StudentConfig

    plain = StudentConfig().to_dict()
    assert {k for k in student if k not in ck["config"]} == predates["student"]
    for key in predates["student"]:
        assert student[key] == plain[key], (name, key)
    provenance = {"name": name, "version": 1,
                  "sha256": hashlib.sha256((RECIPES_DIR / f"{name}.json").read_bytes()).hexdigest()}
    assert cfg.recipe == provenance
    if "recipe" in recorded:  # trained by `anytalk-rt train --recipe NAME` from this very file
        assert recorded["recipe"] == provenance
        assert json.loads((MODELS / f"{name}.json").read_text())["training_recipe"] == provenance


def test_recipes_hold_only_what_differs_from_the_defaults():
    assert {"default", "lowlatency"} <= set(recipe_names())
    plain = TrainConfig().to_dict()
    for name in ("default", "lowlatency"):
        r = load_recipe(name)
        assert all(plain[k] != v for k, v in r.train.items()), name


def test_a_recipe_file_is_checked_key_by_key(tmp_path):
    def write(d) -> Path:
        p = tmp_path / "r.json"
        p.write_text(json.dumps(d))
        return p

    r = load_recipe(write(TINY_RECIPE))
    assert r.name == "tiny" and r.train["epochs"] == 2 and r.student["channels"] == 32
    with pytest.raises(RecipeError, match=r"unknown key 'jerk_wieght' \(did you mean jerk_weight"):
        load_recipe(write({"recipe": "x", "version": 1, "train": {"jerk_wieght": 3}}))
    with pytest.raises(RecipeError, match="student: unknown key 'chanels'"):
        load_recipe(write({"recipe": "x", "version": 1, "student": {"chanels": 3}}))
    with pytest.raises(RecipeError, match="unknown key 'feat_std'"):  # from the data, not a recipe
        load_recipe(write({"recipe": "x", "version": 1, "student": {"feat_std": [1.0]}}))
    with pytest.raises(RecipeError, match="unknown recipe key"):
        load_recipe(write({"recipe": "x", "version": 1, "model": {}}))
    with pytest.raises(RecipeError, match="version 2 is not supported"):
        load_recipe(write({"recipe": "x", "version": 2}))
    with pytest.raises(RecipeError, match="no recipe 'defualt': the shipped ones are default"):
        load_recipe("defualt")
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(RecipeError, match="not valid JSON"):
        load_recipe(tmp_path / "bad.json")


def test_set_parses_each_value_by_its_field_type():
    base = TrainConfig().to_dict()
    d = base
    for a in ("epochs=7", "jerk_weight=2.5", "progress=false", "max_minutes=none", "max_clips=3",
              "student.dilations=1,2,4", "student.speech_gate=true", "augment.speed_range=0.9,1.1", "norm=l1"):
        d = apply_set(d, a)
    cfg = TrainConfig.from_dict(d)
    assert (cfg.epochs, cfg.jerk_weight, cfg.progress, cfg.max_minutes, cfg.max_clips, cfg.norm) == \
        (7, 2.5, False, None, 3, "l1")
    assert cfg.model == {"dilations": [1, 2, 4], "speech_gate": True} and cfg.augment == {"speed_range": [0.9, 1.1]}
    assert base["model"] == {}  # the input is not changed
    assert "jerk_weight" in all_keys() and "student.n_fft" in all_keys() and "augment.p_vtlp" in all_keys()
    with pytest.raises(RecipeError, match=r"unknown key 'jerk_wieght' \(did you mean jerk_weight"):
        apply_set(base, "jerk_wieght=3")
    with pytest.raises(RecipeError, match="unknown key 'student.lookahead_ms'"):  # a train knob
        apply_set(base, "student.lookahead_ms=20")
    with pytest.raises(RecipeError, match=r"epochs='3.5': expected an integer"):
        apply_set(base, "epochs=3.5")
    with pytest.raises(RecipeError, match="expected true or false"):
        apply_set(base, "progress=maybe")
    with pytest.raises(RecipeError, match="expected comma-separated integers"):
        apply_set(base, "student.dilations=1,x")
    with pytest.raises(RecipeError, match="expected KEY=VALUE"):
        apply_set(base, "epochs")
    with pytest.raises(RecipeError, match="unknown key 'model'"):  # sections are set key by key
        apply_set(base, "model={}")


def test_cli_errors_are_one_line(tmp_path, capsys):
    cases = [(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r")], "nope"),
             (["--out", str(tmp_path / "r")], "--data"),
             (["--data", str(tmp_path)], "--out"),
             (["--data", "d", "--out", str(tmp_path / "r"), "--set", "jerk_wieght=3"], "did you mean jerk_weight"),
             (["--data", "d", "--out", str(tmp_path / "r"), "--set", "epochs=many"], "expected an integer"),
             (["--data", "d", "--out", str(tmp_path / "r"), "--set", "norm=huber"], "norm must be"),
             (["--data", "d", "--out", str(tmp_path / "r"), "--recipe", "nosuch"], "no recipe 'nosuch'")]
    (tmp_path / "notaset").mkdir()
    cases.append((["--data", str(tmp_path / "notaset"), "--out", str(tmp_path / "r")], "not a teacher set"))
    for argv, needle in cases:
        rc = cli_main(["train", *argv])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.startswith("error:") and needle in err and "\n" not in err, (argv, err)
    assert not (tmp_path / "r").exists()


def test_help_names_the_recipes_and_list_keys_prints_every_knob(capsys):
    with pytest.raises(SystemExit) as ex:
        cli_main(["train", "--help"])
    assert ex.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "recipes shipped: default, lowlatency" in out and "anytalk-rt train --list-keys" in out
    assert cli_main(["train", "--list-keys"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(ln.startswith("  jerk_weight (float, default 0.0): Weight of a jerk penalty") for ln in lines)
    assert "[student]  (--set student.NAME=VALUE)" in lines and any(ln.startswith("  n_fft (int") for ln in lines)
    assert len([ln for ln in lines if ln.startswith("  ")]) == len(all_keys())


def test_cli_trains_from_a_recipe_file_and_the_run_records_it(train_teacher_set, tmp_path, capsys):
    recipe = tmp_path / "tiny.json"
    recipe.write_text(json.dumps(TINY_RECIPE))
    out = tmp_path / "run"
    rc = cli_main(["train", "--recipe", str(recipe), "--data", str(train_teacher_set), "--out", str(out),
                   "--seed", "3", "--set", "lookahead_ms=40", "--set", "epochs=1", "--no-progress"])
    assert rc == 0 and "recipe: tiny v1" in capsys.readouterr().out
    saved = json.loads((out / T.CONFIG_FILE).read_text())
    sha = hashlib.sha256(recipe.read_bytes()).hexdigest()
    assert saved["train"]["recipe"] == {"name": "tiny", "version": 1, "sha256": sha}
    assert saved["train"]["seed"] == 3 and saved["train"]["epochs"] == 1 and saved["student"]["lookahead_ms"] == 40
    assert saved["student"]["channels"] == 32
    ck = torch.load(out / T.CHECKPOINT, weights_only=False)
    assert ck["train_config"]["recipe"]["sha256"] == sha  # the checkpoint names its recipe too
    assert cli_main(["export", str(out), "-o", str(tmp_path / "m.onnx")]) == 0  # and so does the model card
    card = json.loads((tmp_path / "m.json").read_text())
    assert card["training_recipe"] == {"name": "tiny", "version": 1, "sha256": sha}
    with pytest.raises(TrainError, match="drop --recipe"):  # a run resumes with its own config
        from argparse import ArgumentParser

        from anytalk_rt.train_distill.student import cli_train

        p = ArgumentParser()
        cli_train.add_arguments(p)
        cli_train.resolve_config(p.parse_args(["--out", str(out), "--resume", "--recipe", "default"]))


def test_train_default_sh_trains_the_shipped_recipes(tmp_path):
    import subprocess

    script = Path(__file__).resolve().parents[1] / "scripts" / "train_default.sh"
    env = {"PATH": "/usr/bin:/bin", "DRY_RUN": "1"}
    out = subprocess.run(["bash", str(script), "SET", str(tmp_path), "--set", "jerk_weight=22"], env=env,
                         capture_output=True, text=True, check=True).stdout.splitlines()
    assert out == [f"anytalk-rt train --recipe {n} --data SET --out {tmp_path}/{n} --threads 1 --no-progress "
                   "--set jerk_weight=22" for n in ("default", "lowlatency")]
    (tmp_path / "default").mkdir()
    (tmp_path / "default" / T.STATE_FILE).write_bytes(b"")
    out = subprocess.run(["bash", str(script), "SET", str(tmp_path)], env={**env, "ONLY": "default"},
                         capture_output=True, text=True, check=True).stdout.splitlines()
    assert out == [f"anytalk-rt train --data SET --out {tmp_path}/default --resume --threads 1 --no-progress"]
