"""``anytalk-rt render``: draw a rig animation to an MP4 (with its audio) or PNG stills.

    anytalk-rt render --rig R --csv anim.csv [--audio a.wav] -o preview.mp4 [--fps 25]
    anytalk-rt render --rig R --csv anim.csv --png [--at 1.5 | --sheet 12] -o still.png
    anytalk-rt render --rig R --png [--set jawOpen=0.7,mouthSmileLeft=0.3] -o still.png
    anytalk-rt render --rig R --png --shapes -o shapes.png     (every shape alone, at 1)

The animation is a ``wav2csv`` output in any of its formats (Live Link Face CSV, plain
CSV, JSON); columns are matched to the rig's shapes by name (any ARKit spelling),
columns the rig lacks are ignored. Frames are sampled at ``i / fps`` with linear
interpolation of the curves. The video lasts as long as the audio when one is given.
"""
from __future__ import annotations

import argparse
import csv
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anytalk_rt.errors import AnyTalkError

#: Frame rates an LLF file is snapped to when its rate is inferred from frame numbers.
_COMMON_FPS = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 90.0, 100.0, 120.0)
_TIMECODE = re.compile(r"^(\d+):(\d{2}):(\d{2}):(\d+)(?:\.(\d{1,3}))?$")
_LLF_IGNORED = {"HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
                "RightEyeYaw", "RightEyePitch", "RightEyeRoll"}


@dataclass
class Curves:
    """Blendshape curves read from a file: ``values[i, k]`` is column ``names[k]`` at ``times[i]``."""

    times: np.ndarray
    names: list[str]
    values: np.ndarray
    fps: float | None
    path: str = ""

    @property
    def duration(self) -> float:
        """Length in seconds: the last sample time plus one frame."""
        if len(self.times) == 0:
            return 0.0
        step = 1.0 / self.fps if self.fps else (float(np.median(np.diff(self.times)))
                                                if len(self.times) > 1 else 0.0)
        return float(self.times[-1]) + step


def _parse_timecode(tc: str, where: str) -> tuple[int, int, float]:
    m = _TIMECODE.match(tc.strip())
    if not m:
        raise AnyTalkError(f"{where}: timecode '{tc}' is not HH:MM:SS:FF.mmm")
    hh, mm, ss, ff = (int(g) for g in m.groups()[:4])
    milli = int((m.group(5) or "0").ljust(3, "0"))
    return hh * 3600 + mm * 60 + ss, ff, milli / 1000.0


def _infer_llf_fps(parts: list[tuple[int, int, float]], where: str) -> float:
    secs = {p[0] for p in parts}
    if len(secs) < 2:
        raise AnyTalkError(f"{where}: the clip is under one second, so its frame rate cannot be read "
                           "from the timecodes; pass --csv-fps")
    top = max(p[1] for p in parts) + 1
    best = min(_COMMON_FPS, key=lambda f: abs(f - top))
    return best if abs(best - top) <= 1 else float(top)


def _rate_from_times(times: np.ndarray) -> float | None:
    """Frame rate of evenly spaced times (rounded in the file), snapped to common rates."""
    if len(times) < 2 or not times[-1] > times[0]:
        return None
    rate = (len(times) - 1) / float(times[-1] - times[0])
    best = min(_COMMON_FPS, key=lambda f: abs(f - rate))
    return best if abs(best - rate) <= 1e-3 * best else rate


def read_curves(path: str | Path, fps: float | None = None) -> Curves:
    """Read a ``wav2csv`` curve file (LLF CSV, plain CSV with a ``time`` column, or JSON).

    ``fps`` is needed only for LLF files shorter than a second (their timecodes count
    frames); otherwise it is inferred. Raises :class:`AnyTalkError` for anything else.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise AnyTalkError(f"{p}: animation file not found; check the path") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise AnyTalkError(f"{p}: cannot read animation file ({exc})") from None
    if text.lstrip().startswith("{"):
        return _read_json(p, text)
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if len(rows) < 2:
        raise AnyTalkError(f"{p}: no animation rows (need a header and at least one frame)")
    header = [h.strip() for h in rows[0]]
    body = rows[1:]
    if any(len(r) != len(header) for r in body):
        bad = next(i for i, r in enumerate(body) if len(r) != len(header))
        raise AnyTalkError(f"{p}: row {bad + 2} has {len(body[bad])} values for {len(header)} columns")
    try:
        if header[0] == "Timecode":
            parts = [_parse_timecode(r[0], str(p)) for r in body]
            rate = float(fps) if fps else _infer_llf_fps(parts, str(p))
            times = np.array([s + (ff + frac) / rate for s, ff, frac in parts])
            first = 2 if len(header) > 1 and header[1] == "BlendshapeCount" else 1
            names = [h for h in header[first:] if h not in _LLF_IGNORED]
            cols = [header.index(n) for n in names]
            values = np.array([[float(r[c]) for c in cols] for r in body], np.float64)
            return Curves(times, names, values, rate, str(p))
        if header[0].lower() in ("time", "time_s", "seconds"):
            times = np.array([float(r[0]) for r in body])
            values = np.array([[float(x) for x in r[1:]] for r in body], np.float64)
            rate = float(fps) if fps else _rate_from_times(times)
            return Curves(times, header[1:], values, rate, str(p))
    except ValueError as exc:
        raise AnyTalkError(f"{p}: a value is not a number ({exc})") from None
    raise AnyTalkError(f"{p}: unknown CSV layout (first column must be 'Timecode' or 'time'); "
                       "give a file written by 'anytalk-rt wav2csv'")


def _read_json(p: Path, text: str) -> Curves:
    try:
        doc = json.loads(text)
        names = [str(n) for n in doc["shape_names"]]
        frames = doc["frames"]
        times = np.array([float(f["time"]) for f in frames])
        values = np.array([[float(x) for x in f["weights"]] for f in frames], np.float64)
        fps = float(doc["fps"]) if doc.get("fps") else _rate_from_times(times)
    except (ValueError, KeyError, TypeError) as exc:
        raise AnyTalkError(f"{p}: not an anytalk-rt curves JSON ({type(exc).__name__}: {exc})") from None
    if len(frames) and values.shape != (len(frames), len(names)):
        raise AnyTalkError(f"{p}: frames hold {values.shape[1]} weights for {len(names)} shape names")
    return Curves(times, names, values.reshape(len(frames), len(names)), fps, str(p))


def curves_to_rig(curves: Curves, rig) -> np.ndarray:
    """(F, N) rig weights from curves: columns matched to rig shapes by name, others dropped."""
    from anytalk_rt.errors import RigError

    out = np.zeros((len(curves.times), rig.n_shapes), np.float64)
    matched = 0
    for k, name in enumerate(curves.names):
        try:
            i = rig.index(name)
        except RigError:
            continue
        out[:, i] = curves.values[:, k]
        matched += 1
    if curves.names and matched == 0:
        raise AnyTalkError(f"{curves.path}: no column names a shape of rig "
                           f"'{rig.rig_id}' (columns: {', '.join(curves.names[:5])} ...)")
    return np.clip(np.nan_to_num(out), 0.0, 1.0)


def sample_at(times: np.ndarray, weights: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Linear interpolation of (F, N) ``weights`` sampled at ``times`` to times ``at`` (ends held)."""
    if len(times) == 0:
        return np.zeros((len(at), weights.shape[1]), np.float32)
    order = np.argsort(times, kind="stable")
    t, w = np.asarray(times)[order], np.asarray(weights)[order]
    out = np.stack([np.interp(at, t, w[:, k]) for k in range(w.shape[1])], 1)
    return out.astype(np.float32)


def _parse_set(spec: str | None, rig) -> np.ndarray:
    w = np.zeros(rig.n_shapes, np.float32)
    for item in (spec or "").split(","):
        if not item.strip():
            continue
        name, _, val = item.partition("=")
        try:
            w[rig.index(name.strip())] = float(val) if val else 1.0
        except ValueError:
            raise AnyTalkError(f"--set {item}: weight must be a number") from None
    return np.clip(w, 0.0, 1.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``render`` options."""
    parser.add_argument("--rig", default="builtin", help="rig: .glb/.gltf, .npz, OBJ folder or 'builtin'")
    parser.add_argument("--csv", default=None, metavar="ANIM",
                        help="animation written by 'anytalk-rt wav2csv' (LLF/plain CSV or JSON)")
    parser.add_argument("--csv-fps", type=float, default=None,
                        help="frame rate of an LLF CSV (only needed for clips under 1 s)")
    parser.add_argument("--audio", default=None, help="audio muxed into the video; sets its length")
    parser.add_argument("-o", "--output", required=True, help="output .mp4 (or .png with --png)")
    parser.add_argument("--fps", type=float, default=25.0, help="video frame rate (default 25)")
    parser.add_argument("--size", type=int, default=512, help="image size in pixels (default 512)")
    parser.add_argument("--ssaa", type=int, default=1, help="supersampling per axis, 1-4 (default 1)")
    parser.add_argument("--png", action="store_true", help="write a PNG still instead of a video")
    parser.add_argument("--at", type=float, default=None, help="--png: time in seconds of the still")
    parser.add_argument("--sheet", type=int, default=0, metavar="N",
                        help="--png: contact sheet of N frames spread over the animation")
    parser.add_argument("--set", default=None, metavar="NAME=W,...",
                        help="--png without --csv: weights of the still, e.g. jawOpen=0.7")
    parser.add_argument("--shapes", action="store_true",
                        help="--png: contact sheet of every shape alone at weight 1")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("-q", "--quiet", action="store_true", help="no 'wrote ...' line")


def _still(args, rig, renderer, out: Path) -> int:
    from anytalk_rt.train_distill.teacher.video.media_write import contact_sheet, write_png

    if args.shapes:
        imgs = [renderer.render()]
        labels = ["neutral"]
        for i, n in enumerate(rig.names):
            w = np.zeros(rig.n_shapes, np.float32)
            w[i] = 1.0
            imgs.append(renderer.render(w))
            labels.append(n)
        write_png(out, contact_sheet(imgs, labels=labels))
    elif args.csv:
        curves = read_curves(args.csv, args.csv_fps)
        weights = curves_to_rig(curves, rig)
        if args.sheet and args.sheet > 1:
            at = np.linspace(0.0, max(curves.duration - 1e-6, 0.0), args.sheet)
            frames = sample_at(curves.times, weights, at)
            write_png(out, contact_sheet([renderer.render(w) for w in frames],
                                         labels=[f"{t:.2f} s" for t in at]))
        else:
            t = 0.0 if args.at is None else float(args.at)
            write_png(out, renderer.render(sample_at(curves.times, weights, np.array([t]))[0]))
    else:
        write_png(out, renderer.render(_parse_set(args.set, rig)))
    if not args.quiet:
        print(f"wrote {out}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Render stills or a video; returns the exit code."""
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.train_distill.teacher.video.media_write import write_mp4
    from anytalk_rt.train_distill.teacher.video.render import Renderer
    from anytalk_rt.train_distill.teacher.store import n_frames_for

    out = Path(args.output)
    png = args.png or out.suffix.lower() == ".png"
    if not (0 < args.fps <= 240):
        raise AnyTalkError(f"--fps must be in (0, 240], got {args.fps:g}")
    if not png and out.suffix.lower() not in (".mp4", ".m4v", ".mov"):
        raise AnyTalkError(f"{out}: video output must end in .mp4 (or use --png for a still)")
    if args.audio is not None and not Path(args.audio).is_file():
        raise AnyTalkError(f"{args.audio}: audio file not found; check the path")
    rig = load_rig(args.rig)
    renderer = Renderer(rig, size=args.size, ssaa=args.ssaa)
    if png:
        return _still(args, rig, renderer, out)
    if not args.csv:
        raise AnyTalkError("a video needs --csv ANIM (the animation); use --png for a still")
    curves = read_curves(args.csv, args.csv_fps)
    weights = curves_to_rig(curves, rig)
    if args.audio is not None:
        from anytalk_rt.runtime.audio_io import read_audio

        samples, sr = read_audio(args.audio)
        duration = samples.shape[0] / sr
    else:
        duration = curves.duration
    n = max(1, n_frames_for(duration, args.fps))
    frames = sample_at(curves.times, weights, np.arange(n) / args.fps)
    count = write_mp4(out, (renderer.render(w) for w in frames), args.fps,
                      (args.size, args.size), audio=args.audio, n_frames=n,
                      progress=not args.no_progress)
    if not args.quiet:
        print(f"wrote {out} ({count} frames, {count / args.fps:.2f} s at {args.fps:g} fps)")
    return 0
