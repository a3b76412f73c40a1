"""Fan the per-clip video generation (and the CPU ingestion) of a CsF bundle out with Ray.

Generation runs one Ray task per clip that is not finished yet (finished = a valid
video of the expected frame count at ``BUNDLE/videos/<id>.mp4``), each reserving
``num_gpus`` GPUs (1 for CsF inference, 0 for a CPU stand-in). The GPU step is a command
template, split like a shell command line and filled per clip with:

    {source}   the bundle's neutral image          {audio}    the clip's 16 kHz WAV
    {output}   where the command must write its mp4 (a temp path, renamed when valid)
    {net_dir}  the CsF checkpoint (relative to the CsF repo root)
    {clip_id} {n_frames} {duration} {bundle} {gpu} (first GPU id Ray assigned, '' on CPU)

``cwd`` (also a template, e.g. ``/data/csf_{gpu}``) gives each GPU its own CsF working
copy, since CsF's cache files collide across concurrent jobs. A failed attempt (non-zero
exit, timeout, crash, or an output that is not a valid video) is retried ``retries``
times, then recorded in ``BUNDLE/failures.jsonl``; every attempt's output goes to
``BUNDLE/logs/<id>.log``. Runs resume: a re-run only submits clips without a valid video.
Outputs appear by atomic rename, so a run killed at any moment loses no finished clip
and leaves no half-written video in place.
"""
from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anytalk_rt.errors import AnyTalkError, MissingDependency
from anytalk_rt.atomic import atomic_write_bytes
from anytalk_rt.train_distill.teacher.video.bundle import Bundle, BundleClip, BundleError, video_is_valid

DEFAULT_COMMAND = ("python scripts/inference.py --source_image {source} --driving_audio {audio} "
                   "--net_dir {net_dir} --output {output} --pose_weight 0 --face_weight 1 "
                   "--lip_weight 2")
PLACEHOLDERS = ("source", "audio", "output", "net_dir", "clip_id", "n_frames", "duration", "bundle", "gpu")
FAILURES = "failures.jsonl"
PARTIAL = ".partial"
REPORT = "run_report.json"


def require_ray():
    """Import ray or raise :class:`MissingDependency` with the install hint."""
    try:
        import ray
    except ImportError:
        raise MissingDependency("the fan-out needs Ray: pip install ray (or 'anytalk-rt[cluster]')") from None
    return ray


class _Values(dict):
    def __missing__(self, key: str) -> str:
        raise BundleError(f"command template: unknown placeholder {{{key}}} "
                          f"(known: {', '.join('{' + p + '}' for p in PLACEHOLDERS)})")


def format_command(template: str, values: dict[str, Any]) -> list[str]:
    """Split ``template`` like a shell line, then fill each word (no shell, so paths need no quoting)."""
    try:
        words = shlex.split(template)
    except ValueError as exc:
        raise BundleError(f"command template: {exc}") from None
    if not words:
        raise BundleError("command template is empty")
    try:
        return [w.format_map(_Values({k: str(v) for k, v in values.items()})) for w in words]
    except (ValueError, IndexError) as exc:
        raise BundleError(f"command template: {exc} (use {{{{ and }}}} for literal braces)") from None


def check_template(template: str) -> None:
    """Raise :class:`BundleError` unless ``template`` names only known placeholders and {output}."""
    words = format_command(template, {p: f"<{p}>" for p in PLACEHOLDERS})
    if not any("<output>" in w for w in words):
        raise BundleError("command template must write its video to {output}")


@dataclass
class RunConfig:
    """How :func:`run_bundle` runs each clip."""

    command: str = DEFAULT_COMMAND
    retries: int = 2
    """Extra attempts after a failure (total attempts = 1 + retries)."""
    num_gpus: float = 1.0
    num_cpus: float = 1.0
    timeout_s: float | None = None
    """Kill an attempt after this many seconds (None = no limit)."""
    cwd: str | None = None
    """Working directory of the command (a template; default: the current directory)."""
    env: dict[str, str] = field(default_factory=dict)


def clip_values(bundle: Bundle, clip: BundleClip, output: Path, gpu: str = "") -> dict[str, Any]:
    """The placeholder values of one clip."""
    return {"source": str(bundle.source_image.resolve()), "audio": str(clip.audio.resolve()),
            "output": str(output), "net_dir": bundle.info.get("net_dir", ""), "clip_id": clip.clip_id,
            "n_frames": clip.n_frames, "duration": f"{clip.duration:.6f}", "bundle": str(bundle.dir.resolve()),
            "gpu": gpu}


def _die_with_parent() -> None:
    """In the child, before exec: get SIGKILL when the Ray worker dies (Linux), so a killed
    run leaves no orphaned generation holding a GPU or writing files."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def generate_clip(bundle_dir: str, clip_id: str, config: RunConfig, attempt: int) -> dict[str, Any]:
    """Run the command for one clip (inside a Ray worker); returns a result dict, never raises.

    The command writes to a temp path next to the final video; only a valid video is
    renamed into place.
    """
    t0 = time.time()
    res: dict[str, Any] = {"clip_id": clip_id, "ok": False, "attempt": attempt, "message": ""}
    try:
        bundle = Bundle(bundle_dir)
        clip = next((c for c in bundle.clips if c.clip_id == clip_id and c.problem is None), None)
        if clip is None:
            raise BundleError(f"{bundle_dir}: clip {clip_id} is not in the manifest")
        gpu = ""
        try:
            import ray

            ids = ray.get_gpu_ids() if ray.is_initialized() else []
            gpu = str(ids[0]) if ids else ""
        except ImportError:
            pass
        out = clip.output
        # Each attempt writes into its own folder, so whatever a killed command leaves
        # behind (its output, encoder temp files) is removed with that folder.
        tmp_dir = out.parent / PARTIAL / f"{clip_id}.{uuid.uuid4().hex[:8]}"
        tmp_dir.mkdir(parents=True)
        tmp = tmp_dir / out.name
        values = clip_values(bundle, clip, tmp, gpu)
        cmd = format_command(config.command, values)
        cwd = config.cwd.format_map(_Values({k: str(v) for k, v in values.items()})) if config.cwd else None
        log = bundle.dir / "logs" / f"{clip_id}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, **config.env}
        try:
            with open(log, "a", encoding="utf-8") as fh:
                fh.write(f"[{time.strftime('%F %T')}] attempt {attempt}: {shlex.join(cmd)}\n")
                fh.flush()
                try:
                    rc = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                        cwd=cwd, env=env, timeout=config.timeout_s,
                                        preexec_fn=_die_with_parent if os.name == "posix" else None
                                        ).returncode
                except subprocess.TimeoutExpired:
                    raise BundleError(f"timed out after {config.timeout_s:g} s") from None
                except OSError as exc:
                    raise BundleError(f"cannot start '{cmd[0]}': {exc.strerror or exc}") from None
                if rc != 0:
                    raise BundleError(f"command exited with code {rc} (see {log})")
                ok, why = video_is_valid(tmp, clip.n_frames, bundle.fps, bundle.frame_tolerance)
                if not ok:
                    raise BundleError(f"output is not a finished video: {why}")
                os.replace(tmp, out)
                fh.write(f"[{time.strftime('%F %T')}] attempt {attempt}: done\n")
            res["ok"] = True
        finally:
            shutil.rmtree(tmp_dir, ignore_errors=True)
    except AnyTalkError as exc:
        res["message"] = str(exc)
        try:  # the reason belongs in the clip's log too
            with open(Path(bundle_dir) / "logs" / f"{clip_id}.log", "a", encoding="utf-8") as fh:
                fh.write(f"[{time.strftime('%F %T')}] attempt {attempt}: FAILED: {exc}\n")
        except OSError:
            pass
    res["seconds"] = round(time.time() - t0, 3)
    return res


@dataclass
class RunReport:
    """What :func:`run_bundle` did."""

    total: int = 0
    already_done: int = 0
    generated: list[str] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    rejected: list[dict] = field(default_factory=list)
    attempts: int = 0
    seconds: float = 0.0
    task_seconds: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-able form (written to ``BUNDLE/run_report.json``)."""
        mean = sum(self.task_seconds) / len(self.task_seconds) if self.task_seconds else 0.0
        return {"total": self.total, "already_done": self.already_done, "generated": len(self.generated),
                "failed": len(self.failed), "rejected": len(self.rejected), "attempts": self.attempts,
                "wall_seconds": round(self.seconds, 3), "mean_attempt_seconds": round(mean, 3),
                "failures": self.failed + self.rejected}

    def lines(self) -> list[str]:
        """Human-readable final report."""
        d = self.to_dict()
        out = [f"{d['total']} clips: {d['already_done']} already done, {d['generated']} generated, "
               f"{d['failed']} failed, {d['rejected']} rejected entries; {d['attempts']} attempts in "
               f"{d['wall_seconds']:.1f} s (mean {d['mean_attempt_seconds']:.2f} s per attempt)"]
        out += [f"  failed {f['clip_id']} after {f['attempts']} attempt(s): {f['message']}" for f in self.failed]
        out += [f"  rejected {f['clip_id']}: {f['message']}" for f in self.rejected]
        return out


def pending_clips(bundle: Bundle) -> tuple[list[BundleClip], int, list[dict]]:
    """(clips without a valid video, number already done, rejected manifest entries)."""
    todo, done, rejected = [], 0, []
    for c in bundle.clips:
        if c.problem is not None:
            rejected.append({"clip_id": c.clip_id, "attempts": 0, "message": c.problem})
        elif bundle.video_ok(c)[0]:
            done += 1
        else:
            todo.append(c)
    return todo, done, rejected


def _partial_dirs(bundle: Bundle) -> set[Path]:
    return {c.output.parent / PARTIAL for c in bundle.clips if c.output is not None}


def _remove_stale_partials(bundle: Bundle) -> None:
    """Delete the attempt folders a killed run left (one driver per bundle at a time)."""
    for d in _partial_dirs(bundle):
        shutil.rmtree(d, ignore_errors=True)


def _init_ray(ray, address: str | None, num_cpus: int | None):
    """Start a local Ray instance (or join ``address``); returns True when this call started it."""
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    if address:
        kwargs["address"] = address
    else:  # a new local instance; resources are fixed by the cluster when joining one
        kwargs["include_dashboard"] = False
        if num_cpus:
            kwargs["num_cpus"] = int(num_cpus)
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise BundleError(f"cannot start or reach Ray{' at ' + address if address else ''}: {exc}") from None
    return True


def run_bundle(bundle_dir: str | os.PathLike, config: RunConfig | None = None, address: str | None = None,
               progress: bool = True, num_cpus: int | None = None) -> RunReport:
    """Generate every unfinished clip of a bundle as Ray tasks; resumable; returns the report.

    Uses the Ray instance already initialised in this process, else joins ``address``,
    else starts a local one (``num_cpus`` caps its CPUs). Writes ``failures.jsonl`` and
    ``run_report.json`` into the bundle.
    """
    config = config or RunConfig()
    if config.retries < 0:
        raise BundleError(f"--retries must be >= 0, got {config.retries}")
    check_template(config.command)
    bundle = Bundle(bundle_dir)
    report = RunReport(total=len(bundle.clips))
    t0 = time.time()
    todo, report.already_done, report.rejected = pending_clips(bundle)
    if todo:
        _remove_stale_partials(bundle)
        try:
            _fan_out(bundle, todo, config, address, progress, num_cpus, report)
        finally:
            for d in _partial_dirs(bundle):
                if d.is_dir() and not any(d.iterdir()):
                    d.rmdir()
    report.seconds = time.time() - t0
    failures = report.failed + report.rejected
    atomic_write_bytes(bundle.dir / FAILURES, "".join(json.dumps(f) + "\n" for f in failures).encode())
    atomic_write_bytes(bundle.dir / REPORT, (json.dumps(report.to_dict(), indent=1) + "\n").encode())
    return report


def _fan_out(bundle: Bundle, todo: list[BundleClip], config: RunConfig, address: str | None,
             progress: bool, num_cpus: int | None, report: RunReport) -> None:
    ray = require_ray()
    started = _init_ray(ray, address, num_cpus)
    try:
        have_gpus = float(ray.cluster_resources().get("GPU", 0.0))
        if config.num_gpus > have_gpus:
            raise BundleError(f"each clip needs {config.num_gpus:g} GPU(s) but the Ray cluster has "
                              f"{have_gpus:g}; start Ray on GPU hosts (--address) or use --gpus 0 "
                              "for a CPU command")
        # Application failures are retried here (with a fresh temp file and a log line);
        # Ray itself retries once more only when a worker process dies.
        task = ray.remote(generate_clip).options(num_gpus=config.num_gpus, num_cpus=config.num_cpus,
                                                 max_retries=1)
        bundle_dir = str(bundle.dir.resolve())
        attempts: dict[str, int] = {}
        pending: dict[Any, str] = {}

        def submit(cid: str) -> None:
            attempts[cid] = attempts.get(cid, 0) + 1
            pending[task.remote(bundle_dir, cid, config, attempts[cid])] = cid

        for c in todo:
            submit(c.clip_id)
        bar = None
        if progress:
            import sys

            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc="generate", unit="clip", file=sys.stderr)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                ref = ready[0]
                cid = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # a dead worker or a lost node: counts as a failed attempt
                    res = {"clip_id": cid, "ok": False, "message": f"task crashed: {type(exc).__name__}"}
                report.attempts += 1
                if "seconds" in res:
                    report.task_seconds.append(float(res["seconds"]))
                if res["ok"]:
                    report.generated.append(cid)
                elif attempts[cid] <= config.retries:
                    submit(cid)
                    continue
                else:
                    report.failed.append({"clip_id": cid, "attempts": attempts[cid], "message": res["message"]})
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(failed=len(report.failed))
        finally:
            if bar is not None:
                bar.close()
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------- ingestion
def _ingest_task(rig_path: str, video: str, audio: str, config) -> tuple:
    """Lift one video in a Ray worker: ("ok", pcm, lifted) or ("rejected", message)."""
    from anytalk_rt.train_distill.teacher.video.video_teacher import VideoTeacher

    global _WORKER_TEACHER
    try:
        key = (rig_path, repr(config))
        if _WORKER_TEACHER is None or _WORKER_TEACHER[0] != key:
            from anytalk_rt.rig_io import load_rig

            _WORKER_TEACHER = (key, VideoTeacher(load_rig(rig_path), None, config))
        pcm, lifted = _WORKER_TEACHER[1].ingest(video, audio)
        return "ok", pcm, lifted
    except AnyTalkError as exc:
        return "rejected", str(exc)


_WORKER_TEACHER = None


class _RayResults:
    """Stands in for a :class:`VideoTeacher` in ``build_video_set``: returns the Ray results."""

    def __init__(self, ray, futures: dict[str, Any], config) -> None:
        self._ray, self._futures, self.config = ray, futures, config

    def ingest(self, video, audio=None):
        from anytalk_rt.train_distill.teacher.video.video_teacher import VideoRejected

        res = self._ray.get(self._futures.pop(str(video)))
        if res[0] != "ok":
            raise VideoRejected(res[1])
        return res[1], res[2]


def ingest_bundle(bundle_dir: str | os.PathLike, out_dir: str | os.PathLike, use_ray: bool = False,
                  address: str | None = None, config=None, detector=None, progress: bool = True,
                  num_cpus: int | None = None):
    """Turn a bundle's finished videos into a teacher set (``video_teacher.build_video_set``).

    Each video is lifted with the bundle's rig and its own clip WAV (not the video's
    re-encoded track). With ``use_ray`` the lifting runs as Ray CPU tasks and this
    process writes the set. Clips without a valid video are reported as rejected.
    Returns the :class:`video_teacher.VideoBuildSummary`.
    """
    from anytalk_rt.train_distill.teacher.store import TeacherSet
    from anytalk_rt.train_distill.teacher.video.video_teacher import IngestConfig, build_video_set, clip_id_for

    bundle = Bundle(bundle_dir)
    rig = bundle.load_rig()
    config = config or IngestConfig(expected_fps=bundle.fps,
                                    render_size=int(bundle.info.get("render_size", 512)),
                                    min_size=min(128, int(bundle.info.get("render_size", 512))))
    videos, audio_for, missing = [], {}, []
    for c in bundle.clips:
        ok, why = bundle.video_ok(c)
        if ok:
            videos.append(c.output)
            audio_for[str(c.output)] = str(c.audio)
        else:
            missing.append((c.clip_id, why))
    if not use_ray:
        summary = build_video_set(out_dir, videos, rig, detector=detector, config=config,
                                  audio_for=audio_for, progress=progress)
    else:
        ray = require_ray()
        done = set(TeacherSet(out_dir).ids()) if (Path(out_dir) / "set.json").is_file() else set()
        started = _init_ray(ray, address, num_cpus)
        try:
            task = ray.remote(_ingest_task).options(num_cpus=1, max_retries=1)
            rig_path = str(bundle.rig_path.resolve())
            futures = {str(v): task.remote(rig_path, str(v), audio_for[str(v)], config)
                       for v in videos if clip_id_for(Path(v)) not in done}
            summary = build_video_set(out_dir, videos, rig, config=config, audio_for=audio_for,
                                      progress=progress, teacher=_RayResults(ray, futures, config))
        finally:
            if started:
                ray.shutdown()
    summary.rejected += [(cid, f"no finished video ({why})") for cid, why in missing]
    return summary
