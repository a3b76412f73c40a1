"""The training run's options: :class:`TrainConfig`, one field (with its docstring) per knob.

Each field is declared here only: the CLI's ``--set key=value`` and the recipe files
(:mod:`recipe`) are checked against these dataclass fields. The measurements behind the
shipped values are in ``docs/TUNING.md``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

from anytalk_rt.config import check_config_keys, config_to_dict, read_json_file
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.timebase import FPS, FRAME_S
from anytalk_rt.train_distill.student.augment import AugmentConfig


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
    (jaw-gap units, L1). The opening cue only acts where the teacher is past ``open_min``;
    most held-out opening misses are 50-80 ms vowels next to a P/B/M whose teacher gap is
    0.25-0.35."""
    vowel_open_target: float = 0.32
    """Gap (jaw-gap units) the vowel-opening hinge asks for, capped by the teacher's own gap;
    above the check's 0.25 for a margin."""
    close_weight: float = 0.0
    """Weight of a closure hinge (0 = off; needs the set's rig): at the middle frames (+-1)
    of every P/B/M — where the closure check looks — the student is charged
    ``relu(gap - max(close_target, teacher gap))`` (jaw-gap units, L1). The sealing cue is
    a squared hinge over every bilabial frame, whose gradient fades on the near misses
    (gaps of 0.1-0.2) the check fails."""
    close_target: float = 0.06
    """Gap (jaw-gap units) the closure hinge allows, below the check's 0.10 for a margin."""
    settle_weight: float = 0.0
    """Weight of a settling hinge (0 = off): in the at-rest frames of ``still_weight`` and in
    the frames the silence check scores (:func:`loss_masks.silence_check_mask`), the amount
    by which the student's fastest-moving shape exceeds ``settle_speed`` is penalised (L1,
    per frame). The held-out silence misses are the jaw or mouthPress still moving 50-100 ms
    after the last phone, often while the teacher's own lips are still settling (so not
    "at rest"); this term spends its gradient there. Loads the phone tracks."""
    settle_speed: float = 0.3
    """Speed (weight units per second) above which ``settle_weight`` charges a rest frame;
    below the silence check's 0.5 units/s so a model trained to it passes with a margin."""
    gate_weight: float = 0.0
    """Weight of the speech gate's binary cross-entropy (needs ``student.speech_gate``): the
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
    categorical signal where the blendshape MSE is soft; it is not exported, so the ONNX
    graph and its cost do not change."""
    focus_weight: float = 0.0
    """Weight of a focused reconstruction term (0 = off): ``norm`` of the weight error
    (as L_recon, times ``recon_weight``) averaged over the frames of P/B/M segments and of
    open vowels (AA AE AH AO) within ``focus_radius_frames`` of one — the fast
    sealed-open-sealed transitions where the student's misses gather. Needs the clips'
    phone tracks. On its own it makes the rest pose pressed (see ``rest_weight``)."""
    focus_radius_frames: int = 8
    """Frames (10 ms) from a P/B/M frame within which an open vowel is in the focus."""
    start_weight: float = 0.0
    """Weight of a stream-start rest term (0 = off): ``start_weight x recon_weight x`` the
    per-frame sum of squared weights a fresh stream (zero state) gives on 1.2 s of digital
    silence and of quiet white noise (-40, -55 and -70 dBFS). The rest pose is all zeros.
    Training crops are scored only after ``context_s`` of audio, so without it no loss
    ever sees the first half second of a stream, where the runtime starts every file and
    session (:func:`losses.stream_start_error`)."""
    rest_weight: float = 0.0
    """Weight of a rest-pose anchor (0 = off): ``rest_weight x recon_weight x`` the mean
    square of Feat2BS's weights at the neutral features (``z = 0``, where the speech gate
    puts them in silence). The rig's rest pose is all zeros, so this keeps silence
    neutral when other terms (the focus term above all: a P/B/M closure looks like rest
    in the lip landmarks) pull Feat2BS's output near ``z = 0`` towards a pressed-lips pose."""
    prior_warmup_epochs: float = 0.0
    """Epochs over which the rest and motion priors (``rest_weight``, ``start_weight``,
    ``still_weight``, ``settle_weight``, ``jerk_weight``) ramp linearly from 0 to their
    weight (0 = full from the first step). All of them are smallest where Feat2BS's sigmoid
    saturates at 0; at full weight while the features are still noise they drove every
    output of three 22-epoch runs to 0 for good (docs/TUNING.md)."""
    seed: int = 0
    """Seed for torch, numpy and python; batch b of the run uses the stream (seed, b)."""
    threads: int = 1
    """torch intra-op threads."""
    batch_workers: int = 1
    """Child processes that make the next batches (crops, augmentation) while the trainer
    steps; 0 = make them in the training process. The run is bit-identical either way."""
    lookahead_ms: int = 60
    """Student lookahead in ms (multiple of 10): 60 default, 20 low-latency."""
    model: dict = field(default_factory=dict)
    """Overrides of :class:`config.StudentConfig` fields (a recipe's ``student`` section;
    ``--set student.NAME=VALUE``)."""
    augment: dict = field(default_factory=dict)
    """Overrides of :class:`augment.AugmentConfig` (``--set augment.NAME=VALUE``)."""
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
    recipe: dict = field(default_factory=dict)
    """Where the knobs came from, recorded not tuned: ``{"name", "version", "sha256"}`` of the
    recipe file (:mod:`recipe`); empty when none was used."""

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
        d = read_json_file(path, "config", TrainError)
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
        if self.crop_s < 0.1 or abs(self.crop_s * FPS - round(self.crop_s * FPS)) > 1e-6:
            bad(f"crop_s must be >= 0.1 and a multiple of {FRAME_S} s, got {self.crop_s}")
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
        if not isinstance(self.recipe, dict):
            bad("'recipe' must be a JSON object (name, version, sha256)")
        AugmentConfig.from_dict(self.augment)  # raises on unknown keys
        if not self.prior_warmup_epochs >= 0:
            bad(f"prior_warmup_epochs must be >= 0, got {self.prior_warmup_epochs}")
        for name in ("seal_weight", "still_weight", "settle_weight", "jerk_weight", "phone_weight",
                     "focus_weight", "rest_weight", "start_weight"):
            if getattr(self, name) < 0:
                bad(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.vowel_open_weight < 0 or not 0 < self.vowel_open_target < 1:
            bad("vowel_open_weight must be >= 0 and vowel_open_target in (0, 1) "
                f"(got {self.vowel_open_weight}, {self.vowel_open_target})")
        if self.close_weight < 0 or not 0 <= self.close_target < 1:
            bad("close_weight must be >= 0 and close_target in [0, 1) "
                f"(got {self.close_weight}, {self.close_target})")
        if not self.settle_speed >= 0:
            bad(f"settle_speed must be >= 0 (units/s), got {self.settle_speed}")
        if self.open_weight < 0 or not 0 < self.open_min < 1:
            bad("open_weight must be >= 0 and open_min in (0, 1)")
        if self.gate_weight < 0 or self.gate_rest_eps < 0 or self.gate_dilate < 0:
            bad("gate_weight, gate_rest_eps and gate_dilate must be >= 0")
        if not isinstance(self.focus_radius_frames, int) or not 0 <= self.focus_radius_frames <= FPS:
            bad(f"focus_radius_frames must be an int in 0..{FPS}, got {self.focus_radius_frames!r}")
        if self.gate_weight > 0 and not self.model.get("speech_gate", False):
            bad("gate_weight > 0 trains the speech gate: also set student.speech_gate=true")
