"""The AnyTalk_RT student: Audio2Feat (PCM -> talk-landmark features) + Feat2BS (features -> weights).

Design (streaming-exact by construction):

* **Front end inside the network.** Raw 16 kHz PCM is cut into frames of ``n_fft``
  samples every ``hop`` samples, a periodic Hann window and a real DFT are applied as
  fixed matrices, the power spectrum goes through librosa's (frozen) mel filterbank,
  then ``log`` and per-bin normalisation. *Causal framing:* analysis frame ``j`` covers
  the original samples ``[j*hop - (n_fft - hop), (j+1)*hop)``; samples before 0 are zeros.
* **Body:** a causal dilated TCN at 100 Hz (depthwise causal conv -> BatchNorm ->
  pointwise expand -> ReLU -> pointwise project, residual). Every convolution is
  strictly causal, so the network only ever looks backwards in time. With
  ``body_stride`` s > 1 it runs at 100/s Hz on groups of s log-mel frames and the heads
  emit all s frames of a group per step (1/s of the body's cost; see
  :attr:`StudentConfig.body_stride`).
* **Lookahead as a fixed output delay.** The output for frame ``i`` (time ``i*hop/sr``) is
  frame ``i + D`` of the network's output sequence with ``D = lookahead_frames -
  body_stride``; it uses audio up to sample ``i*hop + lookahead_frames*hop`` (exclusive),
  i.e. at most ``lookahead_ms`` after the frame's time (exactly that for the first frame of
  a body step), and nothing later.
* **Fixed causal smoothing.** A frozen depthwise FIR: a Gaussian (``smooth_sigma_frames``)
  truncated to ``2*smooth_half_width + 1`` taps that only reach back in time. It runs on
  the body's hidden sequence (``smooth_on="hidden"``, older models) or on the
  talk-landmark features just before Feat2BS (``smooth_on="features"``, the shipped
  models), and damps frame-to-frame jitter of the outputs (jerk). Its group delay
  (``smooth_half_width`` frames) is learned away end to end, and because it uses past
  frames only the total lookahead stays ``lookahead_ms``. In streaming it is one more
  cached conv (state ``state_smooth``). An optional second FIR of the same kind
  (``smooth_weights_sigma``) runs on the output weights after Feat2BS and the gate, the
  last stage of the graph, so nothing after it can add jitter back (state
  ``state_smooth_weights``).
* **Heads.** Audio2Feat: 1x1 conv -> normalised features ``z`` (F,14,2); the physical
  features are ``z * feat_std``. With ``speech_gate`` a second 1x1 conv gives a
  per-frame gate ``g = sigmoid(.)`` trained towards "the teacher's mouth is away from
  rest", and the features are ``g * z`` (after the smoothing): in silence they sit at the
  neutral pose, still. Feat2BS: a per-frame MLP on the features (optionally plus the
  body's hidden state) -> sigmoid -> N weights in [0,1]. Feat2BS only sees features, so
  retargeting to a new rig can refit it alone.

Offline ``forward`` pads the end of the clip with zeros (as the streaming engine's
``flush`` does), so :class:`StreamingStudent` fed the same audio chunk by chunk, plus the
same zeros, produces the same frames.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.errors import ModelError
from anytalk_rt.atomic import atomic_target
from anytalk_rt.config import check_config_keys, config_to_dict

CHECKPOINT_FORMAT = "anytalk-student"
CHECKPOINT_VERSION = 2  # 2: the smoothing stage (version-1 checkpoints load with it off)
N_TALK = 14  # talk landmarks (iBUG 48..59 + 7, 9)
#: Output frames per body step a student may use (see :attr:`StudentConfig.body_stride`).
BODY_STRIDES = (1, 2, 3, 4)


@dataclass
class StudentConfig:
    """Everything that defines a student network; saved in checkpoints and model cards."""

    sample_rate: int = 16000
    """Input sample rate in Hz (audio at other rates is resampled before the network)."""
    hop: int = 160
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
    """Output frames per body step, one of :data:`BODY_STRIDES`: 1 (the body runs at the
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


# --------------------------------------------------------------------------- front end
def mel_bin_range(cfg: StudentConfig) -> tuple[int, int]:
    """First and last+1 DFT bin strictly inside (fmin, fmax): the bins a Slaney mel
    filterbank can weight (its triangles are zero at and beyond the outer edges)."""
    lo = int(math.floor(cfg.fmin * cfg.n_fft / cfg.sample_rate)) + 1
    hi = int(math.ceil(cfg.fmax * cfg.n_fft / cfg.sample_rate))  # exclusive
    return max(lo, 0), min(hi, cfg.n_fft // 2 + 1)


def dft_plan(cfg: StudentConfig) -> tuple[list[np.ndarray], np.ndarray]:
    """Hann-windowed real DFT of the mel-weighted bins, split twice by decimation in
    frequency so that it needs no index reversal and ~25% fewer multiplies.

    A frame ``x`` (N samples, periodic Hann ``w``) is split in halves, ``P = w[:N/2] x[:N/2]``
    and ``R = w[N/2:] x[N/2:]``. Bins ``k = 2m + 1`` are the DFT of ``u- = P - R`` (a real
    sequence, the twiddle folded into its basis); bins ``k = 2m`` the N/2-point DFT of
    ``u+ = P + R``, split once more over the quarters ``e+-`` of ``u+``: bins ``4p`` from
    ``e+``, bins ``4p + 2`` from ``e-``. Every split pairs sample ``n`` with ``n + N/2``
    (or ``n + N/4``), contiguous slices, where the symmetric fold of a real DFT pairs ``n``
    with ``N - n`` and needs a reversal (one of the slowest operations of the graph).

    Returns ``(bases, order)``: a ``(cosine, sine)`` pair of bases for each of ``e+``,
    ``e-`` and ``u-``, shaped ``(N/4, K0)``, ``(N/4, K2)`` and ``(N/2, K1)``, and ``order``
    (K,), the DFT bin of each column of their concatenated power spectrum.
    Only the bins of :func:`mel_bin_range` are kept (the filterbank weights no others).
    """
    n_fft = cfg.n_fft
    half, quarter = n_fft // 2, n_fft // 4
    lo, hi = mel_bin_range(cfg)
    bins = np.arange(lo, hi)
    plans = ((bins[bins % 4 == 0], quarter), (bins[bins % 4 == 2], quarter), (bins[bins % 2 == 1], half))
    bases = []
    for k, length in plans:
        theta = 2 * np.pi * np.arange(length, dtype=np.float64)[:, None] * k[None, :].astype(np.float64) / n_fft
        bases.append((np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)))
    return bases, np.concatenate([k for k, _ in plans])


def hann_halves(cfg: StudentConfig) -> tuple[np.ndarray, np.ndarray]:
    """The periodic Hann window's first and second halves, (N/2,) each."""
    n = np.arange(cfg.n_fft, dtype=np.float64)
    window = 0.5 - 0.5 * np.cos(2 * np.pi * n / cfg.n_fft)
    half = cfg.n_fft // 2
    return window[:half].astype(np.float32), window[half:].astype(np.float32)


def mel_filterbank(cfg: StudentConfig) -> np.ndarray:
    """librosa's Slaney mel filterbank (n_mels, n_fft//2+1) for ``cfg`` (needs librosa)."""
    import warnings

    import librosa

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a few empty low bands at 80 mels are expected
        fb = librosa.filters.mel(sr=cfg.sample_rate, n_fft=cfg.n_fft, n_mels=cfg.n_mels,
                                 fmin=cfg.fmin, fmax=cfg.fmax)
    return fb.astype(np.float32)


class FrontEnd(nn.Module):
    """Frames (B, T, n_fft) -> normalised log-mel (B, n_mels, T). Fixed, no trainable weights."""

    def __init__(self, cfg: StudentConfig):
        super().__init__()
        self.log_eps = float(cfg.log_eps)
        self.lo, self.hi = mel_bin_range(cfg)
        self.half = cfg.n_fft // 2
        bases, order = dft_plan(cfg)
        win_lo, win_hi = hann_halves(cfg)
        # Deterministic from the config: not saved in checkpoints.
        self.bases = []  # (cosine, sine) basis names per part: e+, e-, u-
        for part, (cos_b, sin_b) in zip(("e0", "e2", "odd"), bases):
            self.register_buffer(f"cos_{part}", torch.from_numpy(cos_b), persistent=False)
            self.register_buffer(f"sin_{part}", torch.from_numpy(sin_b), persistent=False)
            self.bases.append((f"cos_{part}", f"sin_{part}"))
        self.register_buffer("win_lo", torch.from_numpy(win_lo), persistent=False)
        self.register_buffer("win_hi", torch.from_numpy(win_hi), persistent=False)
        self.register_buffer("order", torch.from_numpy(order - self.lo), persistent=False)
        # The mel filterbank is saved so a librosa upgrade cannot silently change a model.
        fb = mel_filterbank(cfg)
        outside = np.delete(fb, np.arange(self.lo, self.hi), axis=1)
        if outside.size and float(np.abs(outside).max()) > 0:
            raise ModelError("student config: the mel filterbank weights DFT bins outside (fmin, fmax); "
                             "check fmin/fmax/n_fft")
        self.register_buffer("mel_t", torch.from_numpy(fb.T.copy()))
        mean = np.zeros(cfg.n_mels, np.float32) if cfg.mel_mean is None else np.asarray(cfg.mel_mean, np.float32)
        std = np.ones(cfg.n_mels, np.float32) if cfg.mel_std is None else np.asarray(cfg.mel_std, np.float32)
        self.register_buffer("mel_mean", torch.from_numpy(mean.copy()).view(1, -1, 1), persistent=False)
        self.register_buffer("mel_inv_std", torch.from_numpy((1.0 / std).copy()).view(1, -1, 1), persistent=False)

    def log_mel(self, frames: torch.Tensor, filterbanks: torch.Tensor | None = None) -> torch.Tensor:
        """Frames (B, T, n_fft) -> un-normalised log-mel (B, T, n_mels).

        ``filterbanks`` (B, K, n_mels), training only, replaces the mel filterbank per
        item (see :meth:`warped_filterbanks`).
        """
        return self.log_mel_halves(frames[..., :self.half], frames[..., self.half:], filterbanks)

    def log_mel_halves(self, first: torch.Tensor, second: torch.Tensor,
                       filterbanks: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`log_mel` from a frame's two halves (B, T, n_fft/2) each (see :func:`dft_plan`).

        The streaming step slices both straight out of its PCM blocks when ``n_fft <= 2 hop``
        (two views at ``n_fft == 2 hop``), so no (T, n_fft) frame matrix is copied together.
        """
        p, r = first * self.win_lo, second * self.win_hi
        up, um = p + r, p - r
        q = self.half // 2
        ep, em = up[..., :q] + up[..., q:], up[..., :q] - up[..., q:]
        powers = []
        for x, (cos_name, sin_name) in zip((ep, em, um), self.bases):
            re, im = x @ getattr(self, cos_name), x @ getattr(self, sin_name)
            powers.append(re * re + im * im)
        power = torch.cat(powers, dim=-1)  # bins in ``order``
        # the row reordering of the saved filterbank is constant-folded on export
        fb = self.mel_t[self.lo:self.hi] if filterbanks is None else filterbanks
        return torch.log(power @ fb[..., self.order, :] + self.log_eps)

    def warped_filterbanks(self, factors: np.ndarray) -> torch.Tensor:
        """Per-item mel filterbanks (B, K, n_mels) that read a spectrum whose frequency
        axis is warped by ``factors`` (B,) (vocal-tract-length augmentation, training only).

        The warped spectrum at bin ``k`` is the original linearly interpolated at
        :func:`~.augment.warp_positions`; that interpolation is folded into the filterbank,
        so a warped log-mel costs the same as a plain one. A factor of 1 gives the
        unwarped filterbank exactly.
        """
        from anytalk_rt.train_distill.student.augment import warp_positions

        base = self.mel_t[self.lo:self.hi].detach().cpu().numpy().astype(np.float64)
        k = base.shape[0]
        out = np.empty((len(factors),) + base.shape, np.float32)
        rows = np.arange(k)
        for i, f in enumerate(np.asarray(factors, np.float64)):
            if f == 1.0:
                out[i] = base
                continue
            pos = np.clip(warp_positions(k, float(f)), 0.0, k - 1.0)
            i0 = np.minimum(np.floor(pos).astype(np.int64), k - 2)
            w = pos - i0
            interp = np.zeros((k, k))
            interp[rows, i0] = 1.0 - w
            interp[rows, i0 + 1] += w
            out[i] = interp.T @ base
        return torch.from_numpy(out).to(self.mel_t.device)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames (B, T, n_fft) -> normalised log-mel (B, n_mels, T)."""
        return (self.log_mel(frames).transpose(1, 2) - self.mel_mean) * self.mel_inv_std


# --------------------------------------------------------------------------- body
def smoothing_taps(sigma_frames: float, half_width: int) -> np.ndarray:
    """Taps (2w+1,) of the causal Gaussian FIR, oldest frame first, summing to 1.

    ``y[t] = sum_j taps[j] * h[t - 2w + j]``: a Gaussian centred ``w`` frames back,
    so its group delay is exactly ``w`` frames and it never looks ahead.
    ``sigma_frames == 0`` or ``half_width == 0`` -> ``[1.0]`` (identity).
    """
    if sigma_frames <= 0 or half_width <= 0:
        return np.ones(1, np.float32)
    k = np.arange(-half_width, half_width + 1, dtype=np.float64)
    taps = np.exp(-0.5 * (k / float(sigma_frames)) ** 2)
    return (taps / taps.sum()).astype(np.float32)


class CausalSmoother(nn.Module):
    """Fixed depthwise causal FIR (B, C, T) -> (B, C, T); frozen (a buffer, no parameters)."""

    def __init__(self, channels: int, taps: np.ndarray):
        super().__init__()
        self.channels = int(channels)
        self.context = len(taps) - 1  # past frames it needs
        w = torch.from_numpy(np.asarray(taps, np.float32).copy()).view(1, 1, -1).repeat(self.channels, 1, 1)
        # Deterministic from the config (like the DFT bases): not saved, cannot drift.
        self.register_buffer("weight", w, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Offline: zero history before the first frame (as a fresh stream)."""
        return nn.functional.conv1d(nn.functional.pad(x, (self.context, 0)), self.weight, groups=self.channels)

    def step(self, x: torch.Tensor, cache: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Streaming: x (B, C, k) plus the previous ``context`` inputs -> (out, new cache)."""
        full = torch.cat([cache, x], dim=2)
        return nn.functional.conv1d(full, self.weight, groups=self.channels), full[:, :, -self.context:]


class ResBlock(nn.Module):
    """Causal residual block: depthwise dilated conv -> BN -> 1x1 expand -> ReLU -> 1x1 project."""

    def __init__(self, channels: int, expand: int, kernel_size: int, dilation: int):
        super().__init__()
        self.context = (kernel_size - 1) * dilation  # past frames this block needs
        self.dw = nn.Conv1d(channels, channels, kernel_size, dilation=dilation, groups=channels)
        self.bn = nn.BatchNorm1d(channels)
        self.pw1 = nn.Conv1d(channels, expand, 1)
        self.pw2 = nn.Conv1d(expand, channels, 1)
        self.act = nn.ReLU()

    def _tail(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return x + self.pw2(self.act(self.pw1(self.bn(h))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Offline: (B, C, T) -> (B, C, T), zero history before the first frame."""
        h = self.dw(nn.functional.pad(x, (self.context, 0)))
        return self._tail(x, h)

    def step(self, x: torch.Tensor, cache: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Streaming: x (B, C, k) plus the previous ``context`` inputs -> (out, new cache)."""
        full = torch.cat([cache, x], dim=2)
        h = self.dw(full)
        # Negative static slices keep the exported graph free of shape arithmetic.
        new_cache = full[:, :, -self.context:] if self.context else full[:, :, :0]
        return self._tail(x, h), new_cache


class Student(nn.Module):
    """Audio2Feat + Feat2BS. ``forward(pcm (B,T)) -> (feat (B,F,14,2), weights (B,F,N))``."""

    def __init__(self, cfg: StudentConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.frontend = FrontEnd(cfg)
        self.stride = int(cfg.body_stride)
        # At stride s a body step reads the log-mel of all s frames of its group.
        self.in_proj = nn.Conv1d(cfg.n_mels * self.stride, cfg.channels, 1)
        self.blocks = nn.ModuleList(
            ResBlock(cfg.channels, cfg.expand, cfg.kernel_size, int(d)) for d in cfg.dilations)
        taps = smoothing_taps(cfg.smooth_sigma_frames, cfg.smooth_half_width)
        # Smoothing the hidden sequence (not the outputs) keeps weights == Feat2BS(feat)
        # frame by frame, so Feat2BS stays a retargetable per-frame map.
        smooth_channels = N_TALK * 2 if cfg.smooth_on == "features" else cfg.channels
        self.smooth = CausalSmoother(smooth_channels, taps) if len(taps) > 1 else None
        self.smooth_features = self.smooth is not None and cfg.smooth_on == "features"
        w_taps = smoothing_taps(cfg.smooth_weights_sigma, cfg.smooth_weights_half_width)
        self.smooth_weights = CausalSmoother(cfg.n_shapes, w_taps) if len(w_taps) > 1 else None
        self.feat_head = self._head(cfg.channels, N_TALK * 2)
        self.gate_head = self._head(cfg.channels, 1) if cfg.speech_gate else None
        f2b_in = N_TALK * 2 + (cfg.channels if cfg.feat2bs_skip else 0)
        self.feat2bs = nn.Sequential(
            nn.Linear(f2b_in, cfg.feat2bs_hidden), nn.ReLU(), nn.Linear(cfg.feat2bs_hidden, cfg.n_shapes))
        std = np.ones(N_TALK * 2, np.float32) if cfg.feat_std is None else np.asarray(cfg.feat_std, np.float32)
        self.register_buffer("feat_std", torch.from_numpy(std.copy()), persistent=False)

    def _head(self, channels: int, out: int) -> nn.Module:
        """Per-step head: a 1x1 conv (stride 1), else a transposed conv giving ``stride``
        output frames per body step (each frame its own weights; steps never overlap)."""
        if self.stride == 1:
            return nn.Conv1d(channels, out, 1)
        return nn.ConvTranspose1d(channels, out, self.stride, stride=self.stride)

    # ----------------------------------------------------------------- helpers
    def set_normalisation(self, mel_mean=None, mel_std=None, feat_std=None) -> None:
        """Set input/feature normalisation stats (updates the config and the buffers)."""
        cfg = self.cfg
        if mel_mean is not None:
            cfg.mel_mean = [float(v) for v in np.asarray(mel_mean).ravel()]
        if mel_std is not None:
            cfg.mel_std = [float(v) for v in np.asarray(mel_std).ravel()]
        if feat_std is not None:
            cfg.feat_std = [float(v) for v in np.asarray(feat_std).ravel()]
        cfg.validate()
        dev = self.feat_std.device
        if cfg.mel_mean is not None:
            self.frontend.mel_mean.copy_(torch.tensor(cfg.mel_mean, device=dev).view(1, -1, 1))
        if cfg.mel_std is not None:
            self.frontend.mel_inv_std.copy_(1.0 / torch.tensor(cfg.mel_std, device=dev).view(1, -1, 1))
        if cfg.feat_std is not None:
            self.feat_std.copy_(torch.tensor(cfg.feat_std, device=dev))

    def normalise_feat(self, feat: torch.Tensor) -> torch.Tensor:
        """Physical features (..., 14, 2) -> normalised by the per-coordinate std."""
        return feat / self.feat_std.view(N_TALK, 2)

    def n_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def frames(self, pcm: torch.Tensor, n_frames: int | None = None) -> torch.Tensor:
        """Causal analysis frames (B, n_frames + D rounded up to whole body steps, n_fft) of
        a clip, zero-padded at both ends."""
        cfg = self.cfg
        if pcm.dim() != 2:
            raise ModelError(f"student input must be (batch, samples), got shape {tuple(pcm.shape)}")
        f = pcm.shape[1] // cfg.hop if n_frames is None else int(n_frames)
        total = f + cfg.output_delay  # frames of the body's output sequence needed
        total = -(-total // self.stride) * self.stride  # whole body steps
        need = total * cfg.hop  # samples consumed by those frames
        left = cfg.n_fft - cfg.hop
        x = pcm[:, :need]
        x = nn.functional.pad(x, (left, need - x.shape[1]))
        return x.unfold(1, cfg.n_fft, cfg.hop)

    def body(self, logmel: torch.Tensor) -> torch.Tensor:
        """Normalised log-mel (B, n_mels, T) -> hidden (B, C, T), causal, smoothed if enabled."""
        return self.trunk(self.in_proj(logmel))

    def project_in(self, log_mel: torch.Tensor) -> torch.Tensor:
        """Un-normalised log-mel (B, T, n_mels) -> in_proj of the normalised log-mel
        (B, C, T / body_stride); T must be a multiple of ``body_stride``.

        The mel normalisation is folded into ``in_proj``'s weight and bias (the same
        function as ``in_proj(frontend(frames))``, up to float rounding): the exported
        graph then has no separate subtract/scale/transpose of the 80-band input.
        """
        fe = self.frontend
        s = self.stride
        w = self.in_proj.weight[:, :, 0] * fe.mel_inv_std.view(1, -1).repeat(1, s)
        b = self.in_proj.bias - w @ fe.mel_mean.view(-1).repeat(s)
        if s > 1:  # frames st .. st+s-1 side by side: (B, T/s, s * n_mels)
            log_mel = log_mel.reshape(log_mel.shape[0], -1, s * log_mel.shape[2])
        return nn.functional.linear(log_mel, w, b).transpose(1, 2)

    def trunk(self, h: torch.Tensor) -> torch.Tensor:
        """``in_proj`` output (B, C, T) -> hidden (B, C, T): residual blocks, then smoothing."""
        for blk in self.blocks:
            h = blk(h)
        return self.smooth(h) if self.smooth is not None and not self.smooth_features else h

    def features(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Hidden (B, C, S) -> (normalised features z (B, 28, F), gate logits (B, 1, F) or
        None), ``F = S * body_stride`` frames.

        The gate is *not* applied here (see :meth:`gated`): it comes after the feature
        smoothing, so a closing gate stills the mouth at once instead of being smeared.
        """
        z = self.feat_head(h)
        return z, (self.gate_head(h) if self.gate_head is not None else None)

    @staticmethod
    def gated(z: torch.Tensor, gate_logit: torch.Tensor | None) -> torch.Tensor:
        """Features times the speech gate (identity without a gate)."""
        return z if gate_logit is None else z * torch.sigmoid(gate_logit)

    def decode_gated(self, z: torch.Tensor, gate_logit: torch.Tensor | None,
                     h: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`decode` of the gated features; with ``gate_weights`` the weights (B, F, N)
        are multiplied by the gate as well (before the weight FIR)."""
        feat, weights = self.decode(self.gated(z, gate_logit), h)
        if self.cfg.gate_weights and gate_logit is not None:
            weights = weights * torch.sigmoid(gate_logit).transpose(1, 2)
        return feat, weights

    def decode(self, z: torch.Tensor, h: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised features z (B, 28, F) -> (physical feat (B,F,14,2), weights (B,F,N)) via Feat2BS.

        ``h`` (the hidden state) is needed only when ``feat2bs_skip`` is set.
        """
        f2b_in = torch.cat([z, h], dim=1) if self.cfg.feat2bs_skip else z
        # Feat2BS is a per-frame MLP (nn.Linear weights); applied as 1x1 convolutions on the
        # channels-first sequence so onnxruntime fuses bias + activation into each conv.
        l0, l2 = self.feat2bs[0], self.feat2bs[2]
        hid = torch.relu(nn.functional.conv1d(f2b_in, l0.weight.unsqueeze(-1), l0.bias))
        weights = torch.sigmoid(nn.functional.conv1d(hid, l2.weight.unsqueeze(-1), l2.bias)).transpose(1, 2)
        zt = z.transpose(1, 2)
        feat = (zt * self.feat_std).reshape(zt.shape[0], zt.shape[1], N_TALK, 2)
        return feat, weights

    def heads(self, h: torch.Tensor, return_gate: bool = False, skip: int = 0):
        """Hidden (B, C, T) -> (physical feat (B,F,14,2), weights (B,F,N)), offline.

        Features -> (feature smoothing, when ``smooth_on == "features"``) -> Feat2BS; the
        first ``skip`` frames are dropped after the smoothing (which needs them as its
        history, exactly as the streaming step has them). With ``return_gate`` the speech
        gate's logits (B, F) come third (``None`` without a gate).
        """
        z, gate_logit = self.features(h)
        if self.smooth_features:
            z = self.smooth(z)
        # The weight FIR needs the skipped frames' weights as its history (as streaming has).
        keep = max(0, skip - (self.smooth_weights.context if self.smooth_weights is not None else 0))
        if keep:
            z, h = z[:, :, keep:], h[:, :, keep:]
            gate_logit = gate_logit[:, :, keep:] if gate_logit is not None else None
        feat, weights = self.decode_gated(z, gate_logit, h)
        if self.smooth_weights is not None:
            weights = self.smooth_weights(weights.transpose(1, 2)).transpose(1, 2)
        if skip - keep:
            feat, weights = feat[:, skip - keep:], weights[:, skip - keep:]
            gate_logit = gate_logit[:, :, skip - keep:] if gate_logit is not None else None
        if return_gate:
            return feat, weights, (gate_logit[:, 0] if gate_logit is not None else None)
        return feat, weights

    def forward(self, pcm: torch.Tensor, n_frames: int | None = None, return_gate: bool = False,
                filterbanks: torch.Tensor | None = None, return_hidden: bool = False):
        """PCM (B, T) at ``cfg.sample_rate`` -> (feat (B,F,14,2), weights (B,F,N)).

        ``F = T // hop`` unless ``n_frames`` is given (e.g. ``ceil(T / hop)`` to match a
        teacher track); audio past the clip end is taken as zeros. Output frame ``i`` is
        the frame at time ``i * hop / sample_rate``. ``return_gate`` adds the speech
        gate's logits (B, F) (``None`` without a gate), for training. ``filterbanks``
        (training only) are per-item mel filterbanks (:meth:`FrontEnd.warped_filterbanks`).
        ``return_hidden`` (training only) appends the body's hidden sequence aligned to the
        output frames, (B, C, F), for auxiliary heads.
        """
        fr = self.frames(pcm, n_frames)
        f = pcm.shape[1] // self.cfg.hop if n_frames is None else int(n_frames)
        d = self.cfg.output_delay
        h = self.trunk(self.project_in(self.frontend.log_mel(fr, filterbanks)))
        out = self.heads(h, return_gate=return_gate, skip=d)
        if self.stride > 1:  # the last body step may run past the clip's frames
            out = tuple(o[:, :f] if o is not None else None for o in out)
            h = h.repeat_interleave(self.stride, dim=2)  # each frame gets its step's state
        return (*out, h[:, :, d:d + f]) if return_hidden else out


# --------------------------------------------------------------------------- streaming
class StreamingStudent(nn.Module):
    """The student as a streaming step with explicit state (what the ONNX graph exports).

    ``forward(pcm (1, k*hop), state_pcm, state_0..state_{L-1})`` ->
    ``(feat (1,k,14,2), weights (1,k,N), state_pcm_out, state_0_out, ...)``.
    ``state_pcm`` (1, history_samples) holds the last PCM samples; ``state_i``
    (1, channels, (kernel_size-1)*dilation_i) the last inputs of block i's causal conv;
    ``state_smooth`` (1, channels, smooth_taps-1), present when smoothing is on, the last
    inputs of the smoothing FIR; ``state_smooth_weights`` (1, N, weight_smooth_taps-1),
    present when the weight FIR is on, the last weights before it.
    All states start as zeros. The outputs of call after call form the body's frame
    sequence: the first ``output_delay`` frames ever emitted belong to negative times and
    are dropped by the caller; frame ``n`` of the sequence is output frame ``n - D``.
    """

    def __init__(self, student: Student):
        super().__init__()
        self.student = student
        cfg = student.cfg
        self.hop = cfg.hop
        self.hist = cfg.history_samples
        self.offset = self.hist + cfg.hop - cfg.n_fft  # unused samples at a window's start
        self.n_parts = self.hist // cfg.hop + 1
        # Frames within two blocks (hop < n_fft <= 2 hop): the first half of frame j is the
        # tail of block j from ``offset`` plus the first ``spill`` samples of block j + 1,
        # the second half the next n_fft/2 samples of block j + 1 (see :meth:`_halves`).
        half = cfg.n_fft // 2
        self.spill = half - (cfg.hop - self.offset)
        self.two_blocks = self.n_parts == 2 and self.spill >= 0 and self.spill + half <= cfg.hop

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every state input (all float32, all zeros initially)."""
        cfg = self.student.cfg
        shapes = {"state_pcm": (1, self.hist)}
        for i, blk in enumerate(self.student.blocks):
            shapes[f"state_{i}"] = (1, cfg.channels, blk.context)
        if self.student.smooth is not None:
            shapes["state_smooth"] = (1, self.student.smooth.channels, self.student.smooth.context)
        if self.student.smooth_weights is not None:
            sw = self.student.smooth_weights
            shapes["state_smooth_weights"] = (1, sw.channels, sw.context)
        return shapes

    def initial_state(self) -> list[torch.Tensor]:
        """Zero states in :meth:`state_shapes` order."""
        return [torch.zeros(s) for s in self.state_shapes().values()]

    def _frames(self, blocks: torch.Tensor) -> torch.Tensor:
        """PCM blocks (1, k + n_parts - 1, hop) -> analysis frames (1, k, n_fft)."""
        last = self.n_parts - 1
        parts = [blocks[:, i:i - last, :] if i < last else blocks[:, i:, :] for i in range(self.n_parts)]
        frames = torch.cat(parts, dim=2)  # (1, k, hist + hop)
        return frames[:, :, self.offset:] if self.offset else frames

    def _halves(self, blocks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """PCM blocks (1, k + 1, hop) -> the analysis frames' halves (1, k, n_fft/2) each,
        sliced straight from the blocks (for n_fft == 2 hop, two views: no copy at all)."""
        off, spill, half = self.offset, self.spill, self.student.cfg.n_fft // 2
        first = blocks[:, :-1, off:] if off else blocks[:, :-1]
        if spill:
            first = torch.cat([first, blocks[:, 1:, :spill]], dim=2)
        return first, blocks[:, 1:, spill:spill + half]

    def forward(self, pcm: torch.Tensor, state_pcm: torch.Tensor, *states: torch.Tensor):
        """One streaming step over ``k = pcm.shape[1] // hop`` frames (see class doc)."""
        s = self.student
        buf = torch.cat([state_pcm, pcm], dim=1)  # (1, hist + k*hop)
        blocks = buf.reshape(1, -1, self.hop)  # (1, k + n_parts - 1, hop)
        new_pcm = buf[:, -self.hist:]
        if self.two_blocks:
            lm = s.frontend.log_mel_halves(*self._halves(blocks))
        else:
            lm = s.frontend.log_mel(self._frames(blocks))
        h = s.project_in(lm)
        new_states = []
        for blk, cache in zip(s.blocks, states):
            h, c = blk.step(h, cache)
            new_states.append(c)
        if s.smooth is not None and not s.smooth_features:
            h, c = s.smooth.step(h, states[len(s.blocks)])
            new_states.append(c)
        z, gate_logit = s.features(h)
        if s.smooth_features:
            z, c = s.smooth.step(z, states[len(s.blocks)])
            new_states.append(c)
        feat, weights = s.decode_gated(z, gate_logit, h)
        if s.smooth_weights is not None:
            k = len(s.blocks) + (1 if s.smooth is not None else 0)
            wt, c = s.smooth_weights.step(weights.transpose(1, 2), states[k])
            weights = wt.transpose(1, 2)
            new_states.append(c)
        return (feat, weights, new_pcm, *new_states)


# --------------------------------------------------------------------------- checkpoints
def git_commit(cwd: str | os.PathLike | None = None) -> str:
    """The current git commit of the source tree (``"unknown"`` outside a checkout)."""
    import subprocess

    where = Path(cwd) if cwd else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown" if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_checkpoint(path: str | os.PathLike, model: Student, extra: dict[str, Any] | None = None) -> None:
    """Write ``{"config", "state_dict", "shape_names", "rig_id", "commit", **extra}`` atomically."""
    path = Path(path)
    cfg = model.cfg
    payload: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "commit": git_commit(),
    }
    payload.update(extra or {})
    payload.update({
        "config": cfg.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "shape_names": list(cfg.shape_names), "rig_id": cfg.rig_id,
    })
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_target(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | os.PathLike) -> tuple[Student, StudentConfig, dict[str, Any]]:
    """Load a checkpoint -> (model in eval mode, config, the other saved entries)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: checkpoint not found (train one with 'anytalk-rt train')")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise ModelError(f"{path}: not a readable student checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or "config" not in payload or "state_dict" not in payload:
        raise ModelError(f"{path}: not a student checkpoint (missing 'config'/'state_dict')")
    config = dict(payload["config"]) if isinstance(payload["config"], dict) else payload["config"]
    if isinstance(config, dict) and int(payload.get("version", 1)) < 2:
        # Version-1 students were trained without the smoothing stage: keep them as trained.
        config.setdefault("smooth_sigma_frames", 0.0)
    cfg = StudentConfig.from_dict(config)
    model = Student(cfg)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise ModelError(f"{path}: weights do not match its config ({str(exc).splitlines()[0]})") from exc
    model.eval()
    extra = {k: v for k, v in payload.items() if k not in ("config", "state_dict")}
    return model, cfg, extra
