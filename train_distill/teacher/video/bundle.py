"""Reading a CsF job bundle back: everything a GPU host needs to run the full AnyTalk teacher.

``anytalk-rt teacher anytalk-bundle --rig R --audio-dir A --out BUNDLE`` writes (see
:mod:`~anytalk_rt.train_distill.teacher.video.bundle_writer`)::

    BUNDLE/bundle.json      format, request, rig id, counts, CsF settings (written last)
    BUNDLE/rig.npz          the rig (with landmark vertices) the videos are lifted with
    BUNDLE/source/neutral.png   the source image of every inference
    BUNDLE/stills/NNN_<shape>[_copyK].png   neutral + one still per shape at weight 1;
                            mouth shapes 4x as distinct files (CsF trains on them)
    BUNDLE/stills.json      still file -> shape, weight, mouth flag, sha256
    BUNDLE/preflight.json   face detected on the neutral and on every still
    BUNDLE/clips/<id>.wav   the speech clips, 16 kHz mono 16-bit
    BUNDLE/clips.jsonl      manifest: clip_id, audio, output, duration, n_frames
                            (ceil(duration*25)), fps, sample_rate, sha256, speaker, text, source
    BUNDLE/clips.tsv        the same for the driver script (id, audio, output, n_frames)
    BUNDLE/configs/csf_overrides.json   keys the driver sets in CsF's configs/train/csf.yaml
    BUNDLE/configs/inference.json       pose 0 / face 1 / lip 2, fps, source image, net_dir
    BUNDLE/run_csf.sh       driver for the AnyTalk_CsF repo root (idempotent steps, logs)
    BUNDLE/videos/<id>.mp4  (later) the generated videos; BUNDLE/logs/<id>.log per clip

Paths in a bundle are relative to it and never trusted when read back
(:func:`resolve_inside`): an entry pointing outside the bundle is rejected on its own.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from anytalk_rt.train_distill.teacher.video.bundle_format import (FORMAT, FPS, FRAME_TOLERANCE, ID_RE, BundleError,
                                                                  resolve_inside, safe_id)


@dataclass
class BundleClip:
    """One manifest entry of a bundle, with its paths resolved inside the bundle.

    ``problem`` is set (and the paths are None) when the entry is unusable.
    """

    clip_id: str
    n_frames: int
    duration: float
    audio: Path | None
    output: Path | None
    sha256: str = ""
    problem: str | None = None
    entry: dict = field(default_factory=dict)


class Bundle:
    """A CsF job bundle read back from disk (see :func:`write_bundle`)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.dir = Path(path)
        info_path = self.dir / "bundle.json"
        try:
            self.info = json.loads(info_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise BundleError(f"{self.dir}: not a CsF bundle (no bundle.json); write one with "
                              "'anytalk-rt teacher anytalk-bundle --out DIR'") from None
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise BundleError(f"{info_path}: unreadable ({exc}); write the bundle again") from None
        if not isinstance(self.info, dict) or self.info.get("format") != FORMAT:
            raise BundleError(f"{info_path}: not an AnyTalk CsF bundle (format is not '{FORMAT}')")
        self.fps = float(self.info.get("fps", FPS))
        self.frame_tolerance = int(self.info.get("frame_tolerance", FRAME_TOLERANCE))
        self.clips = self._read_manifest()

    def _read_manifest(self) -> list[BundleClip]:
        path = self.dir / "clips.jsonl"
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise BundleError(f"{path}: cannot read the clip manifest ({exc}); write the bundle again") from None
        clips, seen = [], set()
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                e = json.loads(line)
                cid = str(e["clip_id"])
                nf, dur = int(e["n_frames"]), float(e["duration"])
            except (ValueError, KeyError, TypeError):
                clips.append(BundleClip(f"line{n}", 0, 0.0, None, None,
                                        problem=f"{path}:{n}: not a manifest entry"))
                continue
            try:
                if not ID_RE.match(cid) or cid in seen:
                    raise BundleError(f"{path}:{n}: bad or repeated clip id {cid!r}")
                seen.add(cid)
                audio = resolve_inside(self.dir, e["audio"])
                output = resolve_inside(self.dir, e["output"])
                if output.suffix.lower() != ".mp4":
                    raise BundleError(f"{path}:{n}: output '{e['output']}' is not an .mp4")
                clips.append(BundleClip(cid, nf, dur, audio, output, str(e.get("sha256", "")), entry=e))
            except (BundleError, KeyError) as exc:
                msg = str(exc) if isinstance(exc, BundleError) else f"{path}:{n}: missing {exc}"
                clips.append(BundleClip(safe_id(cid), nf, dur, None, None, problem=msg, entry=e))
        return clips

    @property
    def source_image(self) -> Path:
        """The neutral render every inference starts from."""
        return resolve_inside(self.dir, self.info.get("source_image", "source/neutral.png"))

    @property
    def rig_path(self) -> Path:
        """The rig saved in the bundle."""
        return self.dir / "rig.npz"

    def load_rig(self):
        """The bundle's rig (with its landmark vertices)."""
        from anytalk_rt.rig_io import load_rig

        return load_rig(self.rig_path)

    def video_ok(self, clip: BundleClip) -> tuple[bool, str]:
        """Whether ``clip``'s output video is finished: readable, the bundle's fps, right frame count."""
        if clip.output is None:
            return False, clip.problem or "unusable entry"
        return video_is_valid(clip.output, clip.n_frames, self.fps, self.frame_tolerance)


def video_is_valid(path: Path, n_frames: int, fps: float = FPS, tolerance: int = FRAME_TOLERANCE
                   ) -> tuple[bool, str]:
    """(ok, reason): ``path`` is a readable video of ``n_frames`` (± ``tolerance``) at ``fps``."""
    from anytalk_rt.train_distill.teacher.video.video_io import VideoRejected, probe_video

    if not Path(path).is_file():
        return False, "no video yet"
    try:
        info = probe_video(path)
    except VideoRejected as exc:
        return False, str(exc)
    if abs(info.fps - fps) > 0.01:
        return False, f"{path}: {info.fps:g} fps, expected {fps:g}"
    if abs(info.n_frames - n_frames) > tolerance:
        return False, f"{path}: {info.n_frames} frames, expected {n_frames}"
    return True, ""

