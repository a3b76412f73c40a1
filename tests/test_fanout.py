"""Tests of the Ray fan-out of a CsF bundle with a CPU stand-in for CsF inference, and ingestion."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from anytalk_rt.train_distill.teacher.video.bundle import Bundle
from anytalk_rt.train_distill.teacher.video.bundle_format import BundleError
from anytalk_rt.train_distill.teacher.video.bundle_ingest import ingest_bundle
from anytalk_rt.train_distill.teacher.video.fanout import pending_clips, run_bundle
from anytalk_rt.train_distill.teacher.video.fanout_clip import RunConfig, check_template, format_command, generate_clip
from test_bundle import build_small_bundle, make_corpus

#: The CPU stand-in for CsF inference: renders the bundle's rig with known weights (a
#: jaw/smile animation seeded by the clip id) at 25 fps with the clip's audio. Modes:
#: FAIL_ONCE=<id> fails the first attempt of that clip; FAIL_ALWAYS=<id> always fails it;
#: SHORT=<id> writes a video 10 frames too short; HOLD=<id>,<id> writes STATE/<id>.pid and
#: blocks until killed. Every call is appended to STATE/calls.txt.
STANDIN = r'''
import os, sys, time, zlib
from pathlib import Path
import numpy as np
bundle, clip_id, audio, output, n_frames, state = sys.argv[1:7]
n_frames = int(n_frames)
state = Path(state)
with open(state / "calls.txt", "a") as fh:
    fh.write(clip_id + "\n")
if clip_id in os.environ.get("HOLD", "").split(","):
    (state / f"{clip_id}.pid").write_text(str(os.getpid()))
    while True:  # a generation still running when its driver is killed
        time.sleep(60)
if os.environ.get("FAIL_ALWAYS") == clip_id:
    sys.exit(4)
if os.environ.get("FAIL_ONCE") == clip_id and not (state / f"{clip_id}.failed").exists():
    (state / f"{clip_id}.failed").touch()
    print("stand-in: failing on purpose")
    sys.exit(3)
from anytalk_rt.rig_io import load_rig
from anytalk_rt.train_distill.teacher.video.media_write import write_mp4
from anytalk_rt.train_distill.teacher.video.render import Renderer
rig = load_rig(Path(bundle) / "rig.npz")
w = known_weights(rig, n_frames, zlib.crc32(clip_id.encode()))
if os.environ.get("SHORT") == clip_id:
    w = w[:-10]
r = Renderer(rig, size=128)
write_mp4(output, (r.render(x) for x in w), 25, (128, 128), audio=audio)
'''


def known_weights(rig, n: int, seed: int) -> np.ndarray:
    """(n, N) jaw + smile curves at 25 fps (the stand-in's "generated" animation)."""
    t = np.arange(n) / 25.0
    ph = np.random.default_rng(seed).uniform(0, 6, 2)
    w = np.zeros((n, rig.n_shapes), np.float32)
    w[:, rig.index("jawOpen")] = 0.3 * (0.5 + 0.5 * np.sin(2 * np.pi * 2.7 * t + ph[0]))
    w[:, rig.index("mouthSmileLeft")] = w[:, rig.index("mouthSmileRight")] = \
        0.3 * np.clip(np.sin(2 * np.pi * 0.6 * t + ph[1]), 0, None)
    return w


@pytest.fixture(scope="module")
def base_bundle(tmp_path_factory, builtin_rig, dlib_detector):
    root = tmp_path_factory.mktemp("fan")
    out = root / "bundle"
    build_small_bundle(out, builtin_rig, dlib_detector, make_corpus(root / "corpus"), clips=3)
    return out


def _copy_with_standin(src: Path, dst: Path) -> tuple[Path, Path, str]:
    """Copy a bundle to ``dst/bundle``; a state folder and the stand-in command template."""
    import inspect

    b = dst / "bundle"
    shutil.copytree(src, b)
    state = dst / "state"
    state.mkdir()
    script = dst / "standin.py"
    script.write_text("import numpy as np\n" + inspect.getsource(known_weights) + STANDIN)
    cmd = f"{sys.executable} {script} {{bundle}} {{clip_id}} {{audio}} {{output}} {{n_frames}} {state}"
    return b, state, cmd


@pytest.fixture
def bundle(tmp_path, base_bundle):
    """A fresh copy of the 3-clip bundle, a state folder and the stand-in command template."""
    return _copy_with_standin(base_bundle, tmp_path)


@pytest.fixture(scope="module")
def videos_bundle(tmp_path_factory, base_bundle):
    """The bundle with stand-in videos for its first two clips (rendered once per module)."""
    b, state, cmd = _copy_with_standin(base_bundle, tmp_path_factory.mktemp("vb"))
    for c in Bundle(b).clips[:2]:
        assert generate_clip(str(b), c.clip_id, RunConfig(command=cmd, num_gpus=0), 1)["ok"]
    return b


@pytest.fixture
def with_videos(tmp_path, videos_bundle):
    """A fresh copy of :func:`videos_bundle`."""
    shutil.copytree(videos_bundle, tmp_path / "bundle")
    return tmp_path / "bundle"


def _calls(state: Path) -> Counter:
    p = state / "calls.txt"
    return Counter(p.read_text().split()) if p.exists() else Counter()


# ---------------------------------------------------------------- without Ray
def test_templates_are_split_filled_and_checked():
    assert format_command("run --in {audio} --out '{output}'", {"audio": "a b.wav", "output": "o.mp4"}) == \
        ["run", "--in", "a b.wav", "--out", "o.mp4"]
    with pytest.raises(BundleError, match="unknown placeholder"):
        check_template("x {nope} {output}")
    with pytest.raises(BundleError, match="output"):
        check_template("x {audio}")
    with pytest.raises(BundleError, match="empty"):
        check_template("   ")


def test_generate_clip_renames_only_valid_output_and_logs(bundle):
    b, state, cmd = bundle
    clips = Bundle(b).clips
    cfg = RunConfig(command=cmd, num_gpus=0, env={"FAIL_ONCE": clips[0].clip_id, "SHORT": clips[1].clip_id})
    r1 = generate_clip(str(b), clips[0].clip_id, cfg, 1)
    assert not r1["ok"] and "code 3" in r1["message"] and not clips[0].output.exists()
    r2 = generate_clip(str(b), clips[0].clip_id, cfg, 2)
    assert r2["ok"] and Bundle(b).video_ok(clips[0]) == (True, "")
    r3 = generate_clip(str(b), clips[1].clip_id, cfg, 1)
    assert not r3["ok"] and "frames, expected" in r3["message"] and not clips[1].output.exists()
    assert not list((b / "videos" / ".partial").iterdir())  # no half-written file left
    log = (b / "logs" / f"{clips[0].clip_id}.log").read_text()
    assert "attempt 1" in log and "failing on purpose" in log and "attempt 2: done" in log


def test_ingest_stand_in_videos_into_a_teacher_set(with_videos, builtin_rig, dlib_detector):
    from anytalk_rt.train_distill.teacher.store import TeacherSet, resample_frames

    b = with_videos
    bd = Bundle(b)  # the third clip has no video yet: reported, not fatal
    s = ingest_bundle(b, b.parent / "set", progress=False, detector=dlib_detector)
    assert sorted(s.written) == sorted(c.clip_id for c in bd.clips[:2])
    assert [r[0] for r in s.rejected] == [bd.clips[2].clip_id] and "no finished video" in s.rejected[0][1]
    ts = TeacherSet(b.parent / "set")
    assert len(ts) == 2 and ts.info["source"] == "video"
    import zlib

    jaw = builtin_rig.index("jawOpen")
    for c in bd.clips[:2]:
        clip = ts.clip(c.clip_id)
        assert clip.n_frames == int(np.ceil(round(c.duration * 100, 6)))
        known = known_weights(builtin_rig, c.n_frames, zlib.crc32(c.clip_id.encode()))
        ref = resample_frames(known.astype(np.float64), 25.0, 100.0, clip.n_frames)
        mae = float(np.abs(clip.weights[:, jaw] - ref[:, jaw]).mean())
        corr = float(np.corrcoef(clip.weights[:, jaw], ref[:, jaw])[0, 1])
        print(f"{c.clip_id}: jawOpen MAE {mae:.3f}, correlation {corr:.3f}")
        assert corr > 0.9 and mae < 0.08
    again = ingest_bundle(b, b.parent / "set", progress=False, detector=dlib_detector)
    assert not again.written and len(again.skipped) == 2


def test_cli_build_from_a_folder_of_videos(with_videos, capsys):
    from anytalk_rt.cli import main
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    b = with_videos
    c = Bundle(b).clips[0]
    vids = b.parent / "vids"
    vids.mkdir()
    shutil.copy(c.output, vids / "talk.mp4")  # its own (AAC) audio track
    (vids / "notes.txt").write_text("not a video")
    (vids / "broken.mp4").write_bytes(b"not an mp4")
    rc = main(["teacher", "build", "--source", "video", "--videos", str(vids), "--rig", str(b / "rig.npz"),
               "--out", str(b.parent / "vset"), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and "1 clip(s) written" in out and "rejected broken.mp4: " in out
    assert TeacherSet(b.parent / "vset").ids() == ["talk"]
    assert main(["teacher", "build", "--source", "video", "--out", str(b.parent / "x")]) == 2
    assert "--videos" in capsys.readouterr().err


# ---------------------------------------------------------------- with Ray
@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray", reason="pip install ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


def test_ray_fan_out_retries_a_failure_and_resumes(local_ray, bundle):
    b, state, cmd = bundle
    clips = Bundle(b).clips
    # Ray workers keep the environment of the cluster's start: the command gets it explicitly.
    rep = run_bundle(b, RunConfig(command=cmd, num_gpus=0, retries=2, env={"FAIL_ONCE": clips[1].clip_id}),
                     progress=False)
    assert sorted(rep.generated) == sorted(c.clip_id for c in clips) and not rep.failed
    assert rep.attempts == 4 and _calls(state) == {clips[0].clip_id: 1, clips[1].clip_id: 2,
                                                   clips[2].clip_id: 1}
    assert all(Bundle(b).video_ok(c)[0] for c in clips)
    assert (b / "failures.jsonl").read_text() == ""
    assert json.loads((b / "run_report.json").read_text())["generated"] == 3
    # Resume: nothing to do; a lost video is made again, alone.
    rep2 = run_bundle(b, RunConfig(command=cmd, num_gpus=0), progress=False)
    assert rep2.already_done == 3 and rep2.attempts == 0
    clips[2].output.unlink()
    rep3 = run_bundle(b, RunConfig(command=cmd, num_gpus=0), progress=False)
    assert rep3.generated == [clips[2].clip_id] and rep3.already_done == 2
    assert _calls(state)[clips[2].clip_id] == 2 and sum(_calls(state).values()) == 5


def test_ray_records_persistent_failures_and_bad_entries(local_ray, bundle):
    b, state, cmd = bundle
    lines = (b / "clips.jsonl").read_text().splitlines()
    evil = json.loads(lines[0])
    evil.update(clip_id="evil", audio="../../outside.wav", output="videos/evil.mp4")
    (b / "clips.jsonl").write_text("\n".join(lines + [json.dumps(evil)]) + "\n")
    clips = [c for c in Bundle(b).clips if c.problem is None]
    rep = run_bundle(b, RunConfig(command=cmd, num_gpus=0, retries=1, env={"FAIL_ALWAYS": clips[0].clip_id}),
                     progress=False)
    assert sorted(rep.generated) == sorted(c.clip_id for c in clips[1:])
    assert [f["clip_id"] for f in rep.failed] == [clips[0].clip_id] and rep.failed[0]["attempts"] == 2
    assert [f["clip_id"] for f in rep.rejected] == ["evil"]
    fails = [json.loads(x) for x in (b / "failures.jsonl").read_text().splitlines()]
    assert {f["clip_id"] for f in fails} == {clips[0].clip_id, "evil"}
    assert "code 4" in fails[0]["message"] and "leaves the bundle" in fails[1]["message"]
    assert _calls(state)[clips[0].clip_id] == 2
    with pytest.raises(BundleError, match="GPU"):
        run_bundle(b, RunConfig(command=cmd, num_gpus=1), progress=False)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie counts as gone: it can write nothing more)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _wait_for(cond, what: str, timeout: float = 120.0) -> None:
    """Poll ``cond`` until it holds (an event, not a duration: the timeout only bounds a hang)."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_ray_kill_mid_run_then_resume_loses_and_repeats_nothing(local_ray, bundle):
    """A driver process killed mid-run (SIGKILL); the resume finishes exactly the rest."""
    b, state, cmd = bundle
    clips = Bundle(b).clips
    first, held = clips[0], clips[1:]
    address = local_ray.get_runtime_context().gcs_address
    # The workers do not see this test's environment: the hold goes into the command.
    hold = f"env HOLD={','.join(c.clip_id for c in held)} {cmd}"
    proc = subprocess.Popen([sys.executable, "-m", "anytalk_rt", "teacher", "anytalk-run", str(b),
                             "--command", hold, "--gpus", "0", "--address", address, "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    pids = [state / f"{c.clip_id}.pid" for c in held]
    try:
        # Kill the driver once the first clip is finished and the others are mid-generation.
        _wait_for(lambda: Bundle(b).video_ok(first)[0] and all(p.exists() for p in pids), "the run's state")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        # The held generations die with their Ray workers (PR_SET_PDEATHSIG): once they are
        # gone nothing of the killed run can still write.
        _wait_for(lambda: not any(_alive(int(p.read_text())) for p in pids), "the killed run's commands to die")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in pids:
            if p.exists() and _alive(int(p.read_text())):
                os.kill(int(p.read_text()), signal.SIGKILL)
    done_before = {c.clip_id for c in clips if Bundle(b).video_ok(c)[0]}
    assert done_before == {first.clip_id}, proc.stdout.read().decode()[-2000:]
    calls_before = _calls(state)
    rep = run_bundle(b, RunConfig(command=cmd, num_gpus=0), progress=False)
    assert rep.already_done == len(done_before) and not rep.failed
    assert set(rep.generated) == {c.clip_id for c in clips} - done_before
    resumed = _calls(state) - calls_before
    assert not set(resumed) & done_before  # finished clips were not generated again
    assert all(Bundle(b).video_ok(c)[0] for c in clips)
    assert sorted(p.name for p in (b / "videos").iterdir()) == sorted(f"{c.clip_id}.mp4" for c in clips)


def test_ray_ingest_writes_the_set_from_worker_results(local_ray, with_videos):
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    b = with_videos
    clips = Bundle(b).clips
    s = ingest_bundle(b, b.parent / "set_ray", use_ray=True, progress=False)
    assert sorted(s.written) == sorted(c.clip_id for c in clips[:2]) and len(s.rejected) == 1
    ts = TeacherSet(b.parent / "set_ray")
    assert ts.verify(check_phones=False) == []
    jaw = ts.shape_names.index("jawOpen")
    assert all(ts.clip(c.clip_id).weights[:, jaw].max() > 0.2 for c in clips[:2])  # the mouth moved
    again = ingest_bundle(b, b.parent / "set_ray", use_ray=True, progress=False)
    assert len(again.skipped) == 2 and not again.written


def test_cli_run_dry_run_and_ingest(bundle, capsys):
    from anytalk_rt.cli import main

    b, state, cmd = bundle
    assert main(["teacher", "anytalk-run", str(b), "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    clips = Bundle(b).clips
    assert len(out) == 3 and out[0].startswith("python scripts/inference.py --source_image ")
    assert f"--driving_audio {clips[0].audio.resolve()}" in out[0] and "--lip_weight 2" in out[0]
    assert main(["teacher", "anytalk-run", str(b), "--command", "x {nope}"]) == 2
    assert pending_clips(Bundle(b))[1] == 0
    assert main(["teacher", "anytalk-ingest", str(b), "--out", str(b.parent / "set"), "--quiet"]) == 2
    assert out[-1] and "no finished video" in capsys.readouterr().out
