"""``anytalk-rt eval``: an exported model measured on a teacher set through the runtime path."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.cli import main
from anytalk_rt.timebase import FPS, SAMPLE_RATE
from anytalk_rt.train_distill.student.eval_report import best_lag, match_shapes, pearson, report_lines
from anytalk_rt.train_distill.student.evaluate import evaluate_model, stillness
from anytalk_rt.train_distill.teacher.store import TeacherSet
from anytalk_rt.train_distill.teacher.store_writer import TeacherSetWriter


def _write_set(out: Path, shape_names: list[str], rig_id: str, n_clips: int, split: str = "train") -> Path:
    """A small set written with the real store writer from the synthetic training clips."""
    from fixtures_train import make_synthetic_clip

    rng = np.random.default_rng(7)
    with TeacherSetWriter(out, rig_id=rig_id, shape_names=shape_names, fps=FPS, seed=0,
                          source="test") as wr:
        for i in range(n_clips):
            audio, feat, w, phones = make_synthetic_clip(rng, 140.0, duration=2.0)
            w = w[:, :len(shape_names)]
            wr.write_clip(f"c{i}", audio, feat, w, w, phones,
                          {"voice": "v", "speaker": "v", "split": split, "text": "toy"})
    return out


@pytest.fixture(scope="module")
def val_report(tiny_teacher_set, exported_model) -> dict:
    return evaluate_model(exported_model, tiny_teacher_set, split="val")


def test_report_counts_and_sections(val_report, tiny_teacher_set):
    ts = TeacherSet(tiny_teacher_set)
    val = [ts.entry(i) for i in ts.ids("val")]
    r = val_report
    assert r["n_clips"] == len(val) > 0
    assert r["n_frames"] == sum(e["n_frames"] for e in val)
    assert [c["clip_id"] for c in r["clips"]] == [e["clip_id"] for e in val]
    assert [c["n_frames"] for c in r["clips"]] == [e["n_frames"] for e in val]
    assert r["frame_alignment"]["clips_with_length_mismatch"] == 0
    assert r["shapes"] == {"model": 52, "set": 52, "shared": 52, "status": "all", "unmatched_model": []}
    assert r["student"]["n_frames"] == r["teacher"]["n_frames"] == r["n_frames"]
    assert r["student"]["closure"]["n"] == r["teacher"]["closure"]["n"] > 0
    # A random-init student is not the teacher: the two sections must differ.
    assert r["student"]["jerk"]["gap_sum"] != r["teacher"]["jerk"]["gap_sum"]
    assert r["student"]["jerk"]["relative_to_reference"] is not None
    lg = r["lip_gap"]
    assert lg["pearson"] is not None and -1.0 <= lg["pearson"] <= 1.0
    assert lg["mae_rel"] > 0
    assert r["features"]["feat_error"] > 0 and r["weights"]["mae"] > 0
    assert set(r["weights"]["per_shape"]) == set(ARKIT_52)
    assert r["not_measured"] == []
    text = "\n".join(report_lines(r))
    assert "lip-gap correlation" in text and "student" in text and "teacher" in text


def test_splits_and_max_clips(tiny_teacher_set, exported_model):
    ts = TeacherSet(tiny_teacher_set)
    r = evaluate_model(exported_model, tiny_teacher_set, split="all", max_clips=3)
    assert r["n_clips"] == 3 and [c["clip_id"] for c in r["clips"]] == ts.ids()[:3]
    r = evaluate_model(exported_model, tiny_teacher_set, split="train", max_clips=2)
    assert [c["clip_id"] for c in r["clips"]] == ts.ids("train")[:2]


def test_student_figures_by_engine(tiny_teacher_set, exported_model):
    """Per-engine figures: the clips of each TTS engine (or corpus) merged on their own."""
    ts = TeacherSet(tiny_teacher_set)
    r = evaluate_model(exported_model, tiny_teacher_set, split="all")
    by = r["student_by_engine"]
    engines = {e["clip_id"]: e.get("engine") or e.get("source") or "other" for e in ts.manifest}
    assert sorted(by) == sorted(set(engines.values()))
    assert sum(x["clips"] for x in by.values()) == r["n_clips"]
    for x in by.values():
        assert set(x) == {"clips", "closure", "opening", "silence", "jerk_vs_teacher"}
    if len(by) == 1:  # one engine: its figures are the whole report's
        (x,) = by.values()
        assert x["closure"] == r["student"]["closure"]["fraction"]
    lines = report_lines(r)
    assert all(any(ln.strip().startswith(f"{e}: ") for ln in lines) for e in by)


def test_runtime_frames_are_the_teacher_grid(tiny_teacher_set, exported_model):
    """convert(fps=FPS) is the model-rate output itself: frame i at i/FPS s, teacher's frame count."""
    from anytalk_rt.runtime.engine import StreamingEngine

    ts = TeacherSet(tiny_teacher_set)
    c = ts.clip(ts.ids("val")[0])
    eng = StreamingEngine(exported_model)
    times, w, _ = eng.convert(c.audio, c.sample_rate, fps=c.fps)
    fr = eng.frames(c.audio, c.sample_rate)
    assert w.shape[0] == c.weights.shape[0] == len(fr)
    np.testing.assert_allclose(times, np.arange(len(times)) / float(FPS))
    np.testing.assert_allclose(fr.times, times, atol=1e-9)
    np.testing.assert_allclose(w, np.clip(fr.weights, 0, 1), atol=1e-6)


def test_builtin_model_lip_gap_is_aligned(tiny_teacher_set):
    """A trained model's lip gap follows the teacher at lag 0 (+-2 frames): no frame offset."""
    r = evaluate_model("default", tiny_teacher_set, split="val")
    lg = r["lip_gap"]
    assert lg["pearson"] > 0.3
    assert abs(lg["best_lag_frames"]) <= 2


def test_pearson_and_best_lag():
    rng = np.random.default_rng(0)
    t = np.convolve(rng.normal(size=400), np.ones(5) / 5, "same")
    s = np.concatenate([np.zeros(3), t[:-3]])  # student 3 frames late
    assert pearson(t, t) == pytest.approx(1.0)
    assert pearson(t, -t) == pytest.approx(-1.0)
    assert pearson(t, np.zeros_like(t)) is None
    lag, r = best_lag([s[:200], s[200:]], [t[:200], t[200:]])
    assert lag == 3 and r > 0.99


def test_match_shapes_by_spelling():
    other = ["mouth_smile_left" if n == "mouthSmileLeft" else n for n in ARKIT_52]
    m = match_shapes(ARKIT_52, other)
    assert m.status == "all" and len(m.pairs) == 52
    m = match_shapes(ARKIT_52, ["A", "I", "U", "E", "O"])
    assert m.status == "none" and m.unmatched_model == list(ARKIT_52)
    m = match_shapes(["jawOpen", "Fcl_MTH_A"], ARKIT_52)
    assert m.status == "partial" and m.unmatched_model == ["Fcl_MTH_A"]
    w = np.array([[0.5, 0.9]], np.float32)
    ws = m.to_set_space(w)
    assert ws.shape == (1, 52) and ws[0, ARKIT_52.index("jawOpen")] == 0.5 and ws.sum() == 0.5


def test_other_rig_says_what_cannot_be_measured(tmp_path, exported_model):
    data = _write_set(tmp_path / "vrm_set", ["A", "I", "U"], "vrm-test", 2)
    r = evaluate_model(exported_model, data, split="all")
    assert r["shapes"]["status"] == "none"
    assert r["weights"] is None and r["student"] is None and r["lip_gap"] is None
    assert r["features"] is not None  # rig-independent: still measured
    notes = " ".join(r["not_measured"])
    assert "none of the model's 52 shapes" in notes and "--rig" in notes
    assert any(line.startswith("not measured:") for line in report_lines(r))


def test_stillness_on_silence(exported_model):
    r = stillness(exported_model, np.zeros(SAMPLE_RATE, np.float32), SAMPLE_RATE)
    assert r["n_frames"] == FPS  # one second
    assert 0.0 <= r["still_fraction"] <= 1.0 and np.isfinite(r["max_gap_rel"]) and r["max_speed"] >= 0
    assert r["busiest_shape"] in ARKIT_52


def test_cli_json_and_atomic_out(tiny_teacher_set, exported_model, tmp_path, capsys):
    out = tmp_path / "reports" / "report.json"
    out.parent.mkdir()
    assert main(["eval", "--model", str(exported_model), "--data", str(tiny_teacher_set), "--json",
                 "--quiet", "--max-clips", "2", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    printed = json.loads(cap.out)
    assert printed == json.loads(out.read_text())
    assert printed["n_clips"] == 2 and printed["split"] == "val"
    assert sorted(p.name for p in out.parent.iterdir()) == ["report.json"]  # no temp file left
    assert cap.err == ""  # --quiet: no progress bar
    assert main(["eval", "--model", str(exported_model), "--data", str(tiny_teacher_set),
                 "--max-clips", "1"]) == 0
    cap = capsys.readouterr()
    assert "lip-gap correlation" in cap.out and "evaluating" in cap.err  # the table; tqdm on stderr


def _bad_cases(tmp: Path, tiny: Path, model: Path) -> dict[str, list[str]]:
    not_a_set = tmp / "plain"
    not_a_set.mkdir()
    junk = tmp / "junk.onnx"
    junk.write_bytes(b"not a model")
    ckpt = tmp / "checkpoint.pt"
    ckpt.write_bytes(b"x")
    train_only = _write_set(tmp / "train_only", list(ARKIT_52), "facecap", 1, split="train")
    d, m = ["--data", str(tiny)], ["--model", str(model)]
    return {
        "missing set": ["--data", str(tmp / "nope")] + m,
        "not a set": ["--data", str(not_a_set)] + m,
        "unknown split": d + m + ["--split", "test"],
        "model not found": d + ["--model", str(tmp / "none.onnx")],
        "not onnx": d + ["--model", str(ckpt)],
        "unreadable onnx": d + ["--model", str(junk)],
        "no clip in split": ["--data", str(train_only)] + m,
        "bad max-clips": d + m + ["--max-clips", "0"],
        "out folder missing": d + m + ["--out", str(tmp / "no" / "r.json")],
        "model rig not found": d + m + ["--model-rig", str(tmp / "nope.glb")],
        "landmarks without model rig": d + m + ["--landmark-vertices", str(tmp / "ids.json")],
    }


def test_cli_bad_input_is_one_line_exit_2(tmp_path, tiny_teacher_set, exported_model, capsys):
    out = tmp_path / "report.json"
    for name, argv in _bad_cases(tmp_path, tiny_teacher_set, exported_model).items():
        extra = [] if "--out" in argv else ["--out", str(out)]
        assert main(["eval", *argv, *extra, "--quiet"]) == 2, name
        cap = capsys.readouterr()
        lines = cap.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, cap.err)
        assert cap.out == "", name
        assert not out.exists(), name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "junk.onnx", "plain",
                                                           "train_only"]


def test_failed_run_keeps_an_existing_report(tmp_path, tiny_teacher_set, exported_model, capsys):
    out = tmp_path / "report.json"
    out.write_text("old")
    assert main(["eval", "--model", str(exported_model), "--data", str(tiny_teacher_set),
                 "--split", "nope", "--out", str(out)]) == 2
    assert out.read_text() == "old"
    assert "error: unknown split" in capsys.readouterr().err


def test_eval_runs_without_torch(tiny_teacher_set):
    """The model is measured through onnxruntime only: torch is never imported."""
    import subprocess
    import sys

    code = ("import sys; from anytalk_rt.cli import main; "
            f"rc = main(['eval', '--data', {str(tiny_teacher_set)!r}, '--max-clips', '1', '--quiet', '--json']); "
            "assert rc == 0, rc; assert 'torch' not in sys.modules, 'torch imported'")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout)["n_clips"] == 1


# ------------------------------------------------------------------ --model-rig (retargeted models)
def _engine_gaps(model, data, rig):
    """Per val clip: (model's inner-lip gap on ``rig`` in its jaw gaps, teacher's on the built-in)."""
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.train_distill.teacher import metrics as M

    ts = TeacherSet(data)
    eng = StreamingEngine(model)
    rl_s, rl_t = RigLandmarks(rig), RigLandmarks(load_rig("builtin"))
    jg_s, jg_t = M.jaw_gap(rl_s), M.jaw_gap(rl_t)
    out = []
    for cid in ts.ids("val"):
        c = ts.clip(cid)
        _, w, _ = eng.convert(c.audio, c.sample_rate, fps=c.fps)
        n = min(len(w), len(c.weights))
        out.append((rl_s.inner_lip_gap(w[:n]) / jg_s, rl_t.inner_lip_gap(c.weights[:n]) / jg_t))
    return out


@pytest.fixture(scope="module")
def second_reports(retargeted_pair, tiny_teacher_set, second_rig) -> tuple[dict, dict]:
    """The model retargeted to second_rig, evaluated with and without --model-rig."""
    _ref, tgt, _rr, _tr = retargeted_pair
    with_rig = evaluate_model(tgt, tiny_teacher_set, split="val", model_rig=second_rig.source)
    plain = evaluate_model(tgt, tiny_teacher_set, split="val")
    return with_rig, plain


def test_model_rig_measures_the_student_on_its_own_rig(second_reports, retargeted_pair, tiny_teacher_set,
                                                       second_rig):
    r, plain = second_reports
    assert plain["student"] is None and plain["lip_gap"] is None
    assert "--model-rig" in " ".join(plain["not_measured"])
    assert r["model_rig"]["rig_id"] == second_rig.rig_id and r["model_rig"]["names"] == "exact"
    assert r["model_rig"]["landmarks"] == "given" and r["model_rig"]["rig_id_matches"]
    assert r["measured_on"]["student"] == second_rig.rig_id and r["measured_on"]["teacher"] == "facecap"
    # The teacher's report stays on the set's rig, exactly as without --model-rig.
    assert r["teacher"] == plain["teacher"]
    s = r["student"]
    assert s["n_frames"] == r["n_frames"]
    for k in ("closure", "opening", "silence"):
        assert s[k]["n"] == r["teacher"][k]["n"] and s[k]["fraction"] is not None
    assert r["weights"] is None and r["features"] == plain["features"]
    assert [n.split(":")[0] for n in r["not_measured"]] == ["weights"]
    # Lip gaps compared in jaw gaps of each rig: the same numbers computed by hand.
    gaps = _engine_gaps(retargeted_pair[1] / "model.onnx", tiny_teacher_set, second_rig)
    gs, gt = np.concatenate([a for a, _ in gaps]), np.concatenate([b for _, b in gaps])
    assert r["lip_gap"]["pearson"] == pytest.approx(pearson(gs, gt), abs=1e-6)
    assert r["lip_gap"]["mae_rel"] == pytest.approx(float(np.abs(gs - gt).mean()), rel=1e-5)

    def jerk(xs):
        d = np.concatenate([np.abs(np.diff(x, n=3)) for x in xs])
        return d.mean()

    want = jerk([a for a, _ in gaps]) / jerk([b for _, b in gaps])
    assert s["jerk"]["relative_to_reference"] == pytest.approx(want, rel=1e-5)
    text = "\n".join(report_lines(r))
    assert f"student measured on the model's rig {second_rig.rig_id}" in text and "n/a" not in text


def test_model_rig_jerk_ratio_is_in_each_rigs_jaw_gaps(second_reports, retargeted_pair, tiny_teacher_set,
                                                       second_rig, tmp_path):
    """A rig whose every shape moves twice as far (written as a rotated, scaled GLB) doubles the
    student's lip-gap jerk in mouth widths but not its jerk relative to the teacher."""
    import dataclasses

    from anytalk_rt.gltf_write import write_gltf

    r, _ = second_reports
    big = dataclasses.replace(second_rig, deltas=second_rig.deltas * 2.0)
    c, s = np.cos(0.05), np.sin(0.05)
    glb = write_gltf(tmp_path / "second_x2.glb", big, node_scale=4.0, node_translation=(0, 1.5, 0),
                     node_rotation=(s, 0.0, 0.0, c))
    r2 = evaluate_model(retargeted_pair[1], tiny_teacher_set, split="val", model_rig=glb)
    assert r2["model_rig"]["rig_id"] == "second_x2" and not r2["model_rig"]["rig_id_matches"]
    assert r2["model_rig"]["jaw_gap"] == pytest.approx(2 * r["model_rig"]["jaw_gap"], rel=1e-4)
    j, j2 = r["student"]["jerk"], r2["student"]["jerk"]
    assert j2["lip_gap"] == pytest.approx(2 * j["lip_gap"], rel=1e-4)
    assert j2["relative_to_reference"] == pytest.approx(j["relative_to_reference"], rel=1e-4)
    assert r2["lip_gap"]["pearson"] == pytest.approx(r["lip_gap"]["pearson"], abs=1e-5)
    assert r2["teacher"] == r["teacher"]


def test_model_rig_on_the_sets_own_rig_changes_nothing(val_report, tiny_teacher_set, exported_model):
    r = evaluate_model(exported_model, tiny_teacher_set, split="val", model_rig="builtin")
    assert r["model_rig"]["names"] == "exact" and r["model_rig"]["rig_id"] == "facecap"
    assert r["teacher"] == val_report["teacher"]
    for k in ("closure", "opening", "silence"):
        assert r["student"][k] == val_report["student"][k]
    assert r["student"]["jerk"]["relative_to_reference"] == pytest.approx(
        val_report["student"]["jerk"]["relative_to_reference"], rel=1e-9)
    for k, v in val_report["lip_gap"].items():
        assert r["lip_gap"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_model_rig_whose_shapes_are_not_the_models_is_a_one_line_error(retargeted_pair, tiny_teacher_set,
                                                                       exported_model, second_rig, capsys):
    from anytalk_rt.train_distill.student.evaluate import EvalError

    with pytest.raises(EvalError, match="the model's shapes are not this rig's"):
        evaluate_model(retargeted_pair[1], tiny_teacher_set, model_rig="builtin")
    for model, rig in ((retargeted_pair[1], "builtin"), (exported_model, second_rig.source)):
        assert main(["eval", "--model", str(model), "--data", str(tiny_teacher_set), "--quiet",
                     "--model-rig", str(rig)]) == 2
        cap = capsys.readouterr()
        lines = cap.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and "not this rig's" in lines[0], cap.err
        assert cap.out == ""


def test_cli_model_rig_json(retargeted_pair, tiny_teacher_set, second_rig, tmp_path, capsys):
    lm = tmp_path / "ids.json"
    lm.write_text(json.dumps([int(i) for i in second_rig.landmark_vertices]))
    assert main(["eval", "--model", str(retargeted_pair[1]), "--data", str(tiny_teacher_set), "--json",
                 "--quiet", "--max-clips", "1", "--model-rig", second_rig.source,
                 "--landmark-vertices", str(lm)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["model_rig"]["rig_id"] == second_rig.rig_id and r["student"]["closure"] is not None
