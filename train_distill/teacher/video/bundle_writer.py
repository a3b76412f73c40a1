"""Writing the CsF job bundle: everything a GPU host needs to run the full AnyTalk teacher.

``anytalk-rt teacher anytalk-bundle --rig R --audio-dir A --out BUNDLE`` writes the layout
listed in :mod:`~anytalk_rt.train_distill.teacher.video.bundle` (its one description), with
``bundle.json`` written last (it marks the bundle complete).
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.train_distill.teacher.video.bundle_driver import driver_script
from anytalk_rt.train_distill.teacher.video.bundle_format import (CSF_TRAIN_STEPS, FACE_WEIGHT, FIXED_CSF_SIZE, FORMAT,
                                                                  FPS, FRAME_TOLERANCE, LIP_WEIGHT, POSE_WEIGHT,
                                                                  SAMPLE_RATE, VERSION, BundleError, character_name,
                                                                  json_bytes, n_frames_at, safe_id, sha256_bytes,
                                                                  write_if_changed)
from anytalk_rt.train_distill.teacher.video.bundle_stills import (CachingRenderer, mouth_shapes, plan_stills,
                                                                  stills_complete)
from anytalk_rt.train_distill.teacher.video.media_write import png_bytes
from anytalk_rt.train_distill.teacher.video.speech_corpus import SpeechFile, scan_speech, select_clips


@dataclass
class BundleSummary:
    """What :func:`write_bundle` did."""

    out: Path
    stills: int = 0
    stills_written: int = 0
    clips: int = 0
    clips_written: int = 0
    speakers: int = 0
    seconds: float = 0.0
    skipped_shapes: list[str] = field(default_factory=list)
    unreadable: list[tuple[str, str]] = field(default_factory=list)

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        out = [f"{self.out}: {self.stills} stills ({self.stills_written} written), {self.clips} clips "
               f"from {self.speakers} speakers, {self.seconds / 3600:.2f} h of speech "
               f"({self.clips_written} clips written), ~{self.seconds * FPS:.0f} frames to generate"]
        if self.skipped_shapes:
            out.append(f"  left out (no geometry): {', '.join(self.skipped_shapes)}")
        out += [f"  unreadable {p}: {why}" for p, why in self.unreadable[:20]]
        if len(self.unreadable) > 20:
            out.append(f"  ... {len(self.unreadable) - 20} more unreadable files")
        out.append(f"  next: copy {self.out} to the GPU host and run 'bash {self.out.name}/run_csf.sh' "
                   "from the AnyTalk_CsF repo root (--dry-run prints the commands)")
        return out



def write_bundle(out_dir: str | os.PathLike, rig, audio_dir: str | os.PathLike, clips: int = 1600,
                 size: int = 512, seed: int = 0, min_s: float = 2.0, max_s: float = 12.0,
                 speakers_manifest: str | os.PathLike | None = None, detector=None, ssaa: int = 2,
                 weight: float = 1.0, rig_spec: str = "", progress: bool = False) -> BundleSummary:
    """Write (or complete) a CsF job bundle for ``rig`` at ``out_dir``; see the module docstring.

    Re-running with the same arguments rewrites nothing that is already correct; other
    arguments on an existing bundle are refused. Stops with :class:`RigError` naming the
    shapes whose renders have no detectable face, before anything is written.
    """
    from anytalk_rt.train_distill.teacher.video.auto_landmarks import preflight
    from anytalk_rt.train_distill.teacher.video.render import Renderer

    out = Path(out_dir)
    request = {"rig": str(rig_spec), "rig_id": rig.rig_id, "audio_dir": str(Path(audio_dir).resolve()),
               "clips": int(clips), "size": int(size), "seed": int(seed), "min_s": float(min_s),
               "max_s": float(max_s), "ssaa": int(ssaa), "weight": float(weight),
               "speakers_manifest": str(speakers_manifest) if speakers_manifest else None}
    info_path = out / "bundle.json"
    if info_path.is_file():
        try:
            old = json.loads(info_path.read_text(encoding="utf-8")).get("request")
        except (OSError, ValueError, AttributeError):
            raise BundleError(f"{info_path}: unreadable; delete the bundle folder and write it again") from None
        diff = sorted(k for k in request if old is None or old.get(k) != request[k])
        if diff:
            raise BundleError(f"{out}: bundle was written with other settings ({', '.join(diff)}); "
                              "use a new --out folder or the original arguments")
    if rig.landmark_vertices is None:
        raise RigError(f"{rig.source or rig.rig_id}: the rig has no landmark vertices; find them with "
                       "auto landmarks or give them with --landmark-vertices")
    if not 64 <= int(size) <= 4096 or int(size) % 2:
        raise BundleError(f"--size must be an even number of pixels in 64..4096, got {size}")
    summary = BundleSummary(out=out)

    # 1. The clip plan (cheap, and fails early on a bad audio folder).
    manifest_path = out / "clips.jsonl"
    if manifest_path.is_file() and info_path.is_file():
        plan = [json.loads(x) for x in manifest_path.read_text(encoding="utf-8").splitlines() if x.strip()]
        chosen = [SpeechFile(Path(e["source"]), e["speaker"], float(e["source_duration"]), e.get("text", ""))
                  for e in plan]
    else:
        scan = scan_speech(audio_dir, speakers_manifest)
        summary.unreadable = scan.unreadable
        chosen = select_clips(scan.files, clips, min_s, max_s, seed)
        if not chosen:
            raise BundleError(f"{audio_dir}: no speech file of {min_s:g}-{max_s:g} s found "
                              f"({len(scan.files)} files scanned); give a folder of WAV/FLAC speech")

    # 2. Stills and preflight, in memory first: nothing is written when a render fails.
    mouth = mouth_shapes(rig)
    stills, summary.skipped_shapes = plan_stills(rig, mouth, weight)
    stills_json = out / "stills.json"
    have = stills_complete(out, stills_json, stills)
    if not have:
        if detector is None:
            from anytalk_rt.train_distill.teacher.video.landmark_detect import DlibDetector

            detector = DlibDetector()
        r = CachingRenderer(Renderer(rig, size=size, ssaa=ssaa))
        shapes = [s.shape for s in stills if s.shape is not None and s.copy == 0]
        pre = preflight(rig, detector, size=size, weight=weight, shapes=shapes, renderer=r)
        files = {}
        for s in stills:
            w = None
            if s.shape is not None:
                w = np.zeros(rig.n_shapes, np.float32)
                w[rig.index(s.shape)] = s.weight
            files[s.file] = png_bytes(r.render(w))
        out.mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            summary.stills_written += write_if_changed(out / "stills" / name, data)
        # Stale stills (another rig's) would be trained on: the folder holds exactly these.
        for extra in (out / "stills").iterdir():
            if extra.name not in files:
                extra.unlink()
        write_if_changed(out / "source" / "neutral.png", files["000_neutral.png"])
        write_if_changed(out / "preflight.json", json_bytes(
            {"detector": detector.name, "size": size, "detected": pre.detected, "failed": pre.failed}))
        write_if_changed(stills_json, json_bytes(
            [{**asdict(s), "sha256": sha256_bytes(files[s.file])} for s in stills]))
    summary.stills = len(stills)
    buf = _rig_bytes(rig)
    write_if_changed(out / "rig.npz", buf)

    # 3. Speech clips: 16 kHz mono 16-bit WAV, skipped when already there with the same bytes.
    entries = _write_clips(out, chosen, summary, progress)
    write_if_changed(manifest_path, "".join(json.dumps(e, sort_keys=True) + "\n" for e in entries).encode())
    write_if_changed(out / "clips.tsv", "".join(
        f"{e['clip_id']}\t{e['audio']}\t{e['output']}\t{e['n_frames']}\n" for e in entries).encode())
    summary.clips = len(entries)
    summary.speakers = len({e["speaker"] for e in entries})
    summary.seconds = float(sum(e["duration"] for e in entries))

    # 4. Configs, driver, description (last: its presence marks a complete bundle).
    name = character_name(rig.rig_id)
    net_dir = f"outputs/csf/{name}/modules/net-{CSF_TRAIN_STEPS}.pth"
    n_stills = len(stills)
    write_if_changed(out / "configs" / "csf_overrides.json", json_bytes({
        "data.train_meta_paths": [f"data/{name}_stage2.json"], "data.train_width": FIXED_CSF_SIZE,
        "data.train_height": FIXED_CSF_SIZE, "data.fps": FPS, "exp_name": name,
        "output_dir": "./outputs/csf", "solver.max_train_steps": CSF_TRAIN_STEPS,
        "ref_img_path": [f"data/{name}/images/0000/0001.png"]}))
    write_if_changed(out / "configs" / "inference.json", json_bytes({
        "source_image": "source/neutral.png", "net_dir": net_dir, "pose_weight": POSE_WEIGHT,
        "face_weight": FACE_WEIGHT, "lip_weight": LIP_WEIGHT, "fps": FPS, "size": FIXED_CSF_SIZE}))
    write_if_changed(out / "run_csf.sh", driver_script(name, n_stills, net_dir).encode(), mode=0o755)
    for sub in ("videos", "logs"):
        (out / sub).mkdir(exist_ok=True)
    write_if_changed(info_path, json_bytes({
        "format": FORMAT, "version": VERSION, "request": request, "rig_id": rig.rig_id,
        "shape_names": list(rig.names), "mouth_shapes": mouth, "character": name,
        "stills": n_stills, "clips": len(entries), "fps": FPS, "sample_rate": SAMPLE_RATE,
        "render_size": int(size), "frame_tolerance": FRAME_TOLERANCE, "source_image": "source/neutral.png",
        "net_dir": net_dir, "manifest": "clips.jsonl"}))
    return summary


def _rig_bytes(rig) -> bytes:
    fd, tmp = tempfile.mkstemp(suffix=".npz")
    os.close(fd)
    try:
        rig.save(tmp)
        return Path(tmp).read_bytes()
    finally:
        os.unlink(tmp)


def _wav_bytes(x: np.ndarray) -> bytes:
    import io

    import soundfile as sf

    bio = io.BytesIO()
    sf.write(bio, np.clip(x, -1.0, 1.0).astype(np.float32), SAMPLE_RATE, subtype="PCM_16", format="WAV")
    return bio.getvalue()


def _write_clips(out: Path, chosen: list[SpeechFile], summary: BundleSummary, progress: bool) -> list[dict]:
    from anytalk_rt.runtime.audio_io import load_mono

    entries = []
    used: set[str] = set()
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=len(chosen), desc="clips", unit="clip", file=sys.stderr)
    (out / "clips").mkdir(parents=True, exist_ok=True)
    for f in chosen:
        stem = f.path.stem
        # LibriSpeech stems already start with the speaker id.
        cid = safe_id(stem if stem.startswith(f"{f.speaker}-") else f"{f.speaker}-{stem}")
        base, k = cid, 1
        while cid in used:
            k += 1
            cid = f"{base}_{k}"
        used.add(cid)
        wav = out / "clips" / f"{cid}.wav"
        # Converting is deterministic, so an existing file with the right length is kept.
        x = load_mono(f.path, SAMPLE_RATE)
        data = _wav_bytes(x)
        summary.clips_written += write_if_changed(wav, data)
        duration = len(x) / SAMPLE_RATE
        entries.append({"clip_id": cid, "audio": f"clips/{cid}.wav", "output": f"videos/{cid}.mp4",
                        "duration": round(duration, 6), "n_frames": n_frames_at(duration),
                        "fps": FPS, "sample_rate": SAMPLE_RATE, "sha256": sha256_bytes(data),
                        "speaker": f.speaker, "text": f.text, "source": str(f.path),
                        "source_duration": round(f.duration, 6)})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return entries


