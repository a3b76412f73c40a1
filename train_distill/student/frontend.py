"""The student's fixed front end: causal PCM frames -> Hann window -> real DFT -> mel -> log.

Analysis frame ``j`` covers the original samples ``[j*hop - (n_fft - hop), (j+1)*hop)``;
samples before 0 are zeros. The window and the DFT are fixed matrices (:func:`dft_plan`),
the power spectrum goes through librosa's (frozen, saved) mel filterbank, then ``log``; the
per-band normalisation is folded into the body's input projection
(:meth:`~anytalk_rt.train_distill.student.model.Student.project_in`).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from anytalk_rt.errors import ModelError
from anytalk_rt.train_distill.student.config import StudentConfig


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
        :func:`~.audio_fx.warp_positions`; that interpolation is folded into the filterbank,
        so a warped log-mel costs the same as a plain one. A factor of 1 gives the
        unwarped filterbank exactly.
        """
        from anytalk_rt.train_distill.student.audio_fx import warp_positions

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
