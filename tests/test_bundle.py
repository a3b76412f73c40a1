"""Tests of the CsF job bundle: clip selector, stills, preflight, manifest, driver script."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.errors import AnyTalkError, RigError
from anytalk_rt.train_distill.teacher.video.bundle import Bundle
from anytalk_rt.train_distill.teacher.store import sha256_file
from anytalk_rt.train_distill.teacher.video.bundle_format import MOUTH_COPIES, BundleError, resolve_inside
from anytalk_rt.train_distill.teacher.video.bundle_stills import mouth_shapes
from anytalk_rt.train_distill.teacher.video.bundle_writer import write_bundle
from anytalk_rt.train_distill.teacher.video.speech_corpus import SpeechFile, scan_speech, select_clips

SR = 16000


def _speech(duration: float, seed: int) -> np.ndarray:
    """Speech-like noise: a tone with a syllable-rate envelope, seeded."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(duration * SR))) / SR
    env = 0.5 + 0.5 * np.sin(2 * np.pi * 4.0 * t + rng.uniform(0, 6))
    return (0.2 * env * np.sin(2 * np.pi * rng.uniform(110, 220) * t)
            + 0.01 * rng.standard_normal(len(t))).astype(np.float32)


#: speaker -> clip durations (s); 1.0 and 13.0 are outside the 2-12 s range.
CORPUS = {"spkA": [2.2, 2.5, 3.0, 1.0, 13.0], "spkB": [2.1, 2.4], "spkC": [2.3]}


def make_corpus(root: Path) -> Path:
    """Speaker folders of WAV (and one 44.1 kHz stereo FLAC) speech-like clips."""
    import soundfile as sf

    for s_i, (spk, durs) in enumerate(CORPUS.items()):
        (root / spk).mkdir(parents=True)
        for k, d in enumerate(durs):
            x = _speech(d, 10 * s_i + k)
            if spk == "spkC":
                from anytalk_rt.runtime.resample import resample

                y = resample(x, SR, 44100)
                sf.write(str(root / spk / f"utt{k}.flac"), np.stack([y, y], 1), 44100)
            else:
                sf.write(str(root / spk / f"utt{k}.wav"), x, SR, subtype="PCM_16")
    (root / "spkB" / "utt0.txt").write_text("hello world\n")
    (root / "spkB" / "broken.wav").write_bytes(b"RIFF1234WAVEjunk")
    return root


def build_small_bundle(out: Path, rig, detector, audio_dir: Path, clips: int = 3):
    """A 128-pixel bundle (fast) of ``clips`` clips."""
    return write_bundle(out, rig, audio_dir, clips=clips, size=128, ssaa=1, seed=0,
                        detector=detector, rig_spec="builtin")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_corpus(tmp_path_factory.mktemp("corpus"))


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory, builtin_rig, dlib_detector, corpus):
    out = tmp_path_factory.mktemp("b") / "bundle"
    build_small_bundle(out, builtin_rig, dlib_detector, corpus, clips=4)
    return out


# ---------------------------------------------------------------- clip selector
def test_scan_finds_speakers_durations_and_reports_unreadable(corpus):
    scan = scan_speech(corpus)
    assert Counter(f.speaker for f in scan.files) == {"spkA": 5, "spkB": 2, "spkC": 1}
    d = {(f.speaker, f.path.stem): f.duration for f in scan.files}
    assert d[("spkC", "utt0")] == pytest.approx(2.3, abs=1e-3) and d[("spkA", "utt4")] == pytest.approx(13.0)
    assert [Path(p).name for p, _ in scan.unreadable] == ["broken.wav"]
    assert next(f for f in scan.files if f.speaker == "spkB" and f.path.stem == "utt0").text == "hello world"
    with pytest.raises(BundleError, match="not found"):
        scan_speech(corpus / "nope")


def test_selector_balances_speakers_respects_range_and_is_seeded():
    files = [SpeechFile(Path(f"/x/{s}/{k}.wav"), s, 2.0 + 0.1 * k) for s, n in
             (("a", 30), ("b", 10), ("c", 3)) for k in range(n)]
    files.append(SpeechFile(Path("/x/a/short.wav"), "a", 1.5))
    files.append(SpeechFile(Path("/x/c/long.wav"), "c", 12.5))
    pick = select_clips(files, 12, seed=1)
    count = Counter(f.speaker for f in pick)
    assert count["c"] == 3 and sorted([count["a"], count["b"]]) == [4, 5]  # c runs out at 3
    assert all(2.0 <= f.duration <= 12.0 for f in pick) and len({f.path for f in pick}) == 12
    assert select_clips(files, 12, seed=1) == pick
    assert select_clips(files, 12, seed=2) != pick
    even = Counter(f.speaker for f in select_clips(files, 7, seed=3))
    assert max(even.values()) - min(even.values()) <= 1 and sum(even.values()) == 7
    assert len(select_clips(files, 1000)) == 30 + 10 + 3
    with pytest.raises(BundleError):
        select_clips(files, 0)


# ---------------------------------------------------------------- the bundle
def test_mouth_shapes_are_the_ones_that_move_the_lips(builtin_rig):
    m = set(mouth_shapes(builtin_rig))
    assert {"jawOpen", "mouthClose", "mouthFunnel", "mouthSmileLeft", "mouthPressRight"} <= m
    assert not m & {"eyeBlinkLeft", "browInnerUp", "eyeLookUpRight", "tongueOut", "noseSneerLeft"}


def test_bundle_layout_stills_and_manifest(bundle_dir, builtin_rig):
    b = Bundle(bundle_dir)
    info = b.info
    for rel in ("rig.npz", "source/neutral.png", "preflight.json", "stills.json", "clips.tsv",
                "configs/csf_overrides.json", "configs/inference.json", "run_csf.sh"):
        assert (bundle_dir / rel).is_file(), rel
    stills = json.loads((bundle_dir / "stills.json").read_text())
    files = sorted(p.name for p in (bundle_dir / "stills").iterdir())
    assert files == sorted(s["file"] for s in stills) == [s["file"] for s in stills]  # lexical = plan order
    per_shape = Counter(s["shape"] for s in stills)
    mouth = set(info["mouth_shapes"])
    assert per_shape[None] == 1 and "tongueOut" not in per_shape  # no geometry: left out
    for name in builtin_rig.names:
        if name != "tongueOut":
            assert per_shape[name] == (MOUTH_COPIES if name in mouth else 1), name
    assert info["stills"] == len(stills) == 1 + 51 + (MOUTH_COPIES - 1) * len(mouth)
    jaw = [bundle_dir / "stills" / s["file"] for s in stills if s["shape"] == "jawOpen"]
    assert len({p.name for p in jaw}) == 4 and len({p.stat().st_ino for p in jaw}) == 4  # distinct files
    assert len({sha256_file(p) for p in jaw}) == 1
    assert sha256_file(bundle_dir / "source/neutral.png") == sha256_file(bundle_dir / "stills/000_neutral.png")
    assert all(sha256_file(bundle_dir / "stills" / s["file"]) == s["sha256"] for s in stills)
    pre = json.loads((bundle_dir / "preflight.json").read_text())
    assert pre["failed"] == [] and pre["detected"]["neutral"] and len(pre["detected"]) == 52

    import soundfile as sf

    assert len(b.clips) == 4 and all(c.problem is None for c in b.clips)
    assert Counter(c.entry["speaker"] for c in b.clips) == {"spkA": 2, "spkB": 1, "spkC": 1}
    for c in b.clips:
        x, sr = sf.read(str(c.audio))
        assert sr == 16000 and x.ndim == 1 and sf.info(str(c.audio)).subtype == "PCM_16"
        assert c.duration == pytest.approx(len(x) / 16000)
        assert c.n_frames == int(np.ceil(round(c.duration * 25, 6))) and c.entry["fps"] == 25
        assert sha256_file(c.audio) == c.sha256
        assert 2.0 <= c.duration <= 12.0 and c.output == bundle_dir / "videos" / f"{c.clip_id}.mp4"
    spk_c = next(c for c in b.clips if c.entry["speaker"] == "spkC")  # 44.1 kHz stereo FLAC source
    assert spk_c.n_frames == 58  # ceil(2.3 * 25) = 58 (57.5)
    tsv = (bundle_dir / "clips.tsv").read_text().splitlines()
    assert [ln.split("\t")[0] for ln in tsv] == [c.clip_id for c in b.clips]
    inf = json.loads((bundle_dir / "configs/inference.json").read_text())
    assert (inf["pose_weight"], inf["face_weight"], inf["lip_weight"]) == (0, 1, 2)
    assert b.load_rig().n_shapes == builtin_rig.n_shapes
    assert np.array_equal(b.load_rig().landmark_vertices, builtin_rig.landmark_vertices)


def test_driver_script_syntax_and_dry_run_prints_the_commands(bundle_dir, tmp_path):
    script = bundle_dir / "run_csf.sh"
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    assert script.stat().st_mode & 0o111
    res = subprocess.run(["bash", str(script), "--dry-run"], cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    out = res.stdout
    b = Bundle(bundle_dir)
    n = b.info["stills"]
    assert f"scripts/create_static_videos.py --input-dir {bundle_dir}/stills --output-dir " \
           f"data/anytalk_facecap/videos --duration 10 --fps 25" in out
    assert out.count("-m scripts.data_preprocess --input_dir data/anytalk_facecap/videos --step") == 2
    assert "scripts/train_csf.py --config configs/train/anytalk_facecap.yaml" in out
    assert out.count("scripts/inference.py --source_image") == len(b.clips)
    for c in b.clips:
        assert (f"--driving_audio {c.audio} --net_dir outputs/csf/anytalk_facecap/modules/net-100.pth "
                f"--output {bundle_dir}/videos/.{c.clip_id}.partial.mp4 --pose_weight 0 --face_weight 1 "
                "--lip_weight 2") in out
    assert n > 52
    bad = subprocess.run(["bash", str(script)], cwd=tmp_path, capture_output=True, text=True)
    assert bad.returncode == 2 and "AnyTalk_CsF repo root" in bad.stderr


def test_rerun_is_idempotent_and_other_settings_are_refused(tmp_path, bundle_dir, builtin_rig,
                                                            dlib_detector, corpus):
    out = tmp_path / "copy"
    shutil.copytree(bundle_dir, out)
    before = {p: (p.stat().st_mtime_ns, sha256_file(p)) for p in out.rglob("*") if p.is_file()}

    class NoDetector:  # a complete bundle needs no rendering or detection on re-run
        name = "none"

        def detect(self, image):
            raise AssertionError("re-run rendered a still")

    s = build_small_bundle(out, builtin_rig, NoDetector(), corpus, clips=4)
    assert s.stills_written == 0 and s.clips_written == 0
    after = {p: (p.stat().st_mtime_ns, sha256_file(p)) for p in out.rglob("*") if p.is_file()}
    assert after == before
    # A lost still and clip are put back, identical.
    still = next((out / "stills").glob("*jawOpen_copy2.png"))
    wav = next((out / "clips").glob("*.wav"))
    ref = sha256_file(still), sha256_file(wav)
    still.unlink()
    wav.unlink()
    s = build_small_bundle(out, builtin_rig, dlib_detector, corpus, clips=4)
    assert (s.stills_written, s.clips_written) == (1, 1) and (sha256_file(still), sha256_file(wav)) == ref
    with pytest.raises(BundleError, match="clips"):
        build_small_bundle(out, builtin_rig, dlib_detector, corpus, clips=3)


def test_preflight_failure_names_the_shape_and_writes_nothing(tmp_path, builtin_rig, corpus):
    class PickyDetector:  # finds the face except on the jawOpen still
        name = "picky"

        def __init__(self, rig, renderer):
            self.bad = renderer.render(np.eye(rig.n_shapes, dtype=np.float32)[rig.index("jawOpen")])

        def detect(self, image):
            return None if np.array_equal(image, self.bad) else np.zeros((68, 2))

    from anytalk_rt.train_distill.teacher.video.render import Renderer

    det = PickyDetector(builtin_rig, Renderer(builtin_rig, size=128))
    with pytest.raises(RigError, match="jawOpen"):
        build_small_bundle(tmp_path / "b", builtin_rig, det, corpus)
    assert not (tmp_path / "b").exists()


def test_bad_inputs(tmp_path, builtin_rig, dlib_detector, corpus):
    with pytest.raises(AnyTalkError, match="not found"):
        write_bundle(tmp_path / "b", builtin_rig, tmp_path / "missing", size=128, detector=dlib_detector)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BundleError, match="no speech file"):
        write_bundle(tmp_path / "b", builtin_rig, tmp_path / "empty", size=128, detector=dlib_detector)
    with pytest.raises(BundleError, match="size"):
        write_bundle(tmp_path / "b", builtin_rig, corpus, size=127, detector=dlib_detector)
    with pytest.raises(BundleError, match="not a CsF bundle"):
        Bundle(tmp_path)
    root = tmp_path / "root"
    root.mkdir()
    assert resolve_inside(root, "clips/a.wav") == root / "clips/a.wav"
    for rel in ("../x.wav", "/etc/passwd", "clips/../../x", ""):
        with pytest.raises(BundleError):
            resolve_inside(root, rel)
    (root / "link").symlink_to(tmp_path)
    with pytest.raises(BundleError, match="outside"):
        resolve_inside(root, "link/x.wav")


def test_manifest_entry_with_path_traversal_is_rejected_alone(tmp_path, bundle_dir):
    out = tmp_path / "copy"
    shutil.copytree(bundle_dir, out)
    lines = (out / "clips.jsonl").read_text().splitlines()
    e = json.loads(lines[0])
    e["audio"] = "../../../etc/passwd"
    lines[0] = json.dumps(e)
    lines.append("{not json")
    (out / "clips.jsonl").write_text("\n".join(lines) + "\n")
    b = Bundle(out)
    bad = [c for c in b.clips if c.problem]
    assert len(bad) == 2 and "leaves the bundle" in bad[0].problem and bad[0].audio is None
    assert sum(c.problem is None for c in b.clips) == 3


def test_cli_bundle_and_help(tmp_path, corpus, capsys):
    pytest.importorskip("dlib")
    from anytalk_rt.cli import main

    rc = main(["teacher", "anytalk-bundle", "--rig", "builtin", "--audio-dir", str(corpus), "--out",
               str(tmp_path / "b"), "--clips", "2", "--size", "128", "--ssaa", "1", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "2 clips from 2 speakers" in out and "run_csf.sh" in out
    assert main(["teacher", "anytalk-bundle", "--audio-dir", str(tmp_path / "none"), "--out",
                 str(tmp_path / "c"), "--size", "128"]) == 2
    assert "not found" in capsys.readouterr().err


# ---------------------------------------------------------------- the driver against a fake CsF repo
_FAKE_CSF = {
    "scripts/create_static_videos.py": '''
import argparse, pathlib
p = argparse.ArgumentParser()
p.add_argument("--input-dir", type=pathlib.Path); p.add_argument("--output-dir", type=pathlib.Path)
p.add_argument("--duration"); p.add_argument("--fps"); p.add_argument("--overwrite", action="store_true")
a = p.parse_args()
open("calls.txt", "a").write("static\\n")
for i, img in enumerate(sorted(a.input_dir.iterdir())):
    (a.output_dir / f"{i:04d}.mp4").write_bytes(b"still video")
''',
    "scripts/data_preprocess.py": '''
import argparse, os, pathlib
p = argparse.ArgumentParser()
p.add_argument("--input_dir", type=pathlib.Path); p.add_argument("--step", type=int)
a = p.parse_args()
open("calls.txt", "a").write(f"preprocess{a.step}\\n")
base = a.input_dir.parent
for v in sorted(a.input_dir.glob("*.mp4")):
    if v.stem == os.environ.get("DROP"):
        continue  # CsF drops renders without a face, silently
    if a.step == 1:
        (base / "face_mask").mkdir(exist_ok=True); (base / "face_mask" / f"{v.stem}.png").write_bytes(b"m")
    else:
        for d in ("face_emb", "audio_emb"):
            (base / d).mkdir(exist_ok=True); (base / d / f"{v.stem}.pt").write_bytes(b"e")
''',
    "scripts/extract_meta_info_stage2.py": '''
import argparse, pathlib
p = argparse.ArgumentParser(); p.add_argument("--root_path"); p.add_argument("--dataset_name")
a = p.parse_args()
open("calls.txt", "a").write("meta\\n")
pathlib.Path(f"data/{a.dataset_name}_stage2.json").write_text("[]")
''',
    "scripts/train_csf.py": '''
import argparse, pathlib, yaml
p = argparse.ArgumentParser(); p.add_argument("--config")
cfg = yaml.safe_load(open(p.parse_args().config))
open("calls.txt", "a").write("train\\n")
assert cfg["data"]["train_meta_paths"] == [f"data/{cfg['exp_name']}_stage2.json"] and cfg["keep"] == 7
out = pathlib.Path(cfg["output_dir"]) / cfg["exp_name"] / "modules" / f"net-{cfg['solver']['max_train_steps']}.pth"
out.parent.mkdir(parents=True, exist_ok=True); out.write_bytes(b"weights")
''',
    "scripts/inference.py": '''
import argparse, math, os, pathlib, subprocess, sys, soundfile
p = argparse.ArgumentParser()
for k in ("source_image", "driving_audio", "net_dir", "output", "pose_weight", "face_weight", "lip_weight"):
    p.add_argument("--" + k)
a = p.parse_args()
open("calls.txt", "a").write(f"infer {pathlib.Path(a.driving_audio).stem}\\n")
assert (a.pose_weight, a.face_weight, a.lip_weight) == ("0", "1", "2") and os.path.isfile(a.net_dir)
if pathlib.Path(a.driving_audio).stem == os.environ.get("FAIL"):
    sys.exit("inference failed on purpose")
n = math.ceil(round(soundfile.info(a.driving_audio).duration * 25, 6))
subprocess.run(["ffmpeg", "-v", "error", "-y", "-f", "lavfi", "-i", "color=c=gray:s=64x64:r=25",
                "-frames:v", str(n), "-pix_fmt", "yuv420p", a.output], check=True)
''',
    "configs/train/csf.yaml": "data:\n  train_meta_paths: [x]\n  fps: 25\nsolver:\n  max_train_steps: 1\n"
                              "exp_name: other\noutput_dir: ./outputs/csf\nkeep: 7\n",
    "fake_accelerate": "#!/bin/sh\n[ \"$1\" = launch ] && shift\nexec \"$PYTHON\" \"$@\"\n",
}


def test_driver_runs_every_step_on_a_fake_csf_repo_and_resumes(tmp_path, bundle_dir):
    import sys

    bundle = tmp_path / "bundle"
    shutil.copytree(bundle_dir, bundle)
    root = tmp_path / "csf"
    for rel, text in _FAKE_CSF.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    (root / "fake_accelerate").chmod(0o755)
    b = Bundle(bundle)
    fail = b.clips[1].clip_id
    env = {**os.environ, "PYTHON": sys.executable, "ACCELERATE": str(root / "fake_accelerate"), "FAIL": fail}
    script = str(bundle / "run_csf.sh")

    def drive(**extra):
        return subprocess.run(["bash", script], cwd=root, env={**env, **extra}, capture_output=True, text=True)

    def calls():
        return (root / "calls.txt").read_text().splitlines()

    res = drive()
    assert res.returncode == 1, res.stderr  # one clip failed
    n = b.info["stills"]
    assert len(list((root / "data/anytalk_facecap/face_mask").glob("*.png"))) == n
    assert calls()[:5] == ["static", "preprocess1", "preprocess2", "meta", "train"]
    for c in b.clips:
        ok = c.clip_id != fail
        assert b.video_ok(c)[0] == ok and (bundle / "logs" / f"{c.clip_id}.log").is_file()
    assert (bundle / "logs/failed.txt").read_text().split() == [fail]
    assert "inference failed on purpose" in (bundle / "logs" / f"{fail}.log").read_text()
    assert not list((bundle / "videos").glob(".*partial*"))
    # Re-run: every finished step and clip is skipped, the failed clip is retried.
    first = len(calls())
    res = drive(FAIL="")
    assert res.returncode == 0, res.stderr
    assert calls()[first:] == [f"infer {fail}"] and all(b.video_ok(c)[0] for c in b.clips)
    assert "static: " in res.stderr and "train: " in res.stderr and "skipped" in res.stderr
    assert (bundle / "logs/failed.txt").read_text() == ""


def test_driver_stops_when_preprocessing_drops_a_still(tmp_path, bundle_dir):
    import sys

    root = tmp_path / "csf"
    for rel, text in _FAKE_CSF.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    bundle = tmp_path / "bundle"
    shutil.copytree(bundle_dir, bundle)
    env = {**os.environ, "PYTHON": sys.executable, "DROP": "0002"}
    for step in ("static", "preprocess"):
        res = subprocess.run(["bash", str(bundle / "run_csf.sh"), "--step", step], cwd=root, env=env,
                             capture_output=True, text=True)
    assert res.returncode == 1 and res.stderr.count(" <- ") == 1
    third = json.loads((bundle / "stills.json").read_text())[2]["file"]  # CsF numbers stills in lexical order
    assert f"0002.mp4 <- {third}" in res.stderr
