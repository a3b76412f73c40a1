"""Options of :func:`anytalk_rt.export.retarget.retarget` (mostly the Feat2BS refit's)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.errors import ModelError
from anytalk_rt.train_distill.student.train_config import TrainConfig


@dataclass
class RetargetConfig:
    """Options of :func:`retarget`."""

    minutes: float = 1.5
    """Wall-clock budget for fitting Feat2BS (solving and export come on top). 1.5 keeps a
    whole retarget under 3 minutes on 2 cores; 4 minutes fitted no better (docs/RETARGET.md)."""
    max_steps: int = 20000
    """Most optimiser steps of the fit."""
    min_steps: int = 300
    """Fewest optimiser steps, whatever the budget."""
    batch: int = 2048
    """Frames per optimiser step."""
    lr: float = 3e-3
    """Peak learning rate (AdamW, cosine decay)."""
    hidden_lr_scale: float = 1.0
    """Learning rate of Feat2BS's first layer (initialised from the run's) relative to ``lr``."""
    landmark_weight: float = 4.0
    """Weight of the landmark loss (MSE of the rig's talk + inner-lip landmarks, mouth
    widths) next to the weight MSE."""
    max_frames: int = 600_000
    """Most training frames kept (a seeded random subset of the train split)."""
    seed: int = 0
    """Seed of the frame subset and the initialisation."""
    threads: int = 1
    """torch threads."""
    max_clips: int | None = None
    """Use only the first N clips of the teacher set (quick tests)."""
    seal_weight: float = 16.0
    """Weight of the lip-sealing cue: on P/B/M frames, the squared inner-lip gap above the
    "closed" bound (0.05 of the rig's jaw gap), in mouth widths (0 = off)."""
    close_weight: float = 0.025
    """Weight of the training's closure hinge (0 = off): at the middle frame +-1 of every
    P/B/M, ``relu(gap - max(close_target, solved gap))`` in jaw-gap units (L1). 0.025 is
    the shipped recipes' ratio to the weight error (close_weight 10 / recon_weight 400), so
    the refit asks for closure as the jointly trained Feat2BS was asked."""
    close_target: float = TrainConfig.close_target
    """Gap (jaw-gap units) the closure hinge allows (the training's ``close_target``)."""
    open_weight: float = 0.1
    """Weight of the opening cue: where the solved weights open the lips to at least
    ``open_min`` of the rig's jaw gap, the squared under-opening of the fit in jaw-gap
    units (0 = off). MSE alone undershoots vowel peaks on a new rig as it did in
    training. On the retarget check (scripts/retarget_check.py) opening went from 90.8%
    (off) to 92.9% at 0.02 and 95.3% at 0.1, closure staying >= 95%; a weight of 8 in
    mouth-width units pulled every frame open (closure 67%, no silence closed)."""
    open_min: float = 0.3
    """Solved inner-lip gap (jaw-gap units) above which the opening cue applies."""
    still_weight: float = 1.0
    """Weight of the stillness cue (needs the audio pass; 0 = off): on pairs of consecutive
    audio-pass frames where the teacher's mouth rests, the L1 change of the fitted weights
    between them. The jointly trained Feat2BS learned to ignore the small gated features
    Audio2Feat leaves in silence; a per-frame refit does not unless asked."""
    rest_eps: float = 0.004
    """Largest teacher talk-landmark displacement (mouth widths) counted as "at rest"."""
    rest_dilate: int = 3
    """Frames of motion-free margin around a rest frame (as the training's gate target)."""
    audio_pass: bool = True
    """Also fit on the features the run's Audio2Feat predicts from each clip's audio (paired
    with the weights solved from the teacher's features), so Feat2BS learns to read the
    student's own, imperfect features, as the jointly trained one did (it keeps bilabial
    closures closed). False: teacher features only (no audio pass)."""

    imitate_run: bool = True
    """Fit every audio pass twice: once to the teacher's solve (as without it) and once to
    the run's own output on the same audio (its rig's talk-landmark motion, solved on the
    new rig), so the new Feat2BS also learns what the run's jointly trained Feat2BS does
    with Audio2Feat's imperfect features (it keeps closures closed). Needs the run's rig
    (the built-in head); otherwise only the teacher's targets are used. Measured on
    held-out and real speech in docs/RETARGET.md."""
    augmented_passes: int = 1
    """With the audio pass, this many more passes over every clip's audio through the
    run's own training augmentation (noise, reverb, EQ, gain, clipping; not the parts that
    change the targets), each paired with the same solved weights (0 = none): the jointly
    trained Feat2BS read such features, and a refit on clean audio alone reads held-out
    voices less well (docs/RETARGET.md). A run that recorded no augmentation gets none."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of every field."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Any) -> "RetargetConfig":
        """Build from :meth:`to_dict` output; unknown keys are an error."""
        return cls(**check_config_keys(cls, data, "retarget config", ModelError))

