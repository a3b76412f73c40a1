"""The AnyTalk_RT student: Audio2Feat (PCM -> talk-landmark features) + Feat2BS (features -> weights).

Design (streaming-exact by construction):

* **Front end inside the network.** Raw 16 kHz PCM is cut into frames of ``n_fft``
  samples every ``hop`` samples, a periodic Hann window and a real DFT are applied as
  fixed matrices, the power spectrum goes through librosa's (frozen) mel filterbank,
  then ``log`` and per-bin normalisation (:mod:`~anytalk_rt.train_distill.student.frontend`).
  *Causal framing:* analysis frame ``j`` covers the original samples
  ``[j*hop - (n_fft - hop), (j+1)*hop)``; samples before 0 are zeros.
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
``flush`` does), so :class:`~anytalk_rt.train_distill.student.streaming.StreamingStudent`
fed the same audio chunk by chunk, plus the same zeros, produces the same frames. The
configuration is :class:`~anytalk_rt.train_distill.student.config.StudentConfig`;
checkpoints are :mod:`~anytalk_rt.train_distill.student.checkpoint`.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from anytalk_rt.errors import ModelError
from anytalk_rt.landmarks import N_TALK
from anytalk_rt.train_distill.student.config import StudentConfig
from anytalk_rt.train_distill.student.frontend import FrontEnd


def weights_from_logits(logits: torch.Tensor, bound: float) -> torch.Tensor:
    """Feat2BS's output map: the sigmoid of the logits, soft-bounded to ``(-bound, bound)``
    first when ``bound`` > 0 (:attr:`StudentConfig.logit_bound`), so its gradient never vanishes."""
    if bound > 0:
        logits = bound * torch.tanh(logits / bound)
    return torch.sigmoid(logits)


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
        logits = nn.functional.conv1d(hid, l2.weight.unsqueeze(-1), l2.bias)
        weights = weights_from_logits(logits, self.cfg.logit_bound).transpose(1, 2)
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
