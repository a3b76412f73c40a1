"""Teacher set -> in-memory training data and fixed-length random crops.

A 1,600-clip set (~3 h of 16 kHz audio) is ~700 MB as float32, so everything is held
in memory (``audio_dtype="float16"`` halves that). Crops are whole 10 ms frames:
a crop of ``n`` target frames starting at frame ``k`` is the audio of frames
``k - context .. k + n + lookahead`` (zero-padded past the clip's ends, like a stream
that starts in silence), and the student's output frames ``context .. context + n``
are compared with teacher frames ``k .. k + n``. Frame ``i`` of a clip is its value at
``t = i / 100`` s, and the student's frame ``j`` of an input is at ``t = j / 100`` s
from the input's start (``docs/ARCHITECTURE.md``), so the two line up exactly.

The split is the manifest's (``train``/``val``, by voice: the teacher build holds
whole voices out).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from anytalk_rt.timebase import FPS, HOP, SAMPLE_RATE
from anytalk_rt.train_distill.student.audio_fx import speed_crop
from anytalk_rt.train_distill.student.augment import Augmenter
from anytalk_rt.train_distill.teacher.speech.phones import ARPABET, BILABIAL, SIL
from anytalk_rt.train_distill.teacher.store import Clip, DatasetError, Phone, TeacherSet

#: Frame classes of the auxiliary phone targets: silence first, then the 39 ARPABET phones
#: (stress removed). Labels outside the list count as silence.
PHONE_CLASSES: tuple[str, ...] = (SIL,) + ARPABET
_PHONE_INDEX = {p: i for i, p in enumerate(PHONE_CLASSES)}


@dataclass
class ClipData:
    """One clip held in memory for training."""

    clip_id: str
    audio: np.ndarray
    """(T,) mono 16 kHz audio, float32 or float16."""
    feat: np.ndarray
    """(F,14,2) float32 teacher features."""
    weights: np.ndarray
    """(F,N) float32 teacher weights."""
    bilabial: np.ndarray
    """(F,) bool: frame inside a P/B/M phone."""
    phones: list[Phone]
    voice: str
    speaker: str
    phone_hot: np.ndarray | None = None
    """(F, len(PHONE_CLASSES)) float32 one-hot phone of each frame (:func:`phone_onehot`)."""

    @property
    def n_frames(self) -> int:
        """Teacher frames of the clip."""
        return int(self.feat.shape[0])


@dataclass
class TeacherData:
    """A teacher set's train and validation clips in memory, with its rig description."""

    train: list[ClipData]
    val: list[ClipData]
    shape_names: list[str]
    rig_id: str
    path: str

    def train_seconds(self) -> float:
        """Total training audio, seconds."""
        return sum(c.audio.size for c in self.train) / SAMPLE_RATE

    def feature_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-coordinate mean and std (14,2) of the training features (std floored at 1e-3)."""
        allf = np.concatenate([c.feat.reshape(-1, 28) for c in self.train], axis=0).astype(np.float64)
        mean = allf.mean(axis=0)
        std = np.maximum(allf.std(axis=0), 1e-3)
        return mean.reshape(14, 2).astype(np.float32), std.reshape(14, 2).astype(np.float32)


def bilabial_mask(phones: Sequence[Phone], n_frames: int, fps: float = float(FPS)) -> np.ndarray:
    """(F,) bool, True for frames whose time lies inside a P/B/M segment."""
    t = np.arange(n_frames) / fps
    out = np.zeros(n_frames, bool)
    for label, a, b in phones:
        if label.upper() in BILABIAL:  # the frames that get the closure (sealing) cue
            out |= (t >= a) & (t < b)
    return out


def phone_onehot(phones: Sequence[Phone], n_frames: int, fps: float = float(FPS)) -> np.ndarray:
    """(F, len(PHONE_CLASSES)) float32: row ``i`` one-hot for the phone at ``t = i / fps``
    (stress digits dropped; silence, unknown labels and frames outside every phone: ``sil``)."""
    out = np.zeros((n_frames, len(PHONE_CLASSES)), np.float32)
    out[:, 0] = 1.0
    t = np.arange(n_frames) / fps
    for label, a, b in phones:
        k = _PHONE_INDEX.get(label.upper().rstrip("012"), 0)
        if k:
            m = (t >= a) & (t < b)
            out[m] = 0.0
            out[m, k] = 1.0
    return out


def _clip_data(c: Clip, audio_dtype: str, phone_tracks: bool = False) -> ClipData:
    if c.sample_rate != SAMPLE_RATE or abs(c.fps - FPS) > 1e-9:
        raise DatasetError(f"clip {c.clip_id}: {c.sample_rate} Hz / {c.fps} fps; training needs "
                           f"{SAMPLE_RATE} Hz audio and {FPS} fps targets (rebuild the set)")
    return ClipData(clip_id=c.clip_id, audio=c.audio.astype(audio_dtype), feat=c.feat.astype(np.float32),
                    weights=c.weights.astype(np.float32), bilabial=bilabial_mask(c.phones, c.n_frames, c.fps),
                    phones=list(c.phones), voice=str(c.meta.get("voice", "")),
                    speaker=str(c.meta.get("speaker", "")),
                    phone_hot=phone_onehot(c.phones, c.n_frames, c.fps) if phone_tracks else None)


def load_teacher_data(path: str | os.PathLike, audio_dtype: str = "float32", progress: bool = False,
                      max_clips: int | None = None, phone_tracks: bool = False) -> TeacherData:
    """Load a teacher set into memory, split by its manifest (train / val = held-out voices).

    ``phone_tracks`` also builds each clip's one-hot phone track (:func:`phone_onehot`; ~140 MB
    for 1,600 clips), which crops then carry as :attr:`Batch.phones`: only the phone head needs it.

    Raises :class:`DatasetError` for a missing or invalid set, one with no training
    clips, or one whose rate is not 16 kHz / 100 fps. With no ``val`` clips, validation
    uses the training clips (a warning is the caller's job: see :attr:`TeacherData.val`).
    """
    ts = TeacherSet(path)
    if len(ts) == 0:
        raise DatasetError(f"{path}: teacher set has no finished clips; build it with "
                           "'anytalk-rt teacher build --out DIR'")
    ids = ts.ids()[: max_clips] if max_clips else ts.ids()
    from tqdm import tqdm

    train, val = [], []
    for cid in tqdm(ids, desc="loading teacher set", unit="clip", disable=not progress, leave=False):
        c = _clip_data(ts.clip(cid), audio_dtype, phone_tracks)
        (val if ts.entry(cid).get("split") == "val" else train).append(c)
    if not train:
        raise DatasetError(f"{path}: no clips with split 'train' in manifest.jsonl; "
                           "the set needs training voices")
    return TeacherData(train=train, val=val, shape_names=ts.shape_names, rig_id=ts.rig_id, path=str(path))


@dataclass
class Batch:
    """A training batch (numpy; the trainer converts to torch)."""

    audio: np.ndarray
    """(B, (context + n + lookahead) * HOP) float32 input audio."""
    feat: np.ndarray
    """(B, n, 14, 2) float32 target features."""
    weights: np.ndarray
    """(B, n, N) float32 target weights."""
    bilabial: np.ndarray
    """(B, n) bool: target frame inside a bilabial phone."""
    context: int
    """Output frames before the first target frame."""
    mel_warp: np.ndarray | None = None
    """(B,) vocal-tract-length warp factors for the front end (None = no warping)."""
    phones: np.ndarray | None = None
    """(B, n, len(PHONE_CLASSES)) float32 phone of each target frame (soft at phone edges of
    speed-changed crops; silence where augmentation made the frame neutral), or None when
    the clips carry no phone tracks."""


class CropSampler:
    """Random fixed-length crops from in-memory clips, optionally augmented.

    Crops are drawn uniformly over all frames of all clips (long clips are picked more
    often, in proportion to their length), so an "epoch" of ``epoch_crops(crop_frames)``
    crops visits about as much audio as the set holds.
    """

    def __init__(self, clips: Sequence[ClipData], crop_frames: int, context_frames: int,
                 lookahead_frames: int, augmenter: Augmenter | None = None) -> None:
        if not clips:
            raise DatasetError("no clips to sample crops from")
        self.clips = list(clips)
        self.n = int(crop_frames)
        self.ctx = int(context_frames)
        self.la = int(lookahead_frames)
        self.augmenter = augmenter
        lens = np.array([c.n_frames for c in self.clips], np.float64)
        self._p = lens / lens.sum()

    def epoch_crops(self) -> int:
        """Crops per epoch: total frames / crop length (at least 1)."""
        return max(1, int(round(sum(c.n_frames for c in self.clips) / self.n)))

    def batch(self, size: int, rng: np.random.Generator) -> Batch:
        """``size`` random crops (augmented when an augmenter is set)."""
        total = self.ctx + self.n + self.la
        audio = np.zeros((size, total * HOP), np.float32)
        feat = np.zeros((size, self.n, 14, 2), np.float32)
        n_shapes = self.clips[0].weights.shape[1]
        weights = np.zeros((size, self.n, n_shapes), np.float32)
        bil = np.zeros((size, self.n), bool)
        with_phones = all(c.phone_hot is not None for c in self.clips)
        phones = np.zeros((size, self.n, len(PHONE_CLASSES)), np.float32) if with_phones else None
        idx = rng.choice(len(self.clips), size=size, p=self._p)
        # drawn only when enabled, so recipes without it keep their random stream
        vtlp = self.augmenter is not None and self.augmenter.cfg.p_vtlp > 0
        warp = np.ones(size, np.float64) if vtlp else None
        for b, ci in enumerate(idx):
            c = self.clips[ci]
            # any target start in the clip; crops may run past its end (zero-padded, neutral)
            k = int(rng.integers(0, max(1, c.n_frames - self.n // 2)))
            factor = self.augmenter.speed_factor(rng) if self.augmenter else 1.0
            x, tracks = self._cut(c, k - self.ctx, total, factor)
            f, w, m, *ph = (t[self.ctx:self.ctx + self.n] for t in tracks)
            if self.augmenter is not None:
                x, f, w = self.augmenter(x, f, w, rng, offset=self.ctx)
            if warp is not None:
                warp[b] = self.augmenter.vtlp_factor(rng)
            audio[b], feat[b], weights[b], bil[b] = x, f, w, m > 0.5
            if phones is not None:
                p = ph[0]
                # frames augmentation made neutral (noise bursts, non-speech crops) are silence
                p[~(w.any(axis=1) | f.reshape(len(f), -1).any(axis=1))] = 0.0
                p[:, 0] += np.clip(1.0 - p.sum(axis=1), 0.0, 1.0)  # and so is padding past the clip
                phones[b] = p
        return Batch(audio=audio, feat=feat, weights=weights, bilabial=bil, context=self.ctx, mel_warp=warp,
                     phones=phones)

    @staticmethod
    def _cut(c: ClipData, start: int, n_frames: int, factor: float
             ) -> tuple[np.ndarray, list[np.ndarray]]:
        tracks = [c.feat, c.weights, c.bilabial.astype(np.float32)]
        if c.phone_hot is not None:
            tracks.append(c.phone_hot)
        if factor != 1.0:
            return speed_crop(c.audio, tracks, start, n_frames, factor)
        x = np.zeros(n_frames * HOP, np.float32)
        a, b = max(start * HOP, 0), min((start + n_frames) * HOP, c.audio.size)
        if b > a:
            x[a - start * HOP:b - start * HOP] = c.audio[a:b]
        outs = []
        for t in tracks:
            o = np.zeros((n_frames,) + t.shape[1:], np.float32)
            fa, fb = max(start, 0), min(start + n_frames, t.shape[0])
            if fb > fa:
                o[fa - start:fb - start] = t[fa:fb]
            outs.append(o)
        return x, outs


def fixed_val_batches(clips: Sequence[ClipData], crop_frames: int, context_frames: int,
                      lookahead_frames: int, n_crops: int, batch: int, seed: int) -> list[Batch]:
    """The same un-augmented validation crops every epoch (for comparable val losses)."""
    if not clips:
        return []
    sampler = CropSampler(clips, crop_frames, context_frames, lookahead_frames, augmenter=None)
    rng = np.random.default_rng([seed, 7919])
    out, left = [], n_crops
    while left > 0:
        k = min(batch, left)
        out.append(sampler.batch(k, rng))
        left -= k
    return out
