"""One clip of a CsF bundle's fan-out: the command template and the per-clip attempt.

The GPU step is a command template, split like a shell command line and filled per clip with:

    {source}   the bundle's neutral image          {audio}    the clip's 16 kHz WAV
    {output}   where the command must write its mp4 (a temp path, renamed when valid)
    {net_dir}  the CsF checkpoint (relative to the CsF repo root)
    {clip_id} {n_frames} {duration} {bundle} {gpu} (first GPU id Ray assigned, '' on CPU)

Each attempt writes into its own folder under ``videos/.partial``; only a valid video is
renamed into place, and the attempt's output goes to ``BUNDLE/logs/<id>.log``.
"""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.train_distill.teacher.video.bundle import Bundle, BundleClip, video_is_valid
from anytalk_rt.train_distill.teacher.video.bundle_format import BundleError

DEFAULT_COMMAND = ("python scripts/inference.py --source_image {source} --driving_audio {audio} "
                   "--net_dir {net_dir} --output {output} --pose_weight 0 --face_weight 1 "
                   "--lip_weight 2")
PLACEHOLDERS = ("source", "audio", "output", "net_dir", "clip_id", "n_frames", "duration", "bundle", "gpu")
PARTIAL = ".partial"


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
