"""Ingest a CsF bundle's finished videos into a teacher set, optionally lifting them as Ray CPU tasks."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.train_distill.teacher.video.bundle import Bundle
from anytalk_rt.train_distill.teacher.video.fanout import init_ray, require_ray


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
        from anytalk_rt.train_distill.teacher.video.video_io import VideoRejected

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
        started = init_ray(ray, address, num_cpus)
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
