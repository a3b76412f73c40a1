"""The CsF job bundle: everything a GPU host needs to run the full AnyTalk teacher.

``anytalk-rt teacher anytalk-bundle --rig R --audio-dir A --out BUNDLE`` writes::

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

import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from anytalk_rt.atomic import atomic_write_bytes
from anytalk_rt.errors import AnyTalkError, RigError

FORMAT = "anytalk-csf-bundle"
VERSION = 1
FPS = 25
SAMPLE_RATE = 16000
MOUTH_COPIES = 4
#: Largest talk-landmark displacement (mouth widths) at weight 1 that makes a shape a mouth shape.
MOUTH_THRESHOLD = 0.03
#: Inference controls of AnyTalk (DESIGN.md section 6).
POSE_WEIGHT, FACE_WEIGHT, LIP_WEIGHT = 0.0, 1.0, 2.0
CSF_TRAIN_STEPS = 100
#: CsF trains and generates at 512x512 whatever the render size (Hallo's resolution).
FIXED_CSF_SIZE = 512
#: Frames a generated video may differ from ceil(duration*fps) and still count as finished.
FRAME_TOLERANCE = 1
AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg", ".mp3")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,150}$")


class BundleError(AnyTalkError):
    """A bundle cannot be written or read; the message names the file and the fix."""


# ---------------------------------------------------------------------- small helpers
def n_frames_at(duration: float, fps: float = FPS) -> int:
    """Frames CsF generates for ``duration`` seconds: ceil(duration*fps)."""
    return int(math.ceil(round(duration * fps, 6)))


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of bytes."""
    return hashlib.sha256(data).hexdigest()


def sha256_path(path: Path) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_if_changed(path: Path, data: bytes, mode: int | None = None) -> bool:
    """Write ``data`` unless ``path`` already holds exactly these bytes; True when written."""
    if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
        if mode is not None and (path.stat().st_mode & 0o777) != mode:
            os.chmod(path, mode)
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data, mode)
    return True


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode("utf-8")


def safe_id(text: str) -> str:
    """A portable clip id (letters, digits, ``._+-``; starts with a letter or digit)."""
    s = re.sub(r"[^A-Za-z0-9._+-]", "_", text).lstrip("._+-")
    return (s or "clip")[:150]


def resolve_inside(root: Path, rel: str) -> Path:
    """``root/rel`` when it stays inside ``root`` (no absolute path, '..' or symlink escape).

    Raises :class:`BundleError` naming the entry otherwise.
    """
    if not isinstance(rel, str) or not rel or "\x00" in rel:
        raise BundleError(f"{root}: bad path {rel!r} in the bundle manifest")
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts:
        raise BundleError(f"{root}: path '{rel}' in the bundle manifest leaves the bundle; "
                          "bundle paths must be relative and inside it")
    full = (root / p).resolve()
    if full != root.resolve() and root.resolve() not in full.parents:
        raise BundleError(f"{root}: path '{rel}' in the bundle manifest resolves outside the bundle")
    return root / p


# ---------------------------------------------------------------------- clip selector
@dataclass
class SpeechFile:
    """One candidate speech file of a corpus."""

    path: Path
    speaker: str
    duration: float
    text: str = ""


@dataclass
class ScanResult:
    """Candidates of :func:`scan_speech` and the files that could not be used."""

    files: list[SpeechFile] = field(default_factory=list)
    unreadable: list[tuple[str, str]] = field(default_factory=list)


def _duration(path: Path) -> float:
    """Seconds of audio from the file header (soundfile), else by decoding it."""
    try:
        import soundfile as sf

        info = sf.info(str(path))
        if info.frames > 0 and info.samplerate > 0:
            return info.frames / info.samplerate
    except Exception:  # soundfile raises several types; fall back to a full read
        pass
    from anytalk_rt.runtime.audio_io import read_audio

    x, sr = read_audio(path)
    return x.shape[0] / sr


def _manifest_entries(folder: Path, manifest: Path) -> Iterable[tuple[Path, str, str]]:
    """(audio, transcript, speaker) from a JSON-lines manifest ``{"audio", "speaker", "text"}``."""
    try:
        lines = manifest.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BundleError(f"{manifest}: cannot read the speaker manifest ({exc})") from None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            e = json.loads(line)
            rel = e.get("audio") or e.get("path")
            speaker = str(e["speaker"])
        except (ValueError, KeyError, AttributeError, TypeError):
            raise BundleError(f"{manifest}:{n}: each line must be JSON with 'audio' and 'speaker'") from None
        p = Path(rel)
        yield (p if p.is_absolute() else folder / p), str(e.get("text", "")), speaker


def scan_speech(folder: str | os.PathLike, manifest: str | os.PathLike | None = None) -> ScanResult:
    """Speech files under ``folder`` (recursive) with speaker, duration and transcript.

    Speakers come from ``manifest`` (JSON lines ``{"audio", "speaker", "text"?}``) when
    given, else LibriSpeech ``*.trans.txt`` ids (``<speaker>-<chapter>-<n>``), else the
    parent folder's name. Transcripts are optional (``name.txt`` next to the audio).
    """
    root = Path(folder)
    if not root.is_dir():
        raise BundleError(f"{root}: speech folder not found; give a folder of WAV/FLAC files")
    if manifest is not None:
        pairs: Iterable[tuple[Path, str, str]] = _manifest_entries(root, Path(manifest))
    else:
        from anytalk_rt.train_distill.teacher.speech.align import corpus_pairs

        pairs = corpus_pairs(root)
    out = ScanResult()
    seen: set[Path] = set()
    for audio, text, speaker in pairs:
        if audio in seen:
            continue
        seen.add(audio)
        if audio.suffix.lower() not in AUDIO_EXTENSIONS:
            continue
        try:
            if not audio.is_file():
                raise AnyTalkError("listed but missing")
            d = _duration(audio)
        except AnyTalkError as exc:
            out.unreadable.append((str(audio), str(exc)))
            continue
        out.files.append(SpeechFile(audio, speaker or audio.parent.name, float(d), text.strip()))
    # Plain folders (no transcripts) are also found by corpus_pairs; .ogg/.mp3 are not.
    if manifest is None:
        for audio in sorted(p for ext in (".ogg", ".mp3") for p in root.rglob(f"*{ext}")):
            try:
                out.files.append(SpeechFile(audio, audio.parent.name, float(_duration(audio))))
            except AnyTalkError as exc:
                out.unreadable.append((str(audio), str(exc)))
    return out


def select_clips(files: Sequence[SpeechFile], n: int, min_s: float = 2.0, max_s: float = 12.0,
                 seed: int = 0) -> list[SpeechFile]:
    """Pick up to ``n`` files of ``min_s``..``max_s`` seconds, balanced by speaker, seeded.

    Speakers take turns (in a seeded order), each contributing its files in a seeded
    order, so per-speaker counts differ by at most one until a speaker runs out.
    """
    if n < 1:
        raise BundleError(f"--clips must be >= 1, got {n}")
    if not 0 < min_s <= max_s:
        raise BundleError(f"clip length range {min_s}..{max_s} s is empty")
    rng = np.random.default_rng(seed)
    by_speaker: dict[str, list[SpeechFile]] = {}
    for f in sorted(files, key=lambda f: (f.speaker, str(f.path))):
        if min_s <= f.duration <= max_s:
            by_speaker.setdefault(f.speaker, []).append(f)
    speakers = sorted(by_speaker)
    speakers = [speakers[i] for i in rng.permutation(len(speakers))]
    queues = {s: [by_speaker[s][i] for i in rng.permutation(len(by_speaker[s]))] for s in speakers}
    picked: list[SpeechFile] = []
    while len(picked) < n and any(queues.values()):
        for s in speakers:
            if queues[s] and len(picked) < n:
                picked.append(queues[s].pop(0))
    return picked


# ---------------------------------------------------------------------- stills
@dataclass
class Still:
    """One still image of the bundle: ``shape`` is None for the neutral."""

    file: str
    shape: str | None
    weight: float
    mouth: bool
    copy: int = 0


def mouth_shapes(rig, threshold: float = MOUTH_THRESHOLD) -> list[str]:
    """Shapes that move the talk landmarks (lips, chin) by more than ``threshold`` mouth widths."""
    from anytalk_rt.landmarks import RigLandmarks

    rl = RigLandmarks(rig)
    out = []
    for i, name in enumerate(rig.names):
        w = np.zeros(rig.n_shapes, np.float32)
        w[i] = 1.0
        if float(np.abs(rl.features(w)).max()) > threshold:
            out.append(name)
    return out


def plan_stills(rig, mouth: Sequence[str], weight: float = 1.0) -> tuple[list[Still], list[str]]:
    """The still files in CsF's lexical order and the shapes left out (no geometry).

    The neutral comes first, then every shape alone at ``weight``; mouth shapes get
    :data:`MOUTH_COPIES` files each (``..._copy1`` etc. sort right after the first).
    """
    mouth_set = set(mouth)
    stills = [Still("000_neutral.png", None, 0.0, False)]
    skipped = []
    for i, name in enumerate(rig.names):
        if not np.any(rig.deltas[i]):
            skipped.append(name)  # renders identical to the neutral (e.g. facecap's tongueOut)
            continue
        stem = f"{i + 1:03d}_{safe_id(name)}"
        is_mouth = name in mouth_set
        stills.append(Still(f"{stem}.png", name, weight, is_mouth))
        if is_mouth:
            stills += [Still(f"{stem}_copy{k}.png", name, weight, True, k) for k in range(1, MOUTH_COPIES)]
    return stills, skipped


class _CachingRenderer:
    """A renderer that remembers its images, so the preflight's renders are written as stills."""

    def __init__(self, renderer) -> None:
        self._r = renderer
        self.size = renderer.size
        self._cache: dict[bytes, np.ndarray] = {}

    def render(self, weights=None) -> np.ndarray:
        key = b"" if weights is None else np.asarray(weights, np.float32).tobytes()
        if key not in self._cache:
            self._cache[key] = self._r.render(weights)
        return self._cache[key]


def _png(image: np.ndarray) -> bytes:
    from anytalk_rt.train_distill.teacher.video.media_write import png_bytes

    return png_bytes(image)


# ---------------------------------------------------------------------- the bundle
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


def character_name(rig_id: str) -> str:
    """The CsF data set / experiment name of a rig."""
    return "anytalk_" + re.sub(r"[^A-Za-z0-9_]", "_", rig_id)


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
    have = _stills_complete(out, stills_json, stills)
    if not have:
        if detector is None:
            from anytalk_rt.train_distill.teacher.video.landmark_detect import DlibDetector

            detector = DlibDetector()
        r = _CachingRenderer(Renderer(rig, size=size, ssaa=ssaa))
        shapes = [s.shape for s in stills if s.shape is not None and s.copy == 0]
        pre = preflight(rig, detector, size=size, weight=weight, shapes=shapes, renderer=r)
        files = {}
        for s in stills:
            w = None
            if s.shape is not None:
                w = np.zeros(rig.n_shapes, np.float32)
                w[rig.index(s.shape)] = s.weight
            files[s.file] = _png(r.render(w))
        out.mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            summary.stills_written += write_if_changed(out / "stills" / name, data)
        # Stale stills (another rig's) would be trained on: the folder holds exactly these.
        for extra in (out / "stills").iterdir():
            if extra.name not in files:
                extra.unlink()
        write_if_changed(out / "source" / "neutral.png", files["000_neutral.png"])
        write_if_changed(out / "preflight.json", _json_bytes(
            {"detector": detector.name, "size": size, "detected": pre.detected, "failed": pre.failed}))
        write_if_changed(stills_json, _json_bytes(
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
    write_if_changed(out / "configs" / "csf_overrides.json", _json_bytes({
        "data.train_meta_paths": [f"data/{name}_stage2.json"], "data.train_width": FIXED_CSF_SIZE,
        "data.train_height": FIXED_CSF_SIZE, "data.fps": FPS, "exp_name": name,
        "output_dir": "./outputs/csf", "solver.max_train_steps": CSF_TRAIN_STEPS,
        "ref_img_path": [f"data/{name}/images/0000/0001.png"]}))
    write_if_changed(out / "configs" / "inference.json", _json_bytes({
        "source_image": "source/neutral.png", "net_dir": net_dir, "pose_weight": POSE_WEIGHT,
        "face_weight": FACE_WEIGHT, "lip_weight": LIP_WEIGHT, "fps": FPS, "size": FIXED_CSF_SIZE}))
    write_if_changed(out / "run_csf.sh", driver_script(name, n_stills, net_dir).encode(), mode=0o755)
    for sub in ("videos", "logs"):
        (out / sub).mkdir(exist_ok=True)
    write_if_changed(info_path, _json_bytes({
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


def _stills_complete(out: Path, stills_json: Path, stills: list[Still]) -> bool:
    """True when every planned still is on disk with its recorded checksum (re-run fast path)."""
    if not stills_json.is_file() or not (out / "preflight.json").is_file():
        return False
    try:
        rec = {e["file"]: e for e in json.loads(stills_json.read_text(encoding="utf-8"))}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    for s in stills:
        e = rec.get(s.file)
        p = out / "stills" / s.file
        if e is None or e.get("shape") != s.shape or not p.is_file() or sha256_path(p) != e.get("sha256"):
            return False
    return len(rec) == len(stills) and (out / "source" / "neutral.png").is_file()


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


# ---------------------------------------------------------------------- reading a bundle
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
                if not _ID_RE.match(cid) or cid in seen:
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
    from anytalk_rt.train_distill.teacher.video.video_teacher import VideoRejected, probe_video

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


# ---------------------------------------------------------------------- the driver script
def driver_script(name: str, n_stills: int, net_dir: str) -> str:
    """The bash driver run from the AnyTalk_CsF repo root (see its header for usage)."""
    return _DRIVER.replace("@NAME@", name).replace("@N_STILLS@", str(n_stills)) \
        .replace("@NET_DIR@", net_dir).replace("@STEPS@", str(CSF_TRAIN_STEPS)) \
        .replace("@FPS@", str(FPS)).replace("@TOL@", str(FRAME_TOLERANCE)) \
        .replace("@POSE@", f"{POSE_WEIGHT:g}").replace("@FACE@", f"{FACE_WEIGHT:g}") \
        .replace("@LIP@", f"{LIP_WEIGHT:g}")


_DRIVER = r"""#!/usr/bin/env bash
# AnyTalk CsF driver, written by 'anytalk-rt teacher anytalk-bundle'.
#
# Run from the root of an AnyTalk_CsF checkout with Hallo's pretrained_models/ in place:
#     bash /path/to/BUNDLE/run_csf.sh [--dry-run] [--step static|preprocess|train|infer|all]
# Steps (each skipped when its output exists and is valid, so a re-run resumes):
#   static      stills -> 10 s still videos (create_static_videos.py)
#   preprocess  Hallo preprocessing steps 1 and 2 + stage-2 meta info; stops if a still was dropped
#   train       character-specific fine-tuning (train_csf.py) -> @NET_DIR@
#   infer       one video per speech clip into BUNDLE/videos (pose @POSE@, face @FACE@, lip @LIP@),
#               a log per clip in BUNDLE/logs; failures listed in BUNDLE/logs/failed.txt
#               (exit status 1 when a clip failed; re-run to retry only the unfinished clips)
# Environment: PYTHON (python), ACCELERATE (accelerate), SHARD/NSHARDS (split the clips over
# several hosts by hand; or use 'anytalk-rt teacher anytalk-run' for a Ray fan-out).
# One job per working copy: CsF's cache files collide across concurrent jobs.
set -euo pipefail

BUNDLE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
CSF_ROOT="$(pwd)"
NAME="@NAME@"
N_STILLS=@N_STILLS@
FPS=@FPS@
TOL=@TOL@
NET_DIR="@NET_DIR@"
PYTHON="${PYTHON:-python}"
ACCELERATE="${ACCELERATE:-accelerate}"
SHARD="${SHARD:-0}"
NSHARDS="${NSHARDS:-1}"
DATA="data/$NAME"
DRY=0
STEP=all

while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1 ;;
    --step) shift; STEP="${1:-}" ;;
    -h|--help) sed -n '2,16p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "run_csf.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done
case "$STEP" in static|preprocess|train|infer|all) ;; *) echo "run_csf.sh: unknown step '$STEP'" >&2; exit 2 ;; esac

mkdir -p "$BUNDLE/logs" "$BUNDLE/videos"
LOG="$BUNDLE/logs/run_csf.log"

say() {
  if [ "$DRY" = 1 ]; then echo "# $*" >&2; else echo "[$(date '+%F %T')] $*" | tee -a "$LOG" >&2; fi
}

# run LOGFILE CMD...: print the exact command; execute it unless --dry-run, output to LOGFILE.
run() {
  local logfile="$1"; shift
  printf '%q ' "$@"; echo
  if [ "$DRY" = 1 ]; then return 0; fi
  { echo "[$(date '+%F %T')] $(printf '%q ' "$@")"; } >> "$logfile"
  "$@" < /dev/null >> "$logfile" 2>&1  # stdin closed: ffmpeg & co. would eat the clip list
}

count() { find "$1" -maxdepth 1 -type f -name "$2" -size +0 2>/dev/null | wc -l | tr -d ' '; }

# valid_video FILE FRAMES: non-empty, and (with ffprobe) FRAMES +- TOL video frames.
valid_video() {
  [ -s "$1" ] || return 1
  command -v ffprobe >/dev/null 2>&1 || return 0
  local n
  n="$(ffprobe -v error -select_streams v:0 -count_packets -show_entries stream=nb_read_packets \
       -of csv=p=0 "$1" 2>/dev/null | head -n1 | tr -d '[:space:]')" || return 1
  [ -n "$n" ] || return 1
  local d=$(( n > $2 ? n - $2 : $2 - n ))
  [ "$d" -le "$TOL" ]
}

if [ "$DRY" = 0 ] && [ ! -f scripts/inference.py ]; then
  echo "run_csf.sh: run this from the AnyTalk_CsF repo root (no scripts/inference.py in $CSF_ROOT)" >&2
  exit 2
fi

step_static() {
  if [ "$(count "$DATA/videos" '*.mp4')" = "$N_STILLS" ]; then say "static: $N_STILLS still videos present, skipped"; return; fi
  mkdir -p "$DATA/videos"
  say "static: $N_STILLS stills -> $DATA/videos"
  run "$LOG" "$PYTHON" scripts/create_static_videos.py --input-dir "$BUNDLE/stills" \
      --output-dir "$DATA/videos" --duration 10 --fps "$FPS" --overwrite
}

step_preprocess() {
  if [ "$(count "$DATA/face_mask" '*.png')" = "$N_STILLS" ]; then
    say "preprocess 1: skipped"
  else
    run "$LOG" "$PYTHON" -m scripts.data_preprocess --input_dir "$DATA/videos" --step 1
  fi
  if [ "$DRY" = 0 ] && [ "$(count "$DATA/face_mask" '*.png')" != "$N_STILLS" ]; then
    say "preprocess dropped stills (no face found); missing masks:"
    for i in $(seq 0 $((N_STILLS - 1))); do
      f="$(printf '%04d' "$i")"
      [ -s "$DATA/face_mask/$f.png" ] || say "  $f.mp4 <- $(ls "$BUNDLE/stills" | sed -n "$((i + 1))p")"
    done
    exit 1
  fi
  if [ "$(count "$DATA/face_emb" '*.pt')" = "$N_STILLS" ] && [ "$(count "$DATA/audio_emb" '*.pt')" = "$N_STILLS" ]; then
    say "preprocess 2: skipped"
  else
    run "$LOG" "$PYTHON" -m scripts.data_preprocess --input_dir "$DATA/videos" --step 2
  fi
  if [ -s "data/${NAME}_stage2.json" ]; then
    say "meta info: skipped"
  else
    run "$LOG" "$PYTHON" scripts/extract_meta_info_stage2.py --root_path "$DATA" --dataset_name "$NAME"
  fi
}

step_train() {
  if [ -s "$NET_DIR" ]; then say "train: $NET_DIR present, skipped"; return; fi
  local cfg="configs/train/$NAME.yaml"
  # CsF's own config with this character's paths (BUNDLE/configs/csf_overrides.json).
  run "$LOG" "$PYTHON" -c '
import json, sys, yaml
base, over, out = sys.argv[1:4]
cfg = yaml.safe_load(open(base))
for key, value in json.load(open(over)).items():
    node = cfg
    *parents, last = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
open(out, "w").write(yaml.safe_dump(cfg, sort_keys=False))
' configs/train/csf.yaml "$BUNDLE/configs/csf_overrides.json" "$cfg"
  local extra=()
  [ -f accelerate_config.yaml ] && extra=(--config_file accelerate_config.yaml)
  run "$LOG" "$ACCELERATE" launch ${extra[@]+"${extra[@]}"} scripts/train_csf.py --config "$cfg"
  if [ "$DRY" = 0 ] && [ ! -s "$NET_DIR" ]; then say "train: finished without $NET_DIR; see $LOG"; exit 1; fi
}

step_infer() {
  if [ "$DRY" = 0 ] && [ ! -s "$NET_DIR" ]; then say "infer: no $NET_DIR; run the train step first"; exit 1; fi
  local i=0 done=0 made=0 failed=0
  : > "$BUNDLE/logs/failed.txt.$SHARD"
  while IFS=$'\t' read -r id audio output frames <&3; do
    [ -n "$id" ] || continue
    i=$((i + 1))
    [ $(( (i - 1) % NSHARDS )) = "$SHARD" ] || continue
    case "$audio$output" in /*|*..*) say "$id: path outside the bundle, skipped"; continue ;; esac
    local out="$BUNDLE/$output" clog="$BUNDLE/logs/$id.log"
    if valid_video "$out" "$frames"; then done=$((done + 1)); continue; fi
    local tmp="$BUNDLE/videos/.$id.partial.mp4"
    rm -f "$tmp"
    if run "$clog" "$PYTHON" scripts/inference.py --source_image "$BUNDLE/source/neutral.png" \
        --driving_audio "$BUNDLE/$audio" --net_dir "$NET_DIR" --output "$tmp" \
        --pose_weight @POSE@ --face_weight @FACE@ --lip_weight @LIP@; then
      if [ "$DRY" = 1 ]; then continue; fi
      if valid_video "$tmp" "$frames"; then mv -f "$tmp" "$out"; made=$((made + 1)); say "$id: done"; continue; fi
      echo "[$(date '+%F %T')] output is not a $frames-frame video" >> "$clog"
    fi
    failed=$((failed + 1))
    echo "$id" >> "$BUNDLE/logs/failed.txt.$SHARD"
    say "$id: FAILED (see $clog)"
  done 3< "$BUNDLE/clips.tsv"
  say "infer: $done already done, $made generated, $failed failed"
  cat "$BUNDLE"/logs/failed.txt.* > "$BUNDLE/logs/failed.txt" 2>/dev/null || true
  [ "$failed" = 0 ]
}

case "$STEP" in
  static) step_static ;;
  preprocess) step_preprocess ;;
  train) step_train ;;
  infer) step_infer ;;
  all) step_static; step_preprocess; step_train; step_infer ;;
esac
"""
