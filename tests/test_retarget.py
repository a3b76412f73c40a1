"""Retargeting the student to a new rig, the rig checks and runtime name maps."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from anytalk_rt.errors import ModelError, RigError
from anytalk_rt.landmarks import RigLandmarks
from fixtures_retarget import rig_subset, write_vrm

NO_OPENING = ["Smile", "Frown", "Wide", "LipsPress", "Jaw_Fwd", "CheekBlow", "Blink", "Brows_Up"]


# ------------------------------------------------------------------ rig checks
def test_rig_without_mouth_opening_is_refused(second_rig, tiny_teacher_set, random_run, tmp_path):
    from anytalk_rt.export.retarget import retarget

    rig = rig_subset(second_rig, NO_OPENING, rig_id="noopen")
    with pytest.raises(RigError, match="no mouth-opening shape.*lower lip") as exc:
        retarget(rig, tiny_teacher_set, tmp_path / "m", random_run, progress=False)
    assert "\n" not in str(exc.value)
    assert not (tmp_path / "m").exists()  # refused before anything was written


def test_rig_that_cannot_close_lips_is_flagged(second_rig, tiny_teacher_set):
    from anytalk_rt.export.retarget_solve import solve_report, solve_set
    from anytalk_rt.train_distill.teacher.rig_checks import solve_mask
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    keep = [n for n in second_rig.names if n not in ("lipsClosed", "LipsRollIn", "ChinRaise")]
    rig = rig_subset(second_rig, keep, neutral_offset={"Mouth_Open": 0.5}, rig_id="agape")
    ts = TeacherSet(tiny_teacher_set)
    rl = RigLandmarks(rig)
    mask = solve_mask(rig)
    rep = solve_report(rig, rl, solve_set(rl, ts, mask, ts.ids()[:6], progress=False), mask)
    assert any(f.startswith("lips do not close") for f in rep["flags"]), rep["flags"]
    assert rep["bilabial_lip_gap_residual"] > 0.01  # outer lips stay more open than the teacher asks


def test_solve_report_lists_unused_and_unsolved_shapes(retargeted_pair):
    _ref, _tgt, _rr, rep = retargeted_pair
    assert set(rep["not_solved_shapes"]) == {"Blink", "Brows_Up"}  # eye/brow names stay out
    assert "Mouth_Open" in rep["solved_shapes"] and "Mouth_Open" not in rep["unused_shapes"]
    assert set(rep["unused_shapes"]) <= set(rep["solved_shapes"])
    assert rep["landmark_rms_all"] < 0.02  # mouth widths
    assert rep["flags"] == []
    assert rep["phonetic"]["closure"] >= 0.95
    assert rep["fit"]["steps"] == 1500 and rep["fit"]["val_lip_gap_corr"] >= 0.95  # held-out teacher features


# ------------------------------------------------------------------ retarget end to end
def test_retargeted_model_card_uses_the_rigs_names(retargeted_pair, second_rig):
    from anytalk_rt.modelcard import ModelCard

    _ref, tgt, _rr, rep = retargeted_pair
    card = ModelCard.load(tgt / "model.json")
    assert card.shape_names == second_rig.names and card.rig_id == second_rig.rig_id
    assert (tgt / "model.onnx").is_file() and (tgt / "run" / "checkpoint.pt").is_file()
    saved = json.loads((tgt / "retarget_report.json").read_text())
    assert saved["shape_names"] == second_rig.names and max(saved["export"]["parity_max_abs"].values()) < 1e-4
    assert card.metrics["retarget"]["rig_id"] == second_rig.rig_id


def test_lip_gap_on_new_rig_tracks_reference_on_held_out_audio(retargeted_pair, tiny_teacher_set,
                                                                builtin_rig, second_rig):
    """Both models share Audio2Feat; each Feat2BS was fitted on its own rig's solve."""
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ref, tgt, _rr, _tr = retargeted_pair
    ts = TeacherSet(tiny_teacher_set)
    val = ts.ids("val")
    assert val, "the tiny set has held-out clips"
    e_ref, e_tgt = StreamingEngine(ref), StreamingEngine(tgt)
    rl_ref, rl_tgt = RigLandmarks(builtin_rig), RigLandmarks(second_rig)
    g_ref, g_tgt = [], []
    for cid in val:
        audio = ts.clip(cid).audio
        fr_ref, fr_tgt = e_ref.frames(audio, 16000), e_tgt.frames(audio, 16000)
        np.testing.assert_allclose(fr_ref.feat, fr_tgt.feat, atol=1e-5)  # same Audio2Feat
        g_ref.append(rl_ref.inner_lip_gap(fr_ref.weights))
        g_tgt.append(rl_tgt.inner_lip_gap(fr_tgt.weights))
    corr = np.corrcoef(np.concatenate(g_ref), np.concatenate(g_tgt))[0, 1]
    assert corr >= 0.9, corr


def test_retarget_source_defaults_to_the_shipped_checkpoint(tmp_path):
    """Without --run the built-in default model's own checkpoint is the source; a missing
    run is a one-line ModelError naming it."""
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.models import builtin_model_path
    from anytalk_rt.export.retarget import load_source_run

    model, _ = load_source_run(None)
    card = StreamingEngine(builtin_model_path("default")).card
    assert model.cfg.lookahead_ms == card.lookahead_ms
    assert list(model.cfg.shape_names) == list(card.shape_names)
    with pytest.raises(ModelError, match="missing_run"):
        load_source_run(tmp_path / "missing_run")


def test_retarget_a_vrm_solves_over_its_groups(second_rig, tiny_teacher_set, tmp_path):
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.export.retarget_solve import solve_report, solve_set
    from anytalk_rt.train_distill.teacher.rig_checks import check_rig, solve_mask
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    rig = load_rig(write_vrm(tmp_path / "av.vrm", second_rig, "1.0"))
    rl = RigLandmarks(rig)
    mask = solve_mask(rig)
    check_rig(rig, rl, mask)
    ts = TeacherSet(tiny_teacher_set)
    rep = solve_report(rig, rl, solve_set(rl, ts, mask, ts.ids()[:4], progress=False), mask)
    assert rep["solved_shapes"] == ["aa", "ih", "ou", "ee", "oh"] and rep["not_solved_shapes"] == ["blink"]
    assert rep["phonetic"]["opening"] >= 0.8 and rep["phonetic"]["closure"] >= 0.9


# ------------------------------------------------------------------ runtime
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "anytalk_rt", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_wav2csv_with_model_dir_writes_rig_names(retargeted_pair, tiny_teacher_set, tmp_path, second_rig):
    import soundfile as sf

    from anytalk_rt.train_distill.teacher.store import TeacherSet

    _ref, tgt, _rr, _tr = retargeted_pair
    ts = TeacherSet(tiny_teacher_set)
    wav = tmp_path / "a.wav"
    sf.write(wav, ts.clip(ts.ids("val")[0]).audio, 16000)
    r = _cli("wav2csv", wav, "-o", tmp_path / "a.csv", "--model", tgt, "--no-progress")
    assert r.returncode == 0, r.stderr
    rows = list(csv.reader((tmp_path / "a.csv").open()))
    assert rows[0] == ["time"] + second_rig.names  # plain is the default for non-ARKit models
    r = _cli("wav2csv", wav, "-o", tmp_path / "b.csv", "--model", tgt, "--format", "llf")
    assert r.returncode == 2 and "use --format plain" in r.stderr and not (tmp_path / "b.csv").exists()


def test_name_map_applies_to_arkit_model_output(exported_model, tmp_path):
    import soundfile as sf

    from anytalk_rt.export.onnx_export import speech_like_signal

    wav = tmp_path / "s.wav"
    sf.write(wav, speech_like_signal(1.5), 16000)
    mp = tmp_path / "map.json"
    mp.write_text(json.dumps({"MTH_Open": {"jawOpen": 1.0}, "Smile": {"mouthSmile_L": 0.5, "MouthSmileRight": 0.5},
                              "Blink_L": "eyeBlinkLeft"}))
    assert _cli("wav2csv", wav, "-o", tmp_path / "src.csv", "--model", exported_model, "--format", "plain",
                "--no-progress").returncode == 0
    r = _cli("wav2csv", wav, "-o", tmp_path / "m.csv", "--model", exported_model, "--map", mp, "--no-progress")
    assert r.returncode == 0, r.stderr
    src = list(csv.DictReader((tmp_path / "src.csv").open()))
    got = list(csv.DictReader((tmp_path / "m.csv").open()))
    assert list(got[0]) == ["time", "MTH_Open", "Smile", "Blink_L"]
    for a, b in zip(src, got):
        assert float(b["MTH_Open"]) == pytest.approx(float(a["jawOpen"]), abs=2e-6)
        want = 0.5 * float(a["mouthSmileLeft"]) + 0.5 * float(a["mouthSmileRight"])
        assert float(b["Smile"]) == pytest.approx(want, abs=2e-6)
    mp.write_text(json.dumps({"X": {"notAShape": 1.0}}))
    r = _cli("wav2csv", wav, "-o", tmp_path / "x.csv", "--model", exported_model, "--map", mp)
    assert r.returncode == 2 and "not an ARKit blendshape" in r.stderr


def test_auto_name_map_matches_common_spellings():
    from anytalk_rt.runtime.namemap import apply_name_map, auto_name_map

    mapping, unmatched = auto_name_map(["JawOpen", "mouthSmile_L", "A", "oh", "Blink_R", "Tail_Wag"])
    assert mapping["JawOpen"] == {"jawOpen": 1.0} and mapping["mouthSmile_L"] == {"mouthSmileLeft": 1.0}
    assert mapping["A"] == {"jawOpen": 1.0} and "mouthFunnel" in mapping["oh"]
    assert mapping["Blink_R"] == {"eyeBlinkRight": 1.0} and unmatched == ["Tail_Wag"]
    from anytalk_rt.arkit import ARKIT_52

    w = np.zeros((2, 52), np.float32)
    w[1, ARKIT_52.index("jawOpen")] = 0.7
    out, names = apply_name_map(w, list(ARKIT_52), mapping)
    assert names[:3] == ["JawOpen", "mouthSmile_L", "A"] and out[1, 0] == pytest.approx(0.7)
    assert out[0].max() == 0.0


def test_cli_write_map(tmp_path, second_rig):
    vrm = write_vrm(tmp_path / "av.vrm", second_rig, "0.x")
    r = _cli("retarget", "--rig", vrm, "--write-map", tmp_path / "map.json")
    assert r.returncode == 0, r.stderr
    mapping = json.loads((tmp_path / "map.json").read_text())
    assert set(mapping) == {"A", "I", "U", "E", "O", "Blink"}
    r = _cli("retarget", "--rig", vrm)
    assert r.returncode == 2 and "--out MODEL_DIR" in r.stderr
    for bad in (["--still-weight", "-1"], ["--close-weight", "nan"], ["--augmented-passes", "-1"]):
        r = _cli("retarget", "--rig", vrm, "--out", tmp_path / "m", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and r.stderr.count("\n") == 1, r.stderr
        assert not (tmp_path / "m").exists()


def test_missing_landmarks_use_auto_assignment_or_say_how(second_rig):
    import dataclasses

    from anytalk_rt.train_distill.teacher.rig_checks import ensure_landmarks

    bare = dataclasses.replace(second_rig, landmark_vertices=None)
    try:
        import dlib  # noqa: F401
    except ImportError:
        with pytest.raises(RigError, match="--landmark-vertices"):
            ensure_landmarks(bare)
        return
    rig, how = ensure_landmarks(bare)
    assert how == "auto (dlib)"
    a, b = RigLandmarks(second_rig), RigLandmarks(rig)
    err = np.linalg.norm(a.base[48:68] - b.base[48:68], axis=1) / a.width_px
    assert err.max() < 0.12  # every lip landmark within 12% of the mouth width of the true vertex


def test_unnamed_rig_gets_geometric_opening_for_the_checks(second_rig):
    from anytalk_rt.rig import Rig
    from anytalk_rt.train_distill.teacher.metrics import jaw_gap
    from anytalk_rt.train_distill.teacher.rig_checks import measurement_rig

    anon = Rig(neutral=second_rig.neutral, deltas=second_rig.deltas,
               names=[f"k{i:02d}" for i in range(second_rig.n_shapes)], faces=second_rig.faces,
               landmark_vertices=second_rig.landmark_vertices, rig_id="anon")
    assert anon.opening_shapes() == []
    m = measurement_rig(anon)
    assert m.opening_shapes()[0] == second_rig.names.index("Mouth_Open")
    assert jaw_gap(m) == pytest.approx(jaw_gap(second_rig), rel=1e-6)
    assert measurement_rig(second_rig) is second_rig


def test_audio_pass_fits_on_predicted_features_too(second_rig, tiny_teacher_set, random_run, tmp_path):
    from anytalk_rt.export.retarget import retarget
    from anytalk_rt.export.retarget_config import RetargetConfig

    cfg = RetargetConfig(minutes=0.0, min_steps=100, max_steps=100, max_clips=6, imitate_run=False)
    res = retarget(second_rig, tiny_teacher_set, tmp_path / "m", random_run, cfg, progress=False)
    fit = res.report["fit"]
    assert fit["audio_pass"] and "audio_s" in res.report["timings"]
    assert fit["augmented_passes"] == 0  # the run recorded no training augmentation
    # both feature sources (teacher's and Audio2Feat's) feed the fit
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ts = TeacherSet(tiny_teacher_set)
    train_frames = sum(ts.entry(c)["n_frames"] for c in ts.ids()[:6] if ts.entry(c)["split"] != "val")
    assert fit["train_frames"] == 2 * train_frames
    assert (tmp_path / "m" / "model.onnx").is_file()


def test_retarget_without_data_builds_then_reuses_a_cached_teacher_set(tmp_path, monkeypatch):
    """`retarget --rig X --out M` (no --data) needs its teacher set: built once, resumable, reused."""
    from anytalk_rt.errors import AnyTalkError
    from anytalk_rt.export.cli_retarget import default_teacher_set
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    monkeypatch.setenv("ANYTALK_CACHE", str(tmp_path / "cache"))
    first = default_teacher_set(16, 1, progress=False)
    assert first.parent == tmp_path / "cache" / "sets"
    assert len(TeacherSet(first)) == 16
    stamp = {p.name: p.stat().st_mtime_ns for p in first.rglob("*.npz")}
    again = default_teacher_set(16, 1, progress=False)
    assert again == first
    assert {p.name: p.stat().st_mtime_ns for p in first.rglob("*.npz")} == stamp  # nothing rebuilt
    with pytest.raises(AnyTalkError, match="--clips"):
        default_teacher_set(3, 1, progress=False)


def test_a_missing_run_fails_before_a_teacher_set_is_built(tmp_path):
    env = dict(os.environ, ANYTALK_CACHE=str(tmp_path / "cache"))
    r = subprocess.run([sys.executable, "-m", "anytalk_rt", "retarget", "--rig", "builtin", "--out",
                        str(tmp_path / "m"), "--run", str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=120, env=env, check=False)
    assert r.returncode == 2 and "checkpoint not found" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "cache" / "sets").exists() and not (tmp_path / "m").exists()  # no set built


def test_rest_pairs_are_consecutive_frames_away_from_motion():
    from anytalk_rt.export.retarget_config import RetargetConfig
    from anytalk_rt.export.retarget_fit import _rest_pairs
    from anytalk_rt.export.retarget_solve import SolvedSet

    n = 30
    feat = np.zeros((n, 14, 2), np.float32)
    feat[10:15, 3, 1] = 0.05  # the teacher moves on frames 10..14
    pred = np.arange(n * 28, dtype=np.float32).reshape(n, 14, 2)
    solved = SolvedSet(["c"], ["train"], [feat], [np.zeros((n, 4))], [[]], 100.0, 0.3, pred_feats=[pred])
    a, b = _rest_pairs(solved, [0], RetargetConfig(rest_dilate=2))
    starts = (a[:, 0] / 28).astype(int)
    # rest = frames 0..7 and 17..29 (2 frames of margin); pairs need both frames at rest
    assert list(starts) == list(range(0, 7)) + list(range(17, 29))
    np.testing.assert_array_equal(b, a + 28)  # (t, t+1) of the same clip
    no_audio = SolvedSet(["c"], ["train"], [feat], [np.zeros((n, 4))], [[]], 100.0, 0.3)
    assert _rest_pairs(no_audio, [0], RetargetConfig())[0].shape == (0, 28)


def test_fit_cues_enter_the_loss(second_rig, tiny_teacher_set, random_run, tmp_path):
    """The stillness and opening cues change the fit (and are off when their weight is 0)."""
    from anytalk_rt.export.retarget import retarget
    from anytalk_rt.export.retarget_config import RetargetConfig

    def fit(**kw):
        cfg = RetargetConfig(minutes=0.0, min_steps=60, max_steps=60, max_clips=6, **kw)
        out = tmp_path / "_".join(f"{k}{v}" for k, v in kw.items())
        return retarget(second_rig, tiny_teacher_set, out, random_run, cfg, progress=False).report["fit"]

    base = fit(still_weight=0.0, open_weight=0.0)
    with_still = fit(still_weight=50.0, open_weight=0.0)
    with_open = fit(still_weight=0.0, open_weight=200.0)
    assert base["rest_pairs"] == with_still["rest_pairs"] > 100
    assert with_still["rest_motion"] < 0.7 * base["rest_motion"], (with_still, base)
    assert with_open["under_opening_rel"] < 0.9 * base["under_opening_rel"], (with_open, base)



def test_augmented_passes_read_the_runs_own_augmentation(second_rig, tiny_teacher_set, tmp_path):
    """A run that trained with augmentation is refitted on its clips' audio through that
    augmentation too (targets unchanged), one more set of rows per pass."""
    from anytalk_rt.export.retarget import load_source_run, retarget
    from anytalk_rt.export.retarget_config import RetargetConfig
    from anytalk_rt.export.retarget_fit import predict_features, run_augmenter
    from anytalk_rt.train_distill.student.checkpoint import save_checkpoint
    from anytalk_rt.train_distill.teacher.store import TeacherSet
    from fixtures_model import make_random_student

    run = tmp_path / "run"
    aug = {"p_noise": 1.0, "snr_range_db": [0.0, 5.0], "p_events": 1.0, "p_nonspeech": 1.0}
    save_checkpoint(run / "checkpoint.pt", make_random_student(0), {"train_config": {"augment": aug}})
    source, extra = load_source_run(run)
    augmenter = run_augmenter(extra["train_config"])
    c = augmenter.cfg  # what would change the targets or the crop is off
    assert (c.p_noise, c.p_nonspeech, c.p_events, c.p_speed, c.p_vtlp) == (1.0, 0.0, 0.0, 0.0, 0.0)
    assert run_augmenter({}) is None and run_augmenter(None) is None

    ts = TeacherSet(tiny_teacher_set)
    ids = ts.ids()[:2]
    clean, _, _ = predict_features(source, ts, ids, progress=False)
    noisy, _, _ = predict_features(source, ts, ids, progress=False, augment=augmenter, seed=(0, 0))
    again, _, _ = predict_features(source, ts, ids, progress=False, augment=augmenter, seed=(0, 0))
    other, _, _ = predict_features(source, ts, ids, progress=False, augment=augmenter, seed=(0, 1))
    assert [f.shape for f in noisy] == [f.shape for f in clean]
    assert np.abs(noisy[0] - clean[0]).max() > 1e-3  # 0-5 dB SNR noise reaches the features
    np.testing.assert_array_equal(noisy[0], again[0])  # seeded
    assert np.abs(other[0] - noisy[0]).max() > 1e-4  # each pass its own draw

    def fit(passes: int) -> dict:
        cfg = RetargetConfig(minutes=0.0, min_steps=20, max_steps=20, max_clips=6, augmented_passes=passes,
                             imitate_run=False)
        return retarget(second_rig, tiny_teacher_set, tmp_path / f"m{passes}", run, cfg,
                        progress=False).report["fit"]

    none, two = fit(0), fit(2)
    train_frames = sum(ts.entry(c)["n_frames"] for c in ts.ids()[:6] if ts.entry(c)["split"] != "val")
    assert (none["augmented_passes"], none["train_frames"]) == (0, 2 * train_frames)
    assert (two["augmented_passes"], two["train_frames"]) == (2, 4 * train_frames)
    assert two["rest_pairs"] == 3 * none["rest_pairs"]


def test_imitation_targets_carry_the_runs_own_mouth_onto_the_rig(second_rig, tiny_teacher_set, random_run,
                                                                 tmp_path):
    """With ``imitate_run`` each audio pass is fitted to the teacher's solve and, a second
    time, to the run's own output moved onto the new rig through the landmarks."""
    from anytalk_rt.builtin import builtin_rig
    from anytalk_rt.export.retarget import load_source_run, retarget
    from anytalk_rt.export.retarget_config import RetargetConfig
    from anytalk_rt.export.retarget_solve import imitation_targets, run_rig_landmarks
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.train_distill.teacher.rig_checks import solve_mask

    source, _ = load_source_run(random_run)
    run_rl = run_rig_landmarks(source)
    assert run_rl is not None  # the random run is a built-in-head model
    rng = np.random.default_rng(0)
    w = np.zeros((40, run_rl.rig.n_shapes), np.float32)
    jaw = run_rl.rig.index("jawOpen")
    w[:, jaw] = 0.5 + 0.4 * np.sin(np.linspace(0, 6, 40))  # a talking jaw
    w[:, run_rl.rig.index("mouthSmileLeft")] = rng.uniform(0, 0.3, 40)
    rl = RigLandmarks(second_rig)
    y = imitation_targets(run_rl, rl, solve_mask(second_rig), [w])[0]
    assert y.shape == (40, second_rig.n_shapes)
    # the new rig's lips move as the run's did (lip gap in each rig's own mouth widths)
    gap_run = run_rl.inner_lip_gap(w) / run_rl.width_px
    gap_new = rl.inner_lip_gap(y) / rl.width_px
    assert np.corrcoef(gap_run, gap_new)[0, 1] > 0.95
    # on the run's own rig the imitation is (nearly) the run's own output
    own = imitation_targets(run_rl, run_rl, solve_mask(builtin_rig()), [w])[0]
    assert np.abs(own[:, jaw] - w[:, jaw]).max() < 0.1

    def fit(imitate: bool) -> dict:
        cfg = RetargetConfig(minutes=0.0, min_steps=20, max_steps=20, max_clips=6, imitate_run=imitate)
        return retarget(second_rig, tiny_teacher_set, tmp_path / f"m{imitate}", random_run, cfg,
                        progress=False).report

    off, on = fit(False), fit(True)
    assert not off["imitates_run"] and on["imitates_run"]
    assert on["fit"]["train_frames"] == 3 * off["fit"]["train_frames"] // 2  # teacher + audio x2
