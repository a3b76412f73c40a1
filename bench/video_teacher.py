"""``anytalk-rt bench video-teacher``: render real speech, lift it back, compare with the truth.

Per case: a speech animation (``wav2csv`` of real or TTS speech driving the
built-in rig at 100 fps) is rendered at 25 fps, 512 px, H.264 (``--crf``), with or
without head motion (yaw/pitch/roll up to ``--motion``·10 degrees, translation, scale
drift), then lifted back by :class:`VideoTeacher`. The line says, against the driving
animation at 100 fps: inner-lip gap correlation, peak gap ratio (recovered / true mean
gap over the frames with the top 5 % of true gaps), talk-landmark feature correlation,
closure (share of the driving animation's closed frames that stay closed), and the
lifting's seconds per video minute. ``--stages`` adds where the opening is lost: the
same numbers with the video replaced, stage by stage, by the truth (true landmarks at
25 fps; their homography; the resampling; the solver).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from anytalk_rt.errors import AnyTalkError

#: TTS sentences (espeak-ng) used beside the shipped example clip.
TTS_TEXTS = {"tts-a": "Bob made a map of the big park, then he opened the window.",
             "tts-b": "Please pass me a bowl of warm apple pie before we move on."}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bench video-teacher``."""
    parser.add_argument("--clips", default="example,tts-a,tts-b", metavar="LIST",
                        help="speech clips: 'example' (the shipped wav), tts-a, tts-b (espeak-ng), or WAV paths")
    parser.add_argument("--motion", default="0,1", metavar="LIST",
                        help="head-motion amounts per case, comma-separated (1 = up to 10 degrees; default 0,1)")
    parser.add_argument("--crf", type=int, default=23, help="H.264 CRF of the renders (default 23, x264's default)")
    parser.add_argument("--size", type=int, default=512, help="video size in pixels (default 512)")
    parser.add_argument("--stages", action="store_true", help="also print the per-stage loss lines")
    parser.add_argument("--json", action="store_true", help="one JSON object per case instead of a table")


def _speech_wav(name: str, tmp: Path) -> Path:
    if name == "example":
        from importlib.resources import files

        return Path(str(files("anytalk_rt") / "data" / "example.wav"))
    if name in TTS_TEXTS:
        raw, out = tmp / f"{name}_raw.wav", tmp / f"{name}.wav"
        subprocess.run(["espeak-ng", "-w", str(raw), TTS_TEXTS[name]], check=True, capture_output=True)
        subprocess.run(["ffmpeg", "-y", "-loglevel", "error", "-i", str(raw), "-ar", "16000", "-ac", "1",
                        str(out)], check=True)
        return out
    p = Path(name)
    if not p.is_file():
        raise AnyTalkError(f"--clips: {name} is neither a known clip nor a WAV file")
    return p


def _driving(wav: Path, rig, tmp: Path) -> np.ndarray:
    """(F,N) 100 fps weights of ``wav`` from ``wav2csv --raw`` (the shipped model)."""
    from anytalk_rt.train_distill.teacher.video.cli_render import (
        curves_to_rig,
        read_curves,
        sample_at,
    )

    from anytalk_rt.timebase import FPS

    csv = tmp / (wav.stem + ".csv")
    subprocess.run([sys.executable, "-m", "anytalk_rt.cli", "wav2csv", str(wav), "-o", str(csv),
                    "--no-progress"], check=True, capture_output=True)
    curves = read_curves(csv)  # at the chain's output rate: sampled at the time base's here
    n = int(np.ceil(curves.times[-1] * FPS)) + 1
    return sample_at(curves.times, curves_to_rig(curves, rig), np.arange(n) / FPS)


def _poses(n: int, fps: float, amount: float):
    from anytalk_rt.train_distill.teacher.video.render import HeadPose

    t = np.arange(n) / fps
    a = float(amount)
    return [HeadPose(pitch=a * 8.0 * np.sin(2 * np.pi * 0.31 * x), yaw=a * 10.0 * np.sin(2 * np.pi * 0.23 * x + 1.0),
                     roll=a * 10.0 * np.sin(2 * np.pi * 0.27 * x + 0.5),
                     scale=1.0 + a * 0.06 * np.sin(2 * np.pi * 0.17 * x),
                     shift_px=(a * 14.0 * np.sin(2 * np.pi * 0.2 * x), a * 10.0 * np.cos(2 * np.pi * 0.29 * x)))
            for x in t]


def score(rl, weights: np.ndarray, truth: np.ndarray, feat: np.ndarray | None = None) -> dict:
    """Gap correlation, peak gap ratio, feature correlation and closure of ``weights`` vs ``truth``."""
    n = min(len(weights), len(truth))
    w, t = weights[:n], truth[:n]
    g, gt = rl.inner_lip_gap(w), rl.inner_lip_gap(t)
    top = gt >= np.percentile(gt, 95)
    f = rl.features(w) if feat is None else feat[:n]
    ft = rl.features(t)
    dt, df = (ft - ft.mean(0)).ravel(), (f - f.mean(0)).ravel()
    jaw = np.zeros((1, w.shape[1]))
    jaw[0, rl.rig.index("jawOpen")] = 1.0
    thr = 0.10 * float(rl.inner_lip_gap(jaw)[0])  # "closed", as RigLandmarks.inner_lip_gap defines it
    closed = gt <= thr
    return {"gap_corr": float(np.corrcoef(g, gt)[0, 1]), "peak_ratio": float(g[top].mean() / gt[top].mean()),
            "feat_corr": float(dt @ df / np.sqrt((dt @ dt) * (df @ df))),
            "closure": float(np.mean(g[closed] <= thr)) if closed.any() else None}


def _stages(teacher, truth100: np.ndarray, w25: np.ndarray, poses, lm_video: np.ndarray, n_out: int) -> dict:
    """Scores with the video replaced stage by stage by the truth (see the module doc)."""
    from anytalk_rt.train_distill.teacher.store import resample_frames

    from anytalk_rt.landmarks import TALK_LANDMARKS
    from anytalk_rt.solver import solve_features
    from anytalk_rt.solver_config import SolverConfig

    rl, out = teacher.rl, {}
    true_px = np.stack([teacher.renderer.landmarks_px(w, p) for w, p in zip(w25, poses)])
    talk = list(TALK_LANDMARKS)
    # The lifting fed the renderer's true landmarks (and their own neutral): no detector.
    saved, teacher.neutral_px = teacher.neutral_px, teacher.renderer.landmarks_px()
    try:
        lift_true = teacher.lift(true_px, 25.0, n_out / teacher.config.fps_out)
    finally:
        teacher.neutral_px = saved
    out["true_landmarks"] = score(rl, lift_true.weights, truth100)
    feat25 = rl.features(w25)
    from anytalk_rt.train_distill.teacher.video.video_teacher import resample_cubic

    resample = resample_cubic if teacher.config.resample == "cubic" else resample_frames
    res = resample(feat25, 25.0, 100.0, n_out)
    out["resample_only"] = score(rl, solve_features(rl, res, SolverConfig()).weights, truth100, res)
    out["solver_only"] = score(rl, solve_features(rl, rl.features(truth100), SolverConfig()).weights, truth100)
    out["detector_vs_true_px"] = float(np.mean(np.linalg.norm(lm_video[:, talk] - true_px[:, talk], axis=2))
                                       / rl.width_px)
    g_det = (lm_video[:, 66, 1] - lm_video[:, 62, 1]) / rl.width_px
    g_true = (true_px[:, 66, 1] - true_px[:, 62, 1]) / rl.width_px
    top = g_true >= np.percentile(g_true, 90)
    out["detector_peak_ratio_25fps"] = float(g_det[top].mean() / g_true[top].mean())
    return out


def run_case(teacher, name: str, wav: Path, motion: float, crf: int, tmp: Path, stages: bool) -> dict:
    """Render, lift and score one case."""
    from anytalk_rt.train_distill.teacher.store import resample_frames
    from anytalk_rt.train_distill.teacher.video.media_write import write_mp4
    from anytalk_rt.train_distill.teacher.video.video_io import iter_frames, probe_video

    from anytalk_rt.timebase import FPS

    rig = teacher.rig
    truth = _driving(wav, rig, tmp)
    fps = 25.0
    n25 = int(np.floor((len(truth) - 1) * fps / FPS)) + 1
    w25 = resample_frames(truth, FPS, fps, n25)
    poses = _poses(n25, fps, motion)
    video = tmp / f"{name}_m{motion:g}.mp4"
    r = teacher.renderer
    write_mp4(video, (r.render(w, p) for w, p in zip(w25, poses)), fps, (r.size, r.size), audio=wav, crf=crf)
    t0 = time.perf_counter()
    info = probe_video(video)
    lm, _found = teacher.detect_frames(iter_frames(video, info.width, info.height))
    lifted = teacher.lift(lm, info.fps, len(truth) / FPS)
    secs = time.perf_counter() - t0
    row = {"case": f"{name}{' +motion' if motion else ''}", "crf": crf, **score(teacher.rl, lifted.weights, truth),
           "s_per_video_min": secs / (len(lm) / info.fps) * 60.0}
    if stages:
        row["stages"] = _stages(teacher, truth, w25, poses, lm, len(truth))
    return row


def format_table(rows: list[dict]) -> str:
    """The rows as an aligned text table."""
    head = f"{'case':<20} {'gap corr':>8} {'peak':>6} {'feat corr':>9} {'closure':>7} {'s/vid-min':>9}"
    lines = [head]
    for r in rows:
        cl = "-" if r["closure"] is None else f"{r['closure']:.2f}"
        lines.append(f"{r['case']:<20} {r['gap_corr']:>8.3f} {r['peak_ratio']:>6.3f} {r['feat_corr']:>9.3f} "
                     f"{cl:>7} {r['s_per_video_min']:>9.1f}")
        for k, v in r.get("stages", {}).items():
            txt = (f"gap {v['gap_corr']:.3f} peak {v['peak_ratio']:.3f} feat {v['feat_corr']:.3f}"
                   if isinstance(v, dict) else f"{v:.3f}")
            lines.append(f"    {k:<26} {txt}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``bench video-teacher``."""
    from anytalk_rt.train_distill.teacher.video.video_teacher import (
        IngestConfig,
        VideoTeacher,
    )

    from anytalk_rt.builtin import builtin_rig

    rig = builtin_rig()
    teacher = VideoTeacher(rig, config=IngestConfig(render_size=int(args.size)))
    motions = [float(m) for m in args.motion.split(",") if m.strip()]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for clip in filter(None, (c.strip() for c in args.clips.split(","))):
            wav = _speech_wav(clip, tmp)
            for m in motions:
                row = run_case(teacher, Path(clip).stem, wav, m, int(args.crf), tmp, bool(args.stages))
                rows.append(row)
                if args.json:
                    print(json.dumps(row), flush=True)
    if not args.json:
        print(format_table(rows))
    return 0
