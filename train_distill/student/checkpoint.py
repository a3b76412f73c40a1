"""Student checkpoints: save and load a :class:`Student` with its config, and the git commit.

A checkpoint is a ``torch.save`` dict ``{"format", "version", "commit", **extra, "config",
"state_dict", "shape_names", "rig_id"}``, written atomically.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from anytalk_rt.atomic import atomic_target
from anytalk_rt.errors import ModelError
from anytalk_rt.train_distill.student.config import StudentConfig
from anytalk_rt.train_distill.student.model import Student

CHECKPOINT_FORMAT = "anytalk-student"
CHECKPOINT_VERSION = 2  # 2: the smoothing stage (version-1 checkpoints load with it off)


def git_commit(cwd: str | os.PathLike | None = None) -> str:
    """The current git commit of the source tree (``"unknown"`` outside a checkout)."""
    import subprocess

    where = Path(cwd) if cwd else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown" if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_checkpoint(path: str | os.PathLike, model: Student, extra: dict[str, Any] | None = None) -> None:
    """Write ``{"config", "state_dict", "shape_names", "rig_id", "commit", **extra}`` atomically."""
    path = Path(path)
    cfg = model.cfg
    payload: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "commit": git_commit(),
    }
    payload.update(extra or {})
    payload.update({
        "config": cfg.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "shape_names": list(cfg.shape_names), "rig_id": cfg.rig_id,
    })
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_target(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | os.PathLike) -> tuple[Student, StudentConfig, dict[str, Any]]:
    """Load a checkpoint -> (model in eval mode, config, the other saved entries)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: checkpoint not found (train one with 'anytalk-rt train')")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise ModelError(f"{path}: not a readable student checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or "config" not in payload or "state_dict" not in payload:
        raise ModelError(f"{path}: not a student checkpoint (missing 'config'/'state_dict')")
    config = dict(payload["config"]) if isinstance(payload["config"], dict) else payload["config"]
    if isinstance(config, dict) and int(payload.get("version", 1)) < 2:
        # Version-1 students were trained without the smoothing stage: keep them as trained.
        config.setdefault("smooth_sigma_frames", 0.0)
    cfg = StudentConfig.from_dict(config)
    model = Student(cfg)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise ModelError(f"{path}: weights do not match its config ({str(exc).splitlines()[0]})") from exc
    model.eval()
    extra = {k: v for k, v in payload.items() if k not in ("config", "state_dict")}
    return model, cfg, extra
