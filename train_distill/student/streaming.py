"""The student as a streaming step with explicit, paired state (what the ONNX graph exports).

Fed the same audio chunk by chunk, plus the zeros that the engine's ``flush`` adds, it
produces exactly the frames of the offline :meth:`Student.forward
<anytalk_rt.train_distill.student.model.Student.forward>`.
"""
from __future__ import annotations

import torch
from torch import nn

from anytalk_rt.train_distill.student.model import Student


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
