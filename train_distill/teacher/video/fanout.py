"""Fan the per-clip video generation of a CsF bundle out with Ray (ingestion: ``bundle_ingest``).

Generation runs one Ray task per clip that is not finished yet (finished = a valid
video of the expected frame count at ``BUNDLE/videos/<id>.mp4``), each reserving
``num_gpus`` GPUs (1 for CsF inference, 0 for a CPU stand-in). The GPU step is a command
template (:mod:`~anytalk_rt.train_distill.teacher.video.fanout_clip`, which runs one attempt).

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
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anytalk_rt.atomic import atomic_write_bytes
from anytalk_rt.errors import MissingDependency
from anytalk_rt.train_distill.teacher.video.bundle import Bundle, BundleClip
from anytalk_rt.train_distill.teacher.video.bundle_format import BundleError
from anytalk_rt.train_distill.teacher.video.fanout_clip import PARTIAL, RunConfig, check_template, generate_clip

FAILURES = "failures.jsonl"
REPORT = "run_report.json"


def require_ray():
    """Import ray or raise :class:`MissingDependency` with the install hint."""
    try:
        import ray
    except ImportError:
        raise MissingDependency("the fan-out needs Ray: pip install ray (or 'anytalk-rt[cluster]')") from None
    return ray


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


def init_ray(ray, address: str | None, num_cpus: int | None):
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
    started = init_ray(ray, address, num_cpus)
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
