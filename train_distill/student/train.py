"""Distillation training: teacher set -> student run directory.

``train(config) -> run_dir``. The loss is the paper's L_distill = L_feat + 400 L_recon:
L_feat compares features normalised by the training set's per-coordinate std, L_recon
compares blendshape weights. Both use ``norm`` (``mse`` by default: with L1 the
prototype predicted rare channels such as MouthPress as exactly 0 and stopped just short
of closing the lips). An optional sealing cue (``seal_weight``) penalises an open inner
lip gap, measured with the rig's linear landmark model, on frames inside P/B/M.

Optimiser: AdamW with a one-cycle schedule (cosine warm-up over ``pct_start`` of training
to ``lr_max``, then cosine annealing; Adam's beta1 cycles 0.95 -> 0.85 -> 0.95), the same
shape as ``torch.optim.lr_scheduler.OneCycleLR``. The schedule is driven by training
*progress* = max(step / total_steps, elapsed / max_minutes), so a wall-clock budget
compresses the whole cycle instead of cutting it off. Runs with only ``epochs`` are
exactly reproducible for a seed; a ``max_minutes`` budget depends on machine speed.

Run directory: ``config.json`` (resolved train + student + augmentation config, commit),
``checkpoint.pt`` (:func:`model.save_checkpoint`, rewritten every epoch),
``train_state.pt`` (optimiser, progress, history: for ``resume``), ``history.json``,
``loss.png`` and ``metrics.json`` (validation on the held-out voices).
"""
from __future__ import annotations

import functools
import json
import math
import os
import random
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.atomic import atomic_target, atomic_write_text
from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.train_distill.student.augment import HOP, SR, AugmentConfig, Augmenter
from anytalk_rt.train_distill.teacher.store import DatasetError

CONFIG_FILE = "config.json"
CHECKPOINT = "checkpoint.pt"
STATE_FILE = "train_state.pt"
METRICS_FILE = "metrics.json"
HISTORY_FILE = "history.json"
LOSS_PNG = "loss.png"


class TrainError(AnyTalkError):
    """A training configuration or run directory is unusable."""


@dataclass
class TrainConfig:
    """Everything that defines a training run (saved as ``config.json`` in the run)."""

    data: str = ""
    """Teacher set directory (``anytalk-rt teacher build --out DIR``)."""
    out: str = ""
    """Run directory to create (or to resume)."""
    epochs: int = 360
    """Passes over the training audio (paper: 360). One epoch = total train frames / crop frames crops."""
    max_minutes: float | None = None
    """Wall-clock budget for the training loop; the one-cycle schedule is compressed to fit."""
    batch: int = 128
    """Crops per optimiser step (paper: 128)."""
    lr_max: float = 0.008
    """Peak learning rate of the one-cycle schedule (paper: 0.008)."""
    pct_start: float = 0.3
    """Fraction of training spent warming up to ``lr_max``."""
    div_factor: float = 25.0
    """Initial learning rate = lr_max / div_factor."""
    final_div_factor: float = 1e4
    """Final learning rate = initial / final_div_factor."""
    weight_decay: float = 0.01
    """AdamW decoupled weight decay."""
    grad_clip: float = 5.0
    """Clip the global gradient norm to this (0 = off)."""
    crop_s: float = 2.0
    """Target length of a training crop, seconds (a multiple of 10 ms)."""
    context_s: float = 0.5
    """Audio before each crop fed for history but not scored, seconds."""
    feat_weight: float = 1.0
    """Weight of L_feat."""
    recon_weight: float = 400.0
    """Weight of L_recon (paper: 400)."""
    norm: str = "mse"
    """Distance for both losses: ``mse`` or ``l1``."""
    seal_weight: float = 0.0
    """Weight of the sealing cue on P/B/M frames (0 = off; needs the set's rig)."""
    gap_weight: float = 0.0
    """Weight of an asymmetric inner-lip-gap term on every frame (0 = off; needs the set's
    rig): (gap_student - gap_teacher)^2 in jaw-gap units, times ``gap_asym`` where the
    student's mouth is less open than the teacher's — the solver's w_asym idea, against
    MSE's habit of under-shooting vowel peaks."""
    gap_asym: float = 3.0
    """Factor on the lip-gap term where the student's mouth is less open (paper's w_asym)."""
    open_weight: float = 0.0
    """Weight of an opening cue (0 = off; needs the set's rig): where the teacher's mouth
    is clearly open (inner-lip gap >= ``open_min`` jaw gaps) the student is penalised by
    relu(gap_teacher - gap_student)^2 — under-opening only, and only there, so unlike an
    asymmetric gap term on every frame it cannot pull the lips apart near closures."""
    open_min: float = 0.3
    """Teacher lip gap (jaw-gap units) above which the opening cue applies."""
    jerk_weight: float = 0.0
    """Weight of a jerk penalty on the student alone (0 = off; needs the set's rig): the mean
    absolute third difference per frame of its inner-lip gap (jaw-gap units) plus that of
    its weights. L1, so small frame-to-frame jitter costs as much per unit as a real
    movement and is pushed to zero, while the teacher's few sharp onsets stay affordable
    (the teacher's own jerk is sparse: its L1 is ~2x lower than its L2 would suggest)."""
    jerk_mode: str = "absolute"
    """What the jerk penalty counts: ``absolute`` (all of the student's jerk, as above) or
    ``excess`` (only the student's jerk beyond the teacher's largest within
    ``jerk_window`` frames, per frame: |d3 s| - maxpool(|d3 t|), clipped at 0). The
    teacher's own sharp onsets and closures then cost nothing, so the penalty removes
    jitter without taking the short P/B/M closures with it (the lip-gap jerk check is a
    ratio to the teacher's L1 jerk, which is sparse)."""
    jerk_window: int = 5
    """Frames (odd) over which the teacher's jerk is max-pooled in ``excess`` mode, so a
    student onset a frame or two off the teacher's is not charged."""
    still_weight: float = 0.0
    """Weight of a stillness cue (0 = off): where the teacher's mouth is at rest (the gate's
    target is 0: no talk landmark beyond ``gate_rest_eps``, ``gate_dilate`` frames away
    from any motion), the student's frame-to-frame weight change (L1, summed over
    shapes) is penalised, so it settles when the teacher does instead of drifting
    through the audio tail after the last phone."""
    vowel_open_weight: float = 0.0
    """Weight of a vowel-opening hinge (0 = off; needs the set's rig): at the middle frames
    (+-1) of every open vowel (AA AE AH AO) at least 50 ms long — where the opening check
    looks — the student is charged ``relu(min(vowel_open_target, teacher gap) - gap)``
    (jaw-gap units, L1). The opening cue above only acts where the teacher is past
    ``open_min`` (0.3); most held-out opening misses are 50-80 ms vowels next to a P/B/M
    whose teacher gap is 0.25-0.35 and which the student opens to ~0.2."""
    vowel_open_target: float = 0.32
    """Gap (jaw-gap units) the vowel-opening hinge asks for, capped by the teacher's own gap;
    above the check's 0.25 for a margin."""
    close_weight: float = 0.0
    """Weight of a closure hinge (0 = off; needs the set's rig): at the middle frames (+-1)
    of every P/B/M — where the closure check looks — the student is charged
    ``relu(gap - max(close_target, teacher gap))`` (jaw-gap units, L1). The sealing cue
    (``seal_weight``) is a squared hinge over every bilabial frame, whose gradient fades
    on the near misses (gaps of 0.1-0.2) the check fails."""
    close_target: float = 0.06
    """Gap (jaw-gap units) the closure hinge allows, below the check's 0.10 for a margin."""
    settle_weight: float = 0.0
    """Weight of a settling hinge (0 = off): in the at-rest frames of ``still_weight`` and in
    the frames the silence check scores (silences of at least 200 ms, 50 ms in from speech:
    :func:`silence_check_mask`), the amount by which the student's fastest-moving shape
    exceeds ``settle_speed`` is penalised (L1, per frame). The L1 stillness cue pushes every
    small motion alike, and only where the teacher's landmarks are at rest; the held-out
    silence misses are all one kind — the jaw or mouthPress still moving faster than the
    check's 0.5 units/s 50-100 ms after the last phone, often while the teacher's own lips
    are still settling (so not "at rest") — and this term spends its gradient there.
    Loads the phone tracks."""
    settle_speed: float = 0.3
    """Speed (weight units per second) above which ``settle_weight`` charges a rest frame;
    below the silence check's 0.5 units/s so a model trained to it passes with a margin."""
    vel_weight: float = 0.0
    """Weight of a velocity term: ``norm`` of the frame-to-frame change of the weights
    vs the teacher's (in L_recon units, scaled by recon_weight; 0 = off). Damps jitter."""
    gate_weight: float = 0.0
    """Weight of the speech gate's binary cross-entropy (needs ``model.speech_gate``): the
    gate's target is 1 where the teacher's mouth is away from rest (any talk-landmark
    displacement above ``gate_rest_eps``, widened by ``gate_dilate`` frames), else 0."""
    gate_rest_eps: float = 0.004
    """Largest talk-landmark displacement (mouth widths) still counted as "at rest"."""
    gate_dilate: int = 3
    """Frames the gate's "active" target is widened by on each side (onsets start early)."""
    phone_weight: float = 0.0
    """Weight of an auxiliary phone-classification loss (0 = off): a training-only 1x1 head on
    the body's hidden state predicts each output frame's phone (silence + 39 ARPABET
    classes, :data:`dataset.PHONE_CLASSES`) with cross-entropy. It gives the body a sharp,
    categorical signal of which sound it hears where the blendshape MSE is soft, and it is
    not exported: the ONNX graph and its cost do not change. Measured at 0.3 on four seeds
    (``scripts/train_default.sh``): held-out lip-gap jerk lower on every seed (mean 1.32x ->
    1.23x the teacher's), silence stillness +0.6 points, closure and opening within seed
    noise; 1.0 cost closure."""
    focus_weight: float = 0.0
    """Weight of a focused reconstruction term (0 = off): ``norm`` of the weight error
    (as L_recon, times ``recon_weight``) averaged over the frames of P/B/M segments and of
    open vowels (AA AE AH AO) within ``focus_radius_frames`` of one. These are the fast
    sealed-open-sealed transitions where the student's misses gather (two thirds of its
    failed openings are next to a bilabial); the term spends its accuracy there instead
    of on the whole sequence. Needs the clips' phone tracks (loaded as for
    ``phone_weight``). Measured at 2 (radius 30, STILL 30, JERK 6, weight FIR 0.7/1):
    closure + opening 189 on the held-out voices against round 21's 177-181, but the rest
    pose is no longer neutral (mouthPress ~0.11 on digital silence; see train_default.sh)."""
    focus_radius_frames: int = 8
    """Frames (10 ms) from a P/B/M frame within which an open vowel is in the focus."""
    start_weight: float = 0.0
    """Weight of a stream-start rest term (0 = off): ``start_weight x recon_weight x`` the
    per-frame sum of squared weights a fresh stream (zero state) gives on 1.2 s of digital
    silence and of quiet white noise (-40, -55 and -70 dBFS). The rest pose is all zeros.
    Training crops are scored only after ``context_s`` of audio, so without it no loss
    ever sees the first half second of a stream, where the runtime starts every file and
    session: the focus runs moved the lips there (mouthPress 0.05 at 0.3 s on zeros).
    Measured with BatchNorm in eval mode for this pass (see :func:`stream_start_error`):
    0.5 and 1 remove the start transient (real-voice silence 99.0% / 99.8%) but raise the
    held-out jerk with the weight (1.03x -> 1.08x -> 1.10x); a jerk weight of 9 brings it
    back to 1.02x (train_default.sh, session 15)."""
    focus_rounded: bool = False
    """Also put every frame of a rounded phone (UW UH OW OY W) in the focus term's mask: the
    focus on P/B/M and open vowels alone lowered the held-out rounding (mouth narrowing on
    rounded vowels) from 7.2% to 4.5% (the teacher's: 14.8%). Measured once with it on:
    rounding back to 7.8%, but P/B/M closure collapsed to 19.5%."""
    rest_weight: float = 0.0
    """Weight of a rest-pose anchor (0 = off): ``rest_weight x recon_weight x`` the mean
    square of Feat2BS's weights at the neutral features (``z = 0``, where the speech gate
    puts them in silence). The rig's rest pose is all zeros, so this keeps silence
    neutral when other terms (the focus term above all: a P/B/M closure looks like rest
    in the lip landmarks) pull Feat2BS's output near ``z = 0`` towards a pressed-lips pose."""
    feat2bs_fit_epochs: int = 0
    """Before distillation, fit Feat2BS alone on the teacher's own features of the training
    clips for this many passes (:mod:`feat2bs_fit`; 0 = off, the paper's joint training
    from random weights). Jointly trained, round 20's Feat2BS opened 94.0% of the held-out
    open vowels even given the teacher's features; fitted alone, 99.7%. End to end on round
    20's recipe (session 11, per-engine set): frozen 82.9 / 93.8 / 95.5 / 1.26x (closure /
    opening / silence / jerk), trained on from the fit 88.9 / 89.8 / 97.9 / 1.14x, against
    round 20's 92.1 / 91.4 / 99.4 / 1.23x: the exact decoder opens more and seals less."""
    freeze_feat2bs: bool = False
    """Keep the fitted Feat2BS fixed during distillation (needs ``feat2bs_fit_epochs``):
    Audio2Feat then learns features that the teacher-exact decoder maps to the right weights."""
    ema_decay: float = 0.0
    """Decay of an exponential moving average of the student's parameters (0 = off; e.g.
    0.995). With it on, the checkpoint, the per-epoch validation and the final report are
    the averaged student (what export ships); the raw one keeps training, and both are in
    the resumable state. Step ``t`` (from 0) is averaged in with ``min(ema_decay, t / (t + 1))``:
    the plain mean of all steps so far until the decay's horizon (``1 / (1 - ema_decay)``
    steps) is reached, so a short run is not held back by its first weights (TensorFlow's
    ``(1 + t) / (10 + t)`` stays below 0.995 for 1,800 steps: longer than a 22-epoch run).
    Averaging weights along the trajectory aims at what the mean of several seeds gave
    (lower jitter) in one network. Measured on round 20's recipe (22 epochs, 792 steps):
    0.995 reached the jerk target (1.01x the teacher's) for 3 points of closure and 1.6 of
    opening, as the weight FIR does; 0.998 over-smoothed (closure 71%)."""
    soft_targets: str | None = None
    """A soft-target file (``anytalk-rt soft-targets``: the mean output of trained students on
    this set's training clips); the training targets become ``(1 - soft_mix) * teacher +
    soft_mix * soft``. Validation keeps the teacher's targets. None = the teacher alone."""
    soft_mix: float = 0.5
    """Share of the soft targets in the training targets (0..1; used with ``soft_targets``)."""
    seed: int = 0
    """Seed for torch, numpy and python; batch b of the run uses the stream (seed, b)."""
    threads: int = 1
    """torch intra-op threads."""
    batch_workers: int = 1
    """Child processes that make the next batches (crops, augmentation) while the trainer
    steps; 0 = make them in the training process. The run is bit-identical either way.
    On the 2-core machine, one worker made a one-thread epoch of the 1,600-clip set (36
    steps) 1.2x faster: 49.7 / 45.6 s -> 41.7 / 37.7 s, two interleaved pairs."""
    lookahead_ms: int = 60
    """Student lookahead in ms (multiple of 10): 60 default, 20 low-latency."""
    model: dict = field(default_factory=dict)
    """Overrides of :class:`model.StudentConfig` fields (channels, dilations ...)."""
    augment: dict = field(default_factory=dict)
    """Overrides of :class:`augment.AugmentConfig` (probabilities and ranges)."""
    val_crops: int = 256
    """Fixed un-augmented validation crops scored after every epoch."""
    checkpoint_minutes: float = 5.0
    """Also save the resumable state this often within an epoch."""
    audio_dtype: str = "float32"
    """In-memory audio storage: ``float32`` or ``float16`` (half the memory)."""
    max_clips: int | None = None
    """Use only the first N clips of the set (quick experiments)."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """Build from a dict; unknown keys and bad values are a :class:`TrainError`."""
        cfg = cls(**check_config_keys(cls, d, "training config", TrainError))
        cfg.validate()
        return cfg

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TrainConfig":
        """Read a JSON config file (a run's ``config.json`` or a hand-written one)."""
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise TrainError(f"{p}: config file not found") from None
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise TrainError(f"{p}: config is not valid JSON ({exc})") from None
        if isinstance(d, dict) and "train" in d and isinstance(d["train"], dict):
            d = d["train"]  # a run's resolved config.json
        return cls.from_dict(d)

    def validate(self) -> None:
        """Raise :class:`TrainError` for values that cannot train."""
        def bad(msg: str) -> None:
            raise TrainError(f"training config: {msg}")

        if not isinstance(self.epochs, int) or self.epochs < 1:
            bad(f"epochs must be a positive integer, got {self.epochs!r}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            bad(f"max_minutes must be > 0, got {self.max_minutes}")
        if self.batch < 1:
            bad(f"batch must be >= 1, got {self.batch}")
        if not self.lr_max > 0 or not 0 < self.pct_start < 1:
            bad("need lr_max > 0 and 0 < pct_start < 1")
        if self.norm not in ("mse", "l1"):
            bad(f"norm must be 'mse' or 'l1', got {self.norm!r}")
        if self.crop_s < 0.1 or abs(self.crop_s * 100 - round(self.crop_s * 100)) > 1e-6:
            bad(f"crop_s must be >= 0.1 and a multiple of 0.01 s, got {self.crop_s}")
        if self.context_s < 0:
            bad(f"context_s must be >= 0, got {self.context_s}")
        if self.threads < 1:
            bad(f"threads must be >= 1, got {self.threads}")
        if self.batch_workers < 0:
            bad(f"batch_workers must be >= 0 (0 = make batches in-process), got {self.batch_workers}")
        if self.audio_dtype not in ("float32", "float16"):
            bad(f"audio_dtype must be float32 or float16, got {self.audio_dtype!r}")
        if not isinstance(self.model, dict) or not isinstance(self.augment, dict):
            bad("'model' and 'augment' must be JSON objects of overrides")
        AugmentConfig.from_dict(self.augment)  # raises on unknown keys
        if self.still_weight < 0:
            bad(f"still_weight must be >= 0, got {self.still_weight}")
        if self.vowel_open_weight < 0 or not 0 < self.vowel_open_target < 1:
            bad("vowel_open_weight must be >= 0 and vowel_open_target in (0, 1) "
                f"(got {self.vowel_open_weight}, {self.vowel_open_target})")
        if self.close_weight < 0 or not 0 <= self.close_target < 1:
            bad("close_weight must be >= 0 and close_target in [0, 1) "
                f"(got {self.close_weight}, {self.close_target})")
        if self.settle_weight < 0:
            bad(f"settle_weight must be >= 0, got {self.settle_weight}")
        if not self.settle_speed >= 0:
            bad(f"settle_speed must be >= 0 (units/s), got {self.settle_speed}")
        if self.jerk_weight < 0:
            bad(f"jerk_weight must be >= 0, got {self.jerk_weight}")
        if self.jerk_mode not in ("absolute", "excess"):
            bad(f"jerk_mode must be 'absolute' or 'excess', got {self.jerk_mode!r}")
        if not isinstance(self.jerk_window, int) or self.jerk_window < 1 or self.jerk_window % 2 == 0:
            bad(f"jerk_window must be an odd int >= 1, got {self.jerk_window!r}")
        if self.open_weight < 0 or not 0 < self.open_min < 1:
            bad("open_weight must be >= 0 and open_min in (0, 1)")
        if self.gate_weight < 0 or self.gate_rest_eps < 0 or self.gate_dilate < 0:
            bad("gate_weight, gate_rest_eps and gate_dilate must be >= 0")
        if self.phone_weight < 0:
            bad(f"phone_weight must be >= 0, got {self.phone_weight}")
        if self.focus_weight < 0:
            bad(f"focus_weight must be >= 0, got {self.focus_weight}")
        if self.rest_weight < 0:
            bad(f"rest_weight must be >= 0, got {self.rest_weight}")
        if self.start_weight < 0:
            bad(f"start_weight must be >= 0, got {self.start_weight}")
        if not isinstance(self.focus_radius_frames, int) or not 0 <= self.focus_radius_frames <= 100:
            bad(f"focus_radius_frames must be an int in 0..100, got {self.focus_radius_frames!r}")
        if not isinstance(self.feat2bs_fit_epochs, int) or self.feat2bs_fit_epochs < 0:
            bad(f"feat2bs_fit_epochs must be an int >= 0, got {self.feat2bs_fit_epochs!r}")
        if self.freeze_feat2bs and self.feat2bs_fit_epochs == 0:
            bad("freeze_feat2bs keeps a fitted Feat2BS fixed: set feat2bs_fit_epochs >= 1 too")
        if not 0.0 <= self.ema_decay < 1.0:
            bad(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 <= self.soft_mix <= 1.0:
            bad(f"soft_mix must be in [0, 1], got {self.soft_mix}")
        if self.gate_weight > 0 and not self.model.get("speech_gate", False):
            bad("gate_weight > 0 trains the speech gate: also set model.speech_gate (--speech-gate)")


# ------------------------------------------------------------------------ schedule
def one_cycle(progress: float, cfg: TrainConfig) -> tuple[float, float]:
    """(learning rate, Adam beta1) at training ``progress`` in [0, 1] (OneCycleLR's cosine shape)."""
    p = min(max(progress, 0.0), 1.0)
    lo = cfg.lr_max / cfg.div_factor
    end = lo / cfg.final_div_factor

    def cos(a: float, b: float, t: float) -> float:
        return b + (a - b) * 0.5 * (1.0 + math.cos(math.pi * t))

    if p < cfg.pct_start:
        t = p / cfg.pct_start
        return cos(lo, cfg.lr_max, t), cos(0.95, 0.85, t)
    t = (p - cfg.pct_start) / (1.0 - cfg.pct_start)
    return cos(cfg.lr_max, end, t), cos(0.85, 0.95, t)


# ------------------------------------------------------------------------ losses
def distance(a, b, norm: str):
    """Mean squared (``mse``) or absolute (``l1``) difference of two tensors."""
    d = a - b
    return d.square().mean() if norm == "mse" else d.abs().mean()


class SealCue:
    """Linear inner-lip gap of the rig as a torch function of the set's weights.

    ``gap(w) = g0 + w @ g`` in units of the jaw gap (gap at jawOpen = 1), from the rig's
    linear landmark model. The cue is mean(relu(gap - margin)^2) over P/B/M frames.
    """

    def __init__(self, rig, shape_names: list[str], margin: float = 0.05):
        import torch

        from anytalk_rt.train_distill.teacher.metrics import inner_lip_gap, jaw_gap, rig_landmarks, to_rig_weights

        rl = rig_landmarks(rig)
        n = len(shape_names)
        eye = np.vstack([np.zeros((1, n)), np.eye(n)])
        g = inner_lip_gap(rl, to_rig_weights(eye, shape_names, rl.rig)) / jaw_gap(rl)
        self.g0 = float(g[0])
        self.g = torch.tensor(g[1:] - g[0], dtype=torch.float32)
        self.margin = margin

    def gap(self, weights):
        """Inner-lip gap (jaw-gap units) of weights (..., N) as a torch tensor (...)."""
        return self.g0 + weights @ self.g

    def __call__(self, weights, mask):
        """Cue for weights (B,F,N) and a bool mask (B,F) of bilabial frames."""
        import torch

        if not bool(mask.any()):
            return weights.sum() * 0.0
        gap = self.gap(weights[mask])
        return torch.relu(gap - self.margin).square().mean()


# ------------------------------------------------------------------------ helpers
def _seed_all(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def _atomic_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=False) + "\n")


def _atomic_torch(path: Path, obj: Any) -> None:
    import torch

    with atomic_target(path) as tmp:
        torch.save(obj, tmp)


def load_rig_for(rig_id: str):
    """The rig a set's weights are for: the built-in head for ``facecap``, else None."""
    if rig_id not in ("facecap", "builtin"):
        return None
    try:
        from anytalk_rt.rig_io import load_rig

        return load_rig("builtin")
    except (AnyTalkError, ImportError, OSError):
        return None


def student_config(data, cfg: TrainConfig):
    """Resolve the :class:`model.StudentConfig` for a data set and the training config."""
    from anytalk_rt.errors import ModelError
    from anytalk_rt.train_distill.student.config import StudentConfig

    d = dict(cfg.model)
    for k in ("n_shapes", "shape_names", "rig_id", "feat_std", "mel_mean", "mel_std"):
        if k in d:
            raise TrainError(f"training config: model.{k} comes from the teacher set / training "
                             "data and cannot be overridden")
    d.update(lookahead_ms=int(cfg.lookahead_ms), n_shapes=len(data.shape_names),
             shape_names=list(data.shape_names), rig_id=data.rig_id)
    try:
        return StudentConfig.from_dict(d)
    except ModelError as exc:
        raise TrainError(str(exc)) from None


def mel_stats(model, clips, seconds: float = 600.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-band mean and std of the model's log-mel over up to ``seconds`` of training audio."""
    import torch

    rng = np.random.default_rng([seed, 31337])
    order = rng.permutation(len(clips))
    acc, n_s = [], 0.0
    with torch.no_grad():
        for i in order:
            x = torch.from_numpy(clips[i].audio.astype(np.float32))[None]
            fr = model.frames(x)
            acc.append(model.frontend.log_mel(fr)[0].numpy().astype(np.float64))
            n_s += x.shape[1] / SR
            if n_s >= seconds:
                break
    allm = np.concatenate(acc, axis=0)
    return allm.mean(axis=0), np.maximum(allm.std(axis=0), 1e-3)


# ------------------------------------------------------------------------ run dir
def _resolved(cfg: TrainConfig, scfg, aug: AugmentConfig, commit: str) -> dict:
    return {"format": "anytalk-train-run", "version": 1, "commit": commit,
            "train": cfg.to_dict(), "student": scfg.to_dict(), "augment": aug.to_dict()}


_RUNTIME_KEYS = ("progress", "threads", "out", "batch_workers")  # may differ when resuming


def _check_resume(run_dir: Path, cfg: TrainConfig) -> None:
    saved = TrainConfig.load(run_dir / CONFIG_FILE)
    a, b = saved.to_dict(), cfg.to_dict()
    diff = [k for k in a if k not in _RUNTIME_KEYS and a[k] != b[k]]
    if diff:
        k = diff[0]
        raise TrainError(f"{run_dir}: cannot resume with {k}={b[k]!r}, the run was started with "
                         f"{a[k]!r} (drop the option or use a new --out)")


# ------------------------------------------------------------------------ validation
def predict_clip(model, audio: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Run the student over a whole clip -> (feat (F,14,2), weights (F,N)) numpy."""
    import torch

    with torch.no_grad():
        f, w = model(torch.from_numpy(audio.astype(np.float32))[None], n_frames)
    return f[0].numpy(), w[0].numpy()


def evaluate(model, clips, shape_names: list[str], rig, progress: bool = False) -> dict[str, Any]:
    """Validation report of a student over whole clips (held-out voices).

    ``feat_error``: mean Euclidean talk-landmark error in neutral mouth widths;
    ``feat_rmse``: RMS per coordinate; ``weight_mae``: mean absolute weight error;
    ``phonetic`` / ``teacher_phonetic``: :func:`metrics.phonetic_report` of the student
    and of the teacher on the same clips (jerk relative to the teacher included).
    """
    from tqdm import tqdm

    from anytalk_rt.train_distill.teacher import metrics as M

    model.eval()
    fe, fs, wm, n = 0.0, 0.0, 0.0, 0
    reps, trep = [], []
    for c in tqdm(clips, desc="validating", unit="clip", disable=not progress, leave=False):
        pf, pw = predict_clip(model, c.audio, c.n_frames)
        d = pf - c.feat
        fe += float(np.sqrt((d ** 2).sum(-1)).sum())
        fs += float((d ** 2).sum())
        wm += float(np.abs(pw - c.weights).sum())
        n += c.n_frames
        if rig is not None:
            reps.append(M.phonetic_report(pw, shape_names, c.phones, 100.0, rig, reference=c.weights))
            trep.append(M.phonetic_report(c.weights, shape_names, c.phones, 100.0, rig))
    out: dict[str, Any] = {"n_clips": len(clips), "n_frames": n,
                           "voices": sorted({c.voice for c in clips}),
                           "feat_error": fe / max(n * 14, 1), "feat_rmse": math.sqrt(fs / max(n * 28, 1)),
                           "weight_mae": wm / max(n * len(shape_names), 1)}
    if rig is not None and clips:
        out["phonetic"] = M.merge_reports(reps)
        out["teacher_phonetic"] = M.merge_reports(trep)
        out["summary"] = M.summary_lines(out["phonetic"])
    else:
        out["phonetic"] = None
        out["phonetic_note"] = "no rig for this set's rig_id: phonetic checks skipped"
    return out


def headline(metrics: dict) -> dict[str, Any]:
    """The figures the acceptance criteria name, from an :func:`evaluate` report."""
    p = metrics.get("phonetic") or {}

    def frac(k):
        return (p.get(k) or {}).get("fraction")

    return {"feat_error": metrics.get("feat_error"), "weight_mae": metrics.get("weight_mae"),
            "closure": frac("closure"), "opening": frac("opening"), "silence_still": frac("silence"),
            "jerk_vs_teacher": (p.get("jerk") or {}).get("relative_to_reference")}


def plot_history(history: list[dict], path: Path) -> None:
    """Train/val loss curves (total, L_feat, L_recon) as a PNG (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, title in zip(axes, ("loss", "feat", "recon"), ("L_distill", "L_feat", "L_recon")):
        ax.plot(ep, [h["train"][key] for h in history], label="train")
        if history and history[0].get("val"):
            ax.plot(ep, [h["val"][key] for h in history], label="val")
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=90)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)


# ------------------------------------------------------------------------ training
def gate_target(feat: np.ndarray, rest_eps: float, dilate: int) -> np.ndarray:
    """(B,F,14,2) teacher features -> (B,F) float 0/1: 1 where the mouth is away from rest.

    A frame is active when any talk landmark is displaced by more than ``rest_eps`` mouth
    widths; activity is widened by ``dilate`` frames on both sides so the gate opens a
    little before the first visible motion and closes a little after the last.
    """
    active = np.abs(feat).reshape(feat.shape[0], feat.shape[1], -1).max(axis=2) > rest_eps
    if dilate > 0:
        grown = active.copy()
        for k in range(1, dilate + 1):
            grown[:, k:] |= active[:, :-k]
            grown[:, :-k] |= active[:, k:]
        active = grown
    return active.astype(np.float32)


def focus_mask(phones: np.ndarray, radius: int, rounded: bool = False) -> np.ndarray:
    """(B, F, P) phone tracks -> (B, F) float 0/1: frames of P/B/M, and of open vowels
    (AA AE AH AO) within ``radius`` frames of a P/B/M frame (see ``TrainConfig.focus_weight``);
    with ``rounded`` also every frame of a rounded phone (UW UH OW OY W)."""
    from anytalk_rt.train_distill.student.dataset import PHONE_CLASSES
    from anytalk_rt.train_distill.teacher.speech.phones import BILABIAL, SCORED_OPEN_VOWELS, SCORED_ROUNDED

    idx = {p: i for i, p in enumerate(PHONE_CLASSES)}

    def any_of(names) -> np.ndarray:
        return phones[..., sorted(idx[p] for p in names)].sum(-1) > 0.5

    bil = any_of(BILABIAL)
    near = bil.copy()
    for k in range(1, radius + 1):
        near[:, k:] |= bil[:, :-k]
        near[:, :-k] |= bil[:, k:]
    mask = bil | (any_of(SCORED_OPEN_VOWELS) & near)
    if rounded:
        mask |= any_of(SCORED_ROUNDED)
    return mask.astype(np.float32)


def silence_check_mask(phones: np.ndarray, min_frames: int = 20, margin: int = 5) -> np.ndarray:
    """(B, F, P) phone tracks -> (B, F) float 0/1: the frames the silence check scores —
    runs of silence (or no phone) at least ``min_frames`` long, less ``margin`` frames at
    each end. Unlike the check, the margin is kept at the crop's edges too, since speech may
    lie just beyond them."""
    sil = (phones.max(-1) <= 0.5) | (phones.argmax(-1) == 0)  # class 0 is "sil"
    mask = np.zeros(sil.shape, np.float32)
    for b in range(sil.shape[0]):
        for a, e in _runs(sil[b]):
            if sil[b, a] and e - a >= min_frames:
                mask[b, a + margin:max(a + margin, e - margin)] = 1.0
    return mask


def vowel_middle_mask(phones: np.ndarray, min_frames: int = 5, half: int = 1) -> np.ndarray:
    """(B, F, P) phone tracks -> (B, F) float 0/1: the middle frame +-``half`` of every run of
    one open vowel (AA AE AH AO) at least ``min_frames`` long (runs cut by the crop's edges
    included: their middle is a guess, but the vowel is open there too)."""
    from anytalk_rt.train_distill.student.dataset import PHONE_CLASSES
    from anytalk_rt.train_distill.teacher.speech.phones import SCORED_OPEN_VOWELS

    open_ids = np.array([i for i, p in enumerate(PHONE_CLASSES) if p in SCORED_OPEN_VOWELS])
    cls = np.where(phones.max(-1) > 0.5, phones.argmax(-1), -1)
    return run_middles(cls, np.isin(cls, open_ids), min_frames, half)


def run_middles(labels: np.ndarray, keep: np.ndarray, min_frames: int = 1, half: int = 1) -> np.ndarray:
    """(B, F) frame labels and a (B, F) bool of frames to consider -> (B, F) float 0/1: the
    middle frame +-``half`` (within the run) of every run of one label inside ``keep`` at least
    ``min_frames`` long."""
    mask = np.zeros(labels.shape, np.float32)
    for b in range(labels.shape[0]):
        for a, e in _runs(np.where(keep[b], labels[b], -1)):
            if e - a >= min_frames and keep[b, a]:
                m = (a + e - 1) // 2
                mask[b, max(a, m - half):min(e, m + half + 1)] = 1.0  # never past the run
    return mask


def _runs(row: np.ndarray) -> list[tuple[int, int]]:
    """``(start, end)`` (end exclusive) of every run of equal values in a 1-D array."""
    if len(row) == 0:
        return []
    edges = (np.flatnonzero(np.diff(row)) + 1).tolist()
    return list(zip([0] + edges, edges + [len(row)]))


def rest_pose_error(model):
    """Mean square of Feat2BS's weights at the neutral features ``z = 0`` (rest is all zeros)."""
    import torch

    z = torch.zeros(1, model.feat_head.out_channels, 1, device=model.feat_std.device)
    h = torch.zeros(1, model.cfg.channels, 1, device=z.device) if model.cfg.feat2bs_skip else None
    return model.decode(z, h)[1].square().mean()


@functools.lru_cache(maxsize=1)
def silence_inputs(seconds: float = 1.2, seed: int = 0) -> np.ndarray:
    """(4, samples) float32 at 16 kHz: digital silence and white noise at -40, -55 and -70 dBFS
    (made once: read-only)."""
    n = int(round(seconds * SR))
    noise = np.random.default_rng(seed).standard_normal((3, n))
    levels = 10.0 ** (np.array([-40.0, -55.0, -70.0]) / 20.0)
    out = np.concatenate([np.zeros((1, n)), noise * levels[:, None]]).astype(np.float32)
    out.flags.writeable = False
    return out


def stream_start_error(model):
    """Sum over shapes of the squared weights a fresh stream gives on :func:`silence_inputs`,
    averaged over frames (rest is all zeros; summed, not averaged, over the N shapes, since
    a twitch of one or two mouth shapes is what must not be diluted)."""
    import torch

    # BatchNorm in eval mode for this pass: batch statistics of four silent clips would
    # both normalise them unlike any real batch and leak into the running statistics the
    # exported graph uses (the START runs in train_default.sh were trained so: opening 71-75%).
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.training]
    for m in norms:
        m.eval()
    try:
        weights = model(torch.from_numpy(silence_inputs().copy()).to(model.feat_std.device))[1]
    finally:
        for m in norms:
            m.train()
    return weights.square().sum(-1).mean()


def excess_jerk(student, teacher, window: int):
    """Mean over frames of relu(|d3 student| - max over ``window`` frames of |d3 teacher|).

    ``student``/``teacher``: (B, F) or (B, F, N) torch tensors (time on dim 1).
    """
    import torch

    js = student.diff(n=3, dim=1).abs()
    jt = teacher.diff(n=3, dim=1).abs()
    if window > 1:
        flat = jt.unsqueeze(-1) if jt.dim() == 2 else jt
        pooled = torch.nn.functional.max_pool1d(flat.transpose(1, 2), window, stride=1, padding=window // 2)
        jt = pooled.transpose(1, 2).reshape(jt.shape)
    return torch.relu(js - jt).mean()


def _losses(model, batch, cfg: TrainConfig, seal: SealCue | None, phone_head=None):
    import torch

    x = torch.from_numpy(batch.audio)
    ctx, n = batch.context, batch.feat.shape[1]
    fbs = model.frontend.warped_filterbanks(batch.mel_warp) if batch.mel_warp is not None else None
    use_phones = phone_head is not None and cfg.phone_weight > 0 and batch.phones is not None
    out = model(x, ctx + n, return_gate=True, filterbanks=fbs, return_hidden=use_phones)
    pf, pw, gl = out[:3]
    pf, pw = pf[:, ctx:], pw[:, ctx:]
    tf = torch.from_numpy(batch.feat)
    tw = torch.from_numpy(batch.weights)
    lf = distance(model.normalise_feat(pf), model.normalise_feat(tf), cfg.norm)
    lr = distance(pw, tw, cfg.norm)
    total = cfg.feat_weight * lf + cfg.recon_weight * lr
    if cfg.vel_weight > 0:
        lv = distance(pw[:, 1:] - pw[:, :-1], tw[:, 1:] - tw[:, :-1], cfg.norm)
        total = total + cfg.vel_weight * cfg.recon_weight * lv
    if seal is not None and cfg.gap_weight > 0:
        d = seal.gap(pw) - seal.gap(tw)
        asym = 1.0 + (cfg.gap_asym - 1.0) * (d < 0).to(d.dtype)
        total = total + cfg.gap_weight * (asym * d.square()).mean()
    if seal is not None and cfg.open_weight > 0:
        gt, gs = seal.gap(tw), seal.gap(pw)
        m = (gt >= cfg.open_min).to(gt.dtype)
        lo = (torch.relu(gt - gs).square() * m).sum() / m.sum().clamp_min(1.0)
        total = total + cfg.open_weight * lo
    if seal is not None and cfg.jerk_weight > 0:
        if cfg.jerk_mode == "excess":
            j_gap = excess_jerk(seal.gap(pw), seal.gap(tw), cfg.jerk_window)
            j_w = excess_jerk(pw, tw, cfg.jerk_window)
        else:
            j_gap = (seal.gap(pw).diff(n=3, dim=1)).abs().mean()
            j_w = pw.diff(n=3, dim=1).abs().mean()
        total = total + cfg.jerk_weight * (j_gap + j_w)
    if seal is not None and cfg.vowel_open_weight > 0 and batch.phones is not None:
        m = torch.from_numpy(vowel_middle_mask(batch.phones))
        want = torch.clamp(seal.gap(tw), max=cfg.vowel_open_target)
        short = torch.relu(want - seal.gap(pw))
        total = total + cfg.vowel_open_weight * (short * m).sum() / m.sum().clamp_min(1.0)
    if seal is not None and cfg.close_weight > 0:
        bil = batch.bilabial
        m = torch.from_numpy(run_middles(bil.astype(np.int8), bil))
        allow = torch.clamp(seal.gap(tw), min=cfg.close_target)
        wide = torch.relu(seal.gap(pw) - allow)
        total = total + cfg.close_weight * (wide * m).sum() / m.sum().clamp_min(1.0)
    target = None
    if cfg.still_weight > 0 or cfg.settle_weight > 0:
        target = torch.from_numpy(gate_target(batch.feat, cfg.gate_rest_eps, cfg.gate_dilate))
        rest = 1.0 - target[:, 1:]
        step = (pw[:, 1:] - pw[:, :-1]).abs()
        if cfg.still_weight > 0:
            total = total + cfg.still_weight * (step.sum(-1) * rest).sum() / rest.sum().clamp_min(1.0)
        if cfg.settle_weight > 0:
            where = rest
            if batch.phones is not None:
                where = torch.maximum(rest, torch.from_numpy(silence_check_mask(batch.phones))[:, 1:])
            # Per-frame threshold: settle_speed units/s at the model's output rate.
            limit = cfg.settle_speed * model.cfg.hop / SR
            over = torch.relu(step.amax(-1) - limit)
            total = total + cfg.settle_weight * (over * where).sum() / where.sum().clamp_min(1.0)
    if gl is not None and cfg.gate_weight > 0:
        if target is None:
            target = torch.from_numpy(gate_target(batch.feat, cfg.gate_rest_eps, cfg.gate_dilate))
        lg = torch.nn.functional.binary_cross_entropy_with_logits(gl[:, ctx:], target)
        total = total + cfg.gate_weight * lg
    ls = None
    if seal is not None and cfg.seal_weight > 0:
        ls = seal(pw, torch.from_numpy(batch.bilabial))
        total = total + cfg.seal_weight * ls
    if cfg.focus_weight > 0 and batch.phones is not None:
        m = torch.from_numpy(focus_mask(batch.phones, cfg.focus_radius_frames, cfg.focus_rounded))
        err = (pw - tw).abs() if cfg.norm == "l1" else (pw - tw).square()
        lfoc = (err.mean(-1) * m).sum() / m.sum().clamp_min(1.0)
        total = total + cfg.focus_weight * cfg.recon_weight * lfoc
    if cfg.rest_weight > 0:
        total = total + cfg.rest_weight * cfg.recon_weight * rest_pose_error(model)
    if cfg.start_weight > 0:
        total = total + cfg.start_weight * cfg.recon_weight * stream_start_error(model)
    if use_phones:
        logp = torch.log_softmax(phone_head(out[3][:, :, ctx:]), dim=1)  # (B, P, n)
        target = torch.from_numpy(batch.phones).transpose(1, 2)
        total = total + cfg.phone_weight * -(target * logp).sum(1).mean()
    return total, lf, lr, ls


def train(config: TrainConfig, resume: bool = False,
          on_epoch: Callable[[dict], None] | None = None) -> Path:
    """Train a student on ``config.data`` into ``config.out``; returns the run directory.

    With ``resume`` an interrupted run continues from its ``train_state.pt`` (same
    config required) and, for epoch-only runs, ends bit-identical to an uninterrupted
    one; a finished run is re-validated only. ``on_epoch(entry)`` is called with each
    history entry after the epoch's checkpoint is saved (it may raise to stop).
    Raises :class:`TrainError` or :class:`store.DatasetError` with a one-line message
    on bad input.
    """
    from anytalk_rt.errors import require

    torch = require("torch", "train")
    from tqdm import tqdm

    from anytalk_rt.train_distill.student.dataset import CropSampler, fixed_val_batches, load_teacher_data
    from anytalk_rt.train_distill.student.checkpoint import git_commit, save_checkpoint
    from anytalk_rt.train_distill.student.model import Student
    from anytalk_rt.train_distill.student.prefetch import BatchPrefetcher, BatchWorkerError, prefetch_supported

    config.validate()
    if not config.data:
        raise TrainError("no teacher set given (--data DIR)")
    if not config.out:
        raise TrainError("no run directory given (--out RUN)")
    run_dir = Path(config.out)
    state_path = run_dir / STATE_FILE
    if resume:
        if not state_path.is_file():
            raise TrainError(f"{run_dir}: nothing to resume (no {STATE_FILE}); start without --resume")
        _check_resume(run_dir, config)
    elif run_dir.exists() and any(run_dir.iterdir()):
        raise TrainError(f"{run_dir}: run directory exists and is not empty; use --resume to continue "
                         "it or choose a new --out")

    torch.set_num_threads(int(config.threads))
    _seed_all(config.seed)
    aug_cfg = AugmentConfig.from_dict(config.augment)
    data = load_teacher_data(config.data, audio_dtype=config.audio_dtype, progress=config.progress,
                             max_clips=config.max_clips, phone_tracks=(config.phone_weight > 0 or config.focus_weight > 0
                                           or config.vowel_open_weight > 0 or config.settle_weight > 0))
    if not data.val:
        print(f"warning: {config.data} has no 'val' clips; validating on training voices", file=sys.stderr)
    if config.soft_targets:
        from anytalk_rt.train_distill.student.soft_targets import SoftTargetError, apply_soft_targets

        try:
            apply_soft_targets(data.train, config.soft_targets, config.soft_mix, data.shape_names,
                               rest_eps=config.gate_rest_eps)
        except SoftTargetError as exc:
            raise TrainError(str(exc)) from None
    val_clips = data.val or data.train
    scfg = student_config(data, config)
    model = Student(scfg)
    rig = load_rig_for(data.rig_id)
    needs_rig = (config.seal_weight > 0 or config.gap_weight > 0 or config.open_weight > 0
                 or config.vowel_open_weight > 0 or config.close_weight > 0
                 or config.jerk_weight > 0)
    seal = SealCue(rig, data.shape_names) if (needs_rig and rig is not None) else None
    if needs_rig and rig is None:
        raise TrainError(f"seal_weight/gap_weight/open_weight/jerk_weight > 0 need the rig of the set (rig_id {data.rig_id!r}); "
                         "only the built-in 'facecap' rig is known to training")

    crop = int(round(config.crop_s * 100))
    ctx = int(round(config.context_s * 100))
    la = scfg.lookahead_frames
    pool = [c.audio for c in data.train]
    sampler = CropSampler(data.train, crop, ctx, la, Augmenter(aug_cfg, pool))
    val_batches = fixed_val_batches(val_clips, crop, ctx, la, config.val_crops, config.batch, config.seed)
    steps_per_epoch = max(1, math.ceil(sampler.epoch_crops() / config.batch))
    total_steps = steps_per_epoch * config.epochs
    # The phone head is training-only: optimised with the student, kept in the resumable
    # state, never in the checkpoint or the export.
    phone_head = None
    if config.phone_weight > 0:
        from anytalk_rt.train_distill.student.dataset import PHONE_CLASSES

        phone_head = torch.nn.Conv1d(scfg.channels, len(PHONE_CLASSES), 1)
    if config.freeze_feat2bs:  # fitted below, then fixed: not optimised, not weight-decayed
        for p in model.feat2bs.parameters():
            p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    params += list(phone_head.parameters()) if phone_head is not None else []
    opt = torch.optim.AdamW(params, lr=config.lr_max / config.div_factor,
                            weight_decay=config.weight_decay, betas=(0.95, 0.999))
    commit = git_commit()

    ema = None  # the parameter average (ema_decay > 0), made once the normalisation is set
    state: dict[str, Any] = {"step": 0, "elapsed_s": 0.0, "history": [], "done": False,
                             "acc": [0.0, 0.0, 0.0, 0], "samples_per_s": None}
    if resume:
        try:
            saved = torch.load(state_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for corrupt files
            raise TrainError(f"{state_path}: unreadable training state ({type(exc).__name__}); "
                             "start a new run") from None
        model.set_normalisation(mel_mean=saved["mel_mean"], mel_std=saved["mel_std"], feat_std=saved["feat_std"])
        model.load_state_dict(saved["model"])
        if phone_head is not None:
            phone_head.load_state_dict(saved["phone_head"])
        if config.ema_decay > 0:
            if "ema" not in saved:
                raise TrainError(f"{state_path}: this run was trained without ema_decay; resume it "
                                 "with the same settings or start a new run")
            ema = _ema_copy(model)
            ema.load_state_dict(saved["ema"])
        opt.load_state_dict(saved["optimizer"])
        state = saved["state"]
        norm_stats = {k: saved[k] for k in ("mel_mean", "mel_std", "feat_std")}
    else:
        _, fstd = data.feature_stats()
        mm, ms = mel_stats(model, data.train, seed=config.seed)
        model.set_normalisation(mel_mean=mm, mel_std=ms, feat_std=fstd.ravel())
        if config.feat2bs_fit_epochs:
            from anytalk_rt.train_distill.student.feat2bs_fit import fit_feat2bs

            try:
                fit_feat2bs(model, data.train, config.feat2bs_fit_epochs, seed=config.seed,
                            log=None if not config.progress else (lambda m: print(m, file=sys.stderr)))
            except ValueError as exc:
                raise TrainError(str(exc)) from None
        run_dir.mkdir(parents=True, exist_ok=True)  # after the checks above: no empty run left
        norm_stats = {"mel_mean": list(model.cfg.mel_mean), "mel_std": list(model.cfg.mel_std),
                      "feat_std": list(model.cfg.feat_std)}
        _atomic_json(run_dir / CONFIG_FILE, _resolved(config, model.cfg, aug_cfg, commit))
        if config.ema_decay > 0:
            ema = _ema_copy(model)
    shipped = ema if ema is not None else model  # what the checkpoint, validation and report use

    def save_state() -> None:
        extra_heads = {"phone_head": phone_head.state_dict()} if phone_head is not None else {}
        if ema is not None:
            extra_heads["ema"] = ema.state_dict()
        _atomic_torch(state_path, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                   "state": state, **norm_stats, **extra_heads})

    def extra() -> dict:
        return {"train_config": config.to_dict(), "epoch": state["step"] // steps_per_epoch,
                "step": state["step"], "history": state["history"], "commit": commit}

    def make_batch(step: int):
        """Batch ``step`` of the run: a function of the seed and the step alone."""
        return sampler.batch(config.batch, np.random.default_rng([config.seed, step]))

    prefetch = None  # batches made ahead in child processes (the run is the same without)
    if config.batch_workers > 0 and not state["done"] and prefetch_supported():
        prefetch = BatchPrefetcher(make_batch, state["step"], workers=config.batch_workers)
    budget_s = config.max_minutes * 60.0 if config.max_minutes else None
    bar = tqdm(total=total_steps, initial=state["step"], desc=f"train {run_dir.name}", unit="step",
               disable=not config.progress, dynamic_ncols=True)
    last_save = time.monotonic()
    t_step = time.monotonic()
    try:
        while not state["done"]:
            progress = state["step"] / total_steps
            if budget_s:
                progress = max(progress, state["elapsed_s"] / budget_s)
            if progress >= 1.0:
                state["done"] = True
                break
            lr, beta1 = one_cycle(progress, config)
            for g in opt.param_groups:
                g["lr"] = lr
                g["betas"] = (beta1, g["betas"][1])
            torch.manual_seed(config.seed * 1_000_003 + state["step"])
            if prefetch is None:
                batch = make_batch(state["step"])
            else:
                try:
                    batch = prefetch.get(state["step"])
                except BatchWorkerError as exc:
                    raise TrainError(f"{run_dir}: {exc}; the run is saved: continue it with --resume "
                                     "(--batch-workers 0 makes the batches in this process)") from None
            model.train()
            total, lf, lrc, _ = _losses(model, batch, config, seal, phone_head)
            opt.zero_grad(set_to_none=True)
            total.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            opt.step()
            if ema is not None:
                _ema_update(ema, model, ema_decay_at(state["step"], config.ema_decay))
            total, lf, lrc = float(total.detach()), float(lf.detach()), float(lrc.detach())
            if not all(math.isfinite(v) for v in (total, lf, lrc)):
                raise TrainError(f"{run_dir}: loss became NaN/inf at step {state['step']}; lower lr_max "
                                 "(training config) and start a new run")
            now = time.monotonic()
            state["elapsed_s"] += now - t_step
            t_step = now
            a = state["acc"]
            a[0] += total
            a[1] += lf
            a[2] += lrc
            a[3] += 1
            state["step"] += 1
            bar.update(1)
            bar.set_postfix(loss=f"{total:.4f}", lr=f"{lr:.2e}")
            end_of_epoch = state["step"] % steps_per_epoch == 0
            out_of_time = bool(budget_s) and state["elapsed_s"] >= budget_s
            if end_of_epoch or out_of_time or state["step"] >= total_steps:
                ep = {"epoch": math.ceil(state["step"] / steps_per_epoch), "step": state["step"],
                      "elapsed_s": round(state["elapsed_s"], 2), "lr": lr,
                      "train": {"loss": a[0] / a[3], "feat": a[1] / a[3], "recon": a[2] / a[3]}}
                ep["val"] = _val_losses(shipped, val_batches, config, seal, phone_head)
                state["history"].append(ep)
                state["acc"] = [0.0, 0.0, 0.0, 0]
                state["samples_per_s"] = state["step"] * config.batch / max(state["elapsed_s"], 1e-9)
                save_checkpoint(run_dir / CHECKPOINT, shipped, extra())
                save_state()
                _atomic_json(run_dir / HISTORY_FILE, state["history"])
                _log_epoch(ep, steps_per_epoch, total_steps, config.progress)
                if on_epoch is not None:
                    on_epoch(ep)
                last_save = time.monotonic()
                t_step = time.monotonic()  # validation and saving are not training time
            elif (time.monotonic() - last_save) / 60.0 >= config.checkpoint_minutes:
                save_state()
                last_save = time.monotonic()
                t_step = time.monotonic()
    finally:
        if prefetch is not None:
            prefetch.close()
    bar.close()
    save_checkpoint(run_dir / CHECKPOINT, shipped, extra())
    save_state()
    if state["history"]:
        plot_history(state["history"], run_dir / LOSS_PNG)
        _atomic_json(run_dir / HISTORY_FILE, state["history"])
    report = evaluate(shipped, val_clips, data.shape_names, rig, progress=config.progress)
    report["split"] = "val" if data.val else "train (set has no val clips)"
    report["headline"] = headline(report)
    report["training"] = {"steps": state["step"], "epochs": state["step"] / steps_per_epoch,
                          "steps_per_epoch": steps_per_epoch, "elapsed_s": round(state["elapsed_s"], 1),
                          "samples_per_s": state["samples_per_s"], "batch": config.batch,
                          "crop_s": config.crop_s, "threads": config.threads,
                          "train_clips": len(data.train), "train_hours": data.train_seconds() / 3600,
                          "n_parameters": model.n_parameters(), "commit": commit}
    _atomic_json(run_dir / METRICS_FILE, report)
    return run_dir


def ema_decay_at(step: int, decay: float) -> float:
    """Decay for averaging in step ``step`` (from 0): the exact mean of every step so far,
    until that would look back further than the decay's horizon; then ``decay``."""
    return min(float(decay), step / (step + 1.0))


def _ema_copy(model):
    """A frozen copy of ``model`` to hold the parameter average (buffers copied as they are)."""
    import copy

    ema = copy.deepcopy(model)
    ema.eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    return ema


def _ema_update(ema, model, decay: float) -> None:
    """``ema <- decay * ema + (1 - decay) * model``, parameter by parameter, and the same for
    the BatchNorm running statistics, which must follow the averaged weights (left at their
    initial values they wreck the averaged model). Batch counters are copied; the other
    buffers (front-end bases, FIR taps, normalisation) never change and are left alone."""
    import torch

    with torch.no_grad():
        for pe, p in zip(ema.parameters(), model.parameters()):
            pe.mul_(decay).add_(p.detach(), alpha=1.0 - decay)
        for (name, be), b in zip(ema.named_buffers(), model.buffers()):
            if name.endswith(("running_mean", "running_var")):
                be.mul_(decay).add_(b, alpha=1.0 - decay)
            elif name.endswith("num_batches_tracked"):
                be.copy_(b)


def _log_epoch(ep: dict, steps_per_epoch: int, total_steps: int, progress: bool) -> None:
    """One line per epoch (through tqdm when a bar is shown), for logs of long runs."""
    from tqdm import tqdm

    tr, va = ep["train"], ep.get("val")
    line = (f"epoch {ep['epoch']}/{math.ceil(total_steps / steps_per_epoch)} step {ep['step']} "
            f"{ep['elapsed_s']:.0f}s lr {ep['lr']:.2e} train {tr['loss']:.4f} "
            f"(feat {tr['feat']:.4f} recon {tr['recon']:.5f})")
    if va:
        line += f" val {va['loss']:.4f} (feat {va['feat']:.4f} recon {va['recon']:.5f})"
    if progress:
        tqdm.write(line, file=sys.stderr)
    elif os.environ.get("ANYTALK_QUIET") != "1":
        print(line, file=sys.stderr, flush=True)


def _val_losses(model, batches, cfg: TrainConfig, seal, phone_head=None) -> dict[str, float] | None:
    import torch

    if not batches:
        return None
    model.eval()
    tot = [0.0, 0.0, 0.0]
    n = 0
    with torch.no_grad():
        for b in batches:
            t, lf, lr, _ = _losses(model, b, cfg, seal, phone_head)
            k = b.audio.shape[0]
            tot[0] += float(t) * k
            tot[1] += float(lf) * k
            tot[2] += float(lr) * k
            n += k
    model.train()
    return {"loss": tot[0] / n, "feat": tot[1] / n, "recon": tot[2] / n}


__all__ = ["TrainConfig", "TrainError", "train", "evaluate", "one_cycle", "SealCue", "headline",
           "DatasetError", "HOP"]
