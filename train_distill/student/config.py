"""The student's configuration: every field that defines a network, its derived sizes and checks.

Saved in checkpoints and model cards (:meth:`StudentConfig.to_dict`); the network itself is
:class:`~anytalk_rt.train_distill.student.model.Student`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.errors import ModelError
from anytalk_rt.landmarks import N_TALK
from anytalk_rt.modelcard import BODY_STRIDES
from anytalk_rt.timebase import HOP, SAMPLE_RATE


@dataclass
class StudentConfig:
    """Everything that defines a student network; saved in checkpoints and model cards."""

    sample_rate: int = SAMPLE_RATE
    """Input sample rate in Hz (audio at other rates is resampled before the network)."""
    hop: int = HOP
    """Hop in samples between output frames (160 at 16 kHz -> 100 Hz)."""
    n_fft: int = 320
    """Analysis window and DFT length in samples (periodic Hann window). 320 (20 ms, 50 Hz
    bins) still gives every one of the 80 mel bands at least one bin, and costs 40% fewer
    multiplies than 400 (the front end is the largest single cost of the graph)."""
    n_mels: int = 80
    """Number of mel bands (librosa Slaney mel filterbank)."""
    fmin: float = 20.0
    """Lowest mel band edge in Hz."""
    fmax: float = 8000.0
    """Highest mel band edge in Hz (<= sample_rate / 2)."""
    log_eps: float = 1e-6
    """Added to the mel power before the log (silence floor)."""
    mel_mean: list[float] | None = None
    """Per-band mean of the log-mel (from training data); None = 0."""
    mel_std: list[float] | None = None
    """Per-band std of the log-mel (from training data); None = 1."""
    channels: int = 64
    """Residual channels of the TCN body."""
    expand: int = 128
    """Hidden channels inside each residual block (pointwise expand)."""
    kernel_size: int = 5
    """Kernel size of the depthwise causal convolutions."""
    dilations: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16, 32])
    """Dilation of each residual block (one block per entry), in body steps. The default
    body has 6 blocks, ~120k parameters and a 2.5 s receptive field at 100 Hz."""
    body_stride: int = 1
    """Output frames per body step, one of :data:`anytalk_rt.modelcard.BODY_STRIDES`: 1 (the body runs at the
    output rate, 100 Hz) or s > 1 (it runs at 100/s Hz on groups of s log-mel frames, and
    its heads emit all s frames of a group from one step: an s-tap transposed conv). s
    divides the body's cost, the largest part of the graph (47% at 1), by s. The first
    frame of a group sees s - 1 hops more audio than the last one; ``lookahead_ms`` is the
    most any frame sees, so the output delay is ``lookahead_frames - body_stride``.
    Streaming calls then take whole groups of hops."""
    lookahead_ms: int = 60
    """Audio after a frame's time that its output may use; a multiple of hop (10 ms).
    60 ms keeps the live algorithmic latency (lookahead + 3 more hops per model call + one
    8 ms block + resampler, ~99 ms from a 48 kHz microphone) within 100 ms."""
    feat2bs_hidden: int = 128
    """Hidden units of the Feat2BS MLP."""
    logit_bound: float = 0.0
    """Feat2BS's output logits pass through ``bound * tanh(x / bound)`` before the sigmoid
    when > 0 (0: plain sigmoid). Without it a Feat2BS pushed towards zero early in training
    saturates (logits near -20) and cannot recover: two 22-epoch runs ended with every
    weight ~1e-7 (docs/TUNING.md)."""
    feat2bs_skip: bool = False
    """Also feed the body's hidden state into Feat2BS (False: features only, retargetable)."""
    feat_std: list[float] | None = None
    """Per-coordinate std of the (14,2) features, flattened to 28 floats; None = 1."""
    n_shapes: int = 52
    """Number of output blendshape weights N."""
    shape_names: list[str] = field(default_factory=lambda: list(ARKIT_52))
    """Names of the N output weights, in output order."""
    rig_id: str = "facecap"
    """Identifier of the rig the weights drive."""
    smooth_sigma_frames: float = 1.0
    """Std (frames) of the fixed causal Gaussian FIR over the body's hidden sequence
    before both heads; 0 = off. 1 frame leaves 60-100 ms bilabial closures fully closed."""
    smooth_half_width: int = 2
    """Half width of that FIR in frames (``2*w + 1`` taps, all in the past); 0 = off."""
    smooth_on: str = "hidden"
    """Where the FIR runs: ``"hidden"`` (the body's hidden sequence, as models before
    this field) or ``"features"`` (the talk-landmark features just before the gate and Feat2BS:
    the per-frame MLP then only ever sees smooth input, which cut the lip-gap jerk of a
    trained model from 4.0x to 0.8x the teacher's at sigma 2 in a post-hoc test, where
    smoothing the hidden sequence left the heads free to add jitter back)."""
    smooth_weights_sigma: float = 0.0
    """Std (frames) of a second fixed causal Gaussian FIR, on the N output weights after
    Feat2BS (0 = off). The feature FIR cannot catch what the per-frame MLP and the gate add
    back: a post-hoc zero-phase Gaussian of 0.7-1 frame on the weights of a trained model
    cut its lip-gap jerk from 1.7x to 0.85-1.1x the teacher's at a cost of ~1 point of
    closure. Trained end to end, its delay (``smooth_weights_half_width`` frames) is learned
    away like the feature FIR's. It is the same FIR for every shape, so a retargeted Feat2BS
    (another rig, another N) gets it too."""
    smooth_weights_half_width: int = 0
    """Half width of the weight FIR in frames (``2*w + 1`` taps, all in the past); 0 = off."""
    speech_gate: bool = False
    """A speech-presence gate: a 1x1 head on the smoothed hidden state gives ``g`` in
    (0,1) per frame (trained towards "the teacher's mouth is away from rest") and the
    features are ``g * z``. In silence ``g`` saturates near 0, so the features sit at the
    neutral pose and frame-to-frame jitter is multiplied away (silence stillness). The
    gate multiplies after the feature smoothing, so it can shut within a frame or two."""
    gate_weights: bool = False
    """Also multiply Feat2BS's output weights by the speech gate (needs ``speech_gate``).
    The rig's rest pose is all zeros, so a closing gate then takes the mouth to rest
    whatever Feat2BS makes of the small leftover features: with the focus term, Feat2BS
    is steep near the neutral features (a P/B/M closure looks like rest in the lip
    landmarks), and a gate that only falls to ~0.04 in silence left mouthPress at 0.09."""

    # ----------------------------------------------------------------- derived values
    @property
    def lookahead_frames(self) -> int:
        """Lookahead in frames (lookahead_ms / hop duration)."""
        return int(round(self.lookahead_ms * self.sample_rate / 1000 / self.hop))

    @property
    def output_delay(self) -> int:
        """Frames the body's output sequence runs ahead of the emitted frame
        (``lookahead_frames - body_stride``: the last frame of a body step sees its own hop)."""
        return self.lookahead_frames - self.body_stride

    @property
    def body_receptive_field(self) -> int:
        """Receptive field of the causal body in output frames (including the current
        step's ``body_stride`` frames)."""
        return self.body_stride * (1 + sum((self.kernel_size - 1) * d for d in self.dilations))

    @property
    def smooth_taps(self) -> int:
        """Taps of the causal smoothing FIR (1 = off)."""
        return 2 * int(self.smooth_half_width) + 1 if self.smooth_sigma_frames > 0 else 1

    @property
    def weight_smooth_taps(self) -> int:
        """Taps of the causal FIR on the output weights (1 = off)."""
        return 2 * int(self.smooth_weights_half_width) + 1 if self.smooth_weights_sigma > 0 else 1

    @property
    def receptive_field_frames(self) -> int:
        """Body frames one output frame depends on: the body's field widened by the FIRs."""
        return self.body_receptive_field + self.smooth_taps - 1 + self.weight_smooth_taps - 1

    @property
    def receptive_field_ms(self) -> float:
        """Total span of audio one output frame depends on, in milliseconds."""
        samples = (self.receptive_field_frames - 1) * self.hop + self.n_fft
        return 1000.0 * samples / self.sample_rate

    @property
    def history_samples(self) -> int:
        """PCM samples the streaming front end keeps between calls (a multiple of hop)."""
        return int(math.ceil((self.n_fft - self.hop) / self.hop)) * self.hop

    @property
    def frame_rate(self) -> float:
        """Output frame rate in Hz (100 for 16 kHz / hop 160)."""
        return self.sample_rate / self.hop

    # ----------------------------------------------------------------- (de)serialise
    def validate(self) -> None:
        """Raise :class:`ModelError` if the values cannot make a working network."""
        def bad(msg: str) -> None:
            raise ModelError(f"student config: {msg}")

        if self.sample_rate <= 0 or self.hop <= 0 or self.n_fft <= self.hop:
            bad(f"need sample_rate > 0, hop > 0 and n_fft > hop (got {self.sample_rate}, {self.hop}, {self.n_fft})")
        if self.n_fft % 4:
            bad(f"n_fft must be a multiple of 4, got {self.n_fft}")
        if not 0 <= self.fmin < self.fmax <= self.sample_rate / 2:
            bad(f"need 0 <= fmin < fmax <= sample_rate/2 (got {self.fmin}, {self.fmax})")
        la = self.lookahead_ms * self.sample_rate / 1000 / self.hop
        if la < 1 or abs(la - round(la)) > 1e-9:
            bad(f"lookahead_ms={self.lookahead_ms} must be a positive multiple of the hop "
                f"({1000 * self.hop / self.sample_rate:g} ms)")
        if not self.dilations or any(int(d) < 1 for d in self.dilations) or self.kernel_size < 1:
            bad("dilations must be a non-empty list of positive ints and kernel_size >= 1")
        if self.body_stride not in BODY_STRIDES:
            bad(f"body_stride must be one of {BODY_STRIDES}, got {self.body_stride!r}")
        if la < self.body_stride:
            bad(f"lookahead_ms={self.lookahead_ms} is shorter than one body step "
                f"({self.body_stride} hops): use at least {self.body_stride * 1000 * self.hop / self.sample_rate:g} ms")
        sigma = self.smooth_sigma_frames
        if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma >= 0):
            bad(f"smooth_sigma_frames must be a finite number >= 0 (0 = off), got {sigma!r}")
        if not isinstance(self.smooth_half_width, int) or not 0 <= self.smooth_half_width <= 50:
            bad(f"smooth_half_width must be an int in 0..50 (0 = off), got {self.smooth_half_width!r}")
        sigma_w = self.smooth_weights_sigma
        if not (isinstance(sigma_w, (int, float)) and math.isfinite(sigma_w) and sigma_w >= 0):
            bad(f"smooth_weights_sigma must be a finite number >= 0 (0 = off), got {sigma_w!r}")
        if not isinstance(self.smooth_weights_half_width, int) or not 0 <= self.smooth_weights_half_width <= 50:
            bad("smooth_weights_half_width must be an int in 0..50 (0 = off), got "
                f"{self.smooth_weights_half_width!r}")
        if not (isinstance(self.logit_bound, (int, float)) and math.isfinite(self.logit_bound)
                and self.logit_bound >= 0):
            bad(f"logit_bound must be a finite number >= 0 (0 = off), got {self.logit_bound!r}")
        if self.feat2bs_skip and self.body_stride != 1:
            bad("feat2bs_skip needs body_stride 1 (the hidden state runs at the body's rate)")
        if self.gate_weights and not self.speech_gate:
            bad("gate_weights needs speech_gate")
        if self.smooth_on not in ("hidden", "features"):
            bad(f"smooth_on must be 'hidden' or 'features', got {self.smooth_on!r}")
        if len(self.shape_names) != self.n_shapes:
            bad(f"{len(self.shape_names)} shape_names for n_shapes={self.n_shapes}")
        for name, vals, n in (("mel_mean", self.mel_mean, self.n_mels), ("mel_std", self.mel_std, self.n_mels),
                              ("feat_std", self.feat_std, N_TALK * 2)):
            if vals is not None and len(vals) != n:
                bad(f"{name} has {len(vals)} values, expected {n}")
        for name, vals in (("mel_std", self.mel_std), ("feat_std", self.feat_std)):
            if vals is not None and min(vals) <= 0:
                bad(f"{name} values must be > 0")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every field."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "StudentConfig":
        """Build a config from :meth:`to_dict` output; unknown keys are an error."""
        cfg = cls(**check_config_keys(cls, data, "student config", ModelError))
        cfg.dilations = [int(d) for d in cfg.dilations]
        cfg.shape_names = [str(n) for n in cfg.shape_names]
        for key in ("smooth_sigma_frames", "smooth_weights_sigma"):
            v = getattr(cfg, key)
            if isinstance(v, int) and not isinstance(v, bool):
                setattr(cfg, key, float(v))
        cfg.validate()
        return cfg

    @classmethod
    def low_latency(cls, **overrides: Any) -> "StudentConfig":
        """The low-latency variant: 20 ms lookahead (live path ~43 ms), otherwise the defaults."""
        overrides.setdefault("lookahead_ms", 20)
        return cls(**overrides)
