"""Band-limited sample-rate conversion, offline and streaming, with identical output.

Method: rational polyphase FIR. The rate ratio is reduced with ``gcd`` to ``up/down``
(44100 -> 16000 is 160/441). Conceptually the input is zero-stuffed by ``up``, low-pass
filtered at the upsampled rate and kept every ``down``-th sample. The low-pass is a
Kaiser-windowed sinc designed for :data:`STOPBAND_DB` attenuation with

* passband edge ``0.90 * min(sr_in, sr_out) / 2`` (ripple well below 0.01 dB),
* stopband edge exactly the lower Nyquist ``min(sr_in, sr_out) / 2``, so anything the
  target rate cannot represent is removed before it can alias.

A *low-delay* design (``passband=LOW_DELAY_PASSBAND``, 0.75) keeps the same stopband
edge and attenuation with a 2.5x wider transition band, so the filter is 2.5x shorter
(48 kHz -> 16 kHz: 1.3 ms of look-ahead instead of 3.2 ms, 123 taps instead of 303);
the price is a passband that ends at 6 kHz instead of 7.2 kHz for a 16 kHz target.
The live runtime picks it only when a latency budget cannot be met otherwise
(:func:`anytalk_rt.runtime.live_plan.plan_live`).

Delay convention (the same for both paths): the filter is **zero-phase / centred**.
Output sample ``n`` is the band-limited signal at time ``n / sr_out`` seconds, exactly
aligned with input sample ``j`` at ``j / sr_in``; the signal is taken as zero before
the first and after the last input sample. The output has ``ceil(T * sr_out / sr_in)``
samples for ``T`` input samples.

:class:`StreamResampler` produces the same samples (to float rounding) whatever the
chunking: output ``n`` is released as soon as every input it depends on has arrived,
so the stream holds back :attr:`StreamResampler.latency_s` of signal (the filter's
half-length) until more input or :meth:`StreamResampler.flush` arrives.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

# scipy is imported only by the offline fast path (resample()): the streaming resampler
# of the live path needs numpy alone (scipy.signal costs ~75 MB of resident memory).

#: Designed stopband attenuation of the anti-aliasing / anti-imaging filter.
STOPBAND_DB = 80.0
#: Passband edge as a fraction of the lower of the two Nyquist frequencies.
PASSBAND_FRACTION = 0.90
#: Passband edge of the low-delay design (same stopband edge and attenuation).
LOW_DELAY_PASSBAND = 0.75
#: Named designs: ``"standard"`` and ``"low-delay"`` -> passband fraction.
PROFILES = {"standard": PASSBAND_FRACTION, "low-delay": LOW_DELAY_PASSBAND}
#: Above this ``up`` factor the polyphase table is not stored; taps are computed per output.
_MAX_TABLE_PHASES = 4096
_BLOCK = 8192  # outputs per vectorised block (bounds temporary memory)
#: Largest block matrix (:attr:`_Design.block`) kept for the streaming path, bytes.
_MAX_BLOCK_MATRIX_BYTES = 2 << 20


@dataclass(frozen=True)
class _Design:
    """A resampling filter: ratio, Kaiser parameters and (optionally) the polyphase table."""

    up: int
    down: int
    half: int  # filter half-length K in upsampled samples (taps at -K..K)
    cutoff: float  # -6 dB cut-off, cycles per upsampled sample
    beta: float
    ntaps: int  # Q: taps per output sample (per polyphase branch)
    table: np.ndarray | None  # (up, Q) float64, reversed taps: table[r, Q-1-m] = up * h(r - K + m*up)
    # Streaming helpers derived from ``table`` (None without one):
    # by_n[j] = table[phase of output n] for n % up == j (a block's rows are then slices);
    # poly[p] = table[0][p::down] (up == 1: the taps meeting inputs p, p+down, ... of a window).
    by_n: np.ndarray | None = None
    poly: tuple[np.ndarray, ...] | None = None
    # block (up > 1): (L, up) matrix whose column j holds by_n[j] at the rows of its
    # window, so the ``up`` outputs of period m (outputs m*up .. m*up+up-1) are
    # x[m*down + block_start : ... + L] @ block; block_start is relative to m*down.
    block: np.ndarray | None = None
    block_start: int = 0

    def kernel(self, k: np.ndarray) -> np.ndarray:
        """Filter value (times ``up``) at upsampled offsets ``k``; zero outside ``[-K, K]``."""
        k = np.asarray(k, dtype=np.float64)
        inside = np.abs(k) <= self.half
        ratio = np.where(inside, k / self.half, 0.0)
        win = np.i0(self.beta * np.sqrt(np.clip(1.0 - ratio * ratio, 0.0, None))) / np.i0(self.beta)
        h = 2.0 * self.cutoff * np.sinc(2.0 * self.cutoff * k) * win * self.up
        return np.where(inside, h, 0.0)

    def rows(self, phase: np.ndarray) -> np.ndarray:
        """Polyphase rows (len(phase), Q) for phases ``r`` in ``[0, up)``, taps reversed.

        Column ``q`` multiplies input ``hi(n) - (Q-1) + q`` (oldest first), so a row
        dotted with a contiguous input window gives one output sample.
        """
        if self.table is not None:
            return self.table[phase]
        m = np.arange(self.ntaps - 1, -1, -1, dtype=np.int64)
        return self.kernel(phase[:, None] - self.half + m[None, :] * self.up)


def ratio(sr_in: int, sr_out: int) -> tuple[int, int]:
    """Reduced ``(up, down)`` with ``sr_out / sr_in == up / down``."""
    g = math.gcd(int(sr_in), int(sr_out))
    return int(sr_out) // g, int(sr_in) // g


def _passband(passband: float | str) -> float:
    """A passband fraction from a number or a :data:`PROFILES` name."""
    if isinstance(passband, str):
        if passband not in PROFILES:
            raise ValueError(f"unknown resampler profile {passband!r} (use {', '.join(PROFILES)})")
        return PROFILES[passband]
    p = float(passband)
    if not 0.0 < p < 1.0:
        raise ValueError(f"resampler passband must be a fraction in (0, 1), got {passband!r}")
    return p


@lru_cache(maxsize=32)
def _design(sr_in: int, sr_out: int, passband: float = PASSBAND_FRACTION) -> _Design:
    up, down = ratio(sr_in, sr_out)
    nyq = min(sr_in, sr_out) / 2.0
    f_pass, f_stop = passband * nyq, nyq
    fs_up = float(sr_in) * up
    width = 2.0 * math.pi * (f_stop - f_pass) / fs_up  # transition, rad / upsampled sample
    a = STOPBAND_DB
    beta = 0.1102 * (a - 8.7) if a > 50 else 0.5842 * (a - 21) ** 0.4 + 0.07886 * (a - 21)
    half = max(1, int(math.ceil((a - 7.95) / (2.285 * width) / 2.0)))
    ntaps = 2 * half // up + 1  # most taps any phase r in [0, up) has within [-K, K]
    d = _Design(up, down, half, 0.5 * (f_pass + f_stop) / fs_up, beta, ntaps, None)
    if up <= _MAX_TABLE_PHASES:
        r = np.arange(up, dtype=np.int64)
        table = d.rows(r)
        by_n = poly = None
        if up == 1:
            poly = tuple(np.ascontiguousarray(table[0][p::down]) for p in range(min(down, ntaps)))
        else:
            by_n = np.ascontiguousarray(table[(r * down + half) % up])
            by_n.setflags(write=False)
        table.setflags(write=False)
        block, start = _block_matrix(up, down, half, ntaps, by_n) if by_n is not None else (None, 0)
        d = _Design(up, down, half, d.cutoff, beta, ntaps, table, by_n, poly, block, start)
    return d


def _block_matrix(up: int, down: int, half: int, ntaps: int, by_n: np.ndarray):
    """(block matrix, its first row's input offset) for :attr:`_Design.block`, or
    (None, 0) when it would exceed :data:`_MAX_BLOCK_MATRIX_BYTES`.

    Output ``n = m*up + j`` reads inputs ``m*down + hi_j - Q + 1 .. m*down + hi_j``
    with ``hi_j = (j*down + K) // up``: the same offsets in every period ``m``.
    """
    j = np.arange(up, dtype=np.int64)
    first = (j * down + half) // up - (ntaps - 1)
    start = int(first.min())
    rows = int(first.max()) - start + ntaps
    if rows * up * 8 > _MAX_BLOCK_MATRIX_BYTES:
        return None, 0
    m = np.zeros((rows, up), dtype=np.float64)
    for jj in range(up):
        o = int(first[jj]) - start
        m[o:o + ntaps, jj] = by_n[jj]
    m.setflags(write=False)
    return m, start


def _check_rate(sr: int, what: str) -> int:
    if int(sr) != sr or sr <= 0:
        raise ValueError(f"{what} sample rate must be a positive integer, got {sr!r}")
    return int(sr)


def output_length(n_in: int, sr_in: int, sr_out: int) -> int:
    """Number of output samples for ``n_in`` input samples: ``ceil(n_in * sr_out / sr_in)``."""
    up, down = ratio(sr_in, sr_out)
    return -(-int(n_in) * up // down)


def _block_outputs(d: _Design, x: np.ndarray, x_start: int, n0: int, n1: int) -> np.ndarray:
    """Outputs ``n0..n1-1`` from samples ``x`` whose first element is input index ``x_start``.

    ``x`` must cover input indices ``hi(n) - Q + 1 .. hi(n)`` for every requested ``n``,
    where ``hi(n) = (n*down + K) // up``.

    The mono streaming paths avoid materialising a (outputs x taps) window matrix (10 ms
    at 48 kHz would copy ~390 KB per call, which is what made them slow between sleeps
    in live capture): ``up == 1`` is a sum of ``down`` polyphase correlations, other
    ratios one matrix product per call (:func:`_period_outputs`), or, where that matrix
    would be too large, each output's taps as slices of :attr:`_Design.by_n`.
    """
    if n1 <= n0:
        return np.zeros((0,) + x.shape[1:], dtype=np.float64)
    if d.poly is not None and x.ndim == 1:
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = n1 - n0
        lo0 = (n0 * d.down + d.half) - (d.ntaps - 1) - x_start
        y = None
        for p, taps in enumerate(d.poly):  # y[n] = sum_p sum_r taps_p[r] x[lo0 + p + down*(n + r)]
            seg = x[lo0 + p::d.down][:n + len(taps) - 1]
            c = np.correlate(seg, taps, "valid")
            y = c if y is None else np.add(y, c, out=y)
        return y
    if d.block is not None and x.ndim == 1:
        return _period_outputs(d, x, x_start, n0, n1)
    n = np.arange(n0, n1, dtype=np.int64)
    t = n * d.down + d.half
    hi = t // d.up
    lo = hi - (d.ntaps - 1) - x_start  # first needed sample, relative to x
    if x.ndim == 1:  # as_strided directly: sliding_window_view's checks cost ~15 us a call
        x = np.ascontiguousarray(x)
        view = np.lib.stride_tricks.as_strided(
            x, (len(x) - d.ntaps + 1, d.ntaps), (x.strides[0], x.strides[0]), writeable=False)
    else:
        view = np.lib.stride_tricks.sliding_window_view(x, d.ntaps, axis=0)
    windows = view[lo]  # (B, [C,] Q)
    if d.by_n is not None and x.ndim == 1:
        # Rows of consecutive outputs are consecutive rows of by_n (wrapping every `up`).
        out = np.empty(n1 - n0, dtype=np.float64)
        a = n0
        while a < n1:
            j = a % d.up
            b = min(n1, a + d.up - j)
            out[a - n0:b - n0] = np.einsum("bq,bq->b", windows[a - n0:b - n0], d.by_n[j:j + b - a])
            a = b
        return out
    rows = d.rows(t - hi * d.up)
    if x.ndim == 1:
        return np.einsum("bq,bq->b", windows, rows)
    return np.einsum("bcq,bq->bc", windows, rows)


def _period_outputs(d: _Design, x: np.ndarray, x_start: int, n0: int, n1: int) -> np.ndarray:
    """Outputs ``n0..n1-1`` (mono, ``up > 1``) as one matrix product over whole periods.

    Every period ``m`` of ``up`` outputs is one row of overlapping input windows times
    :attr:`_Design.block`; the periods' edges past the requested outputs read zeros
    (their outputs are dropped). Instead of gathering a (outputs x taps) copy of the input
    windows it reads one fixed ~0.7 MB matrix (44.1 kHz -> 16 kHz, low-delay): a 50 ms
    call after a 50 ms sleep took 30% less time (low-delay) and 46% less (standard),
    measured side by side.
    """
    up, down, rows = d.up, d.down, d.block.shape[0]
    m0, m1 = n0 // up, -(-n1 // up)
    lo = m0 * down + d.block_start - x_start  # first input the periods read, relative to x
    hi = (m1 - 1) * down + d.block_start + rows - x_start  # one past the last
    if lo < 0 or hi > len(x):  # pad with zeros: only the dropped outputs read them
        xp = np.zeros(hi - min(lo, 0), dtype=np.float64)
        a, b = max(lo, 0), min(hi, len(x))
        xp[a - min(lo, 0):b - min(lo, 0)] = x[a:b]
        x, lo = xp, lo - min(lo, 0)
    else:
        x = np.ascontiguousarray(x, dtype=np.float64)
    step = x.strides[0]
    windows = np.lib.stride_tricks.as_strided(x[lo:], (m1 - m0, rows), (down * step, step), writeable=False)
    y = (windows @ d.block).reshape(-1)
    return y[n0 - m0 * up:n1 - m0 * up]


def resample(x: np.ndarray, sr_in: int, sr_out: int,
             passband: float | str = PASSBAND_FRACTION) -> np.ndarray:
    """Resample ``x`` (shape ``(T,)`` or ``(T, C)``) from ``sr_in`` to ``sr_out`` Hz.

    Zero-delay (centred) band-limited conversion, see the module docstring. ``passband``
    is the passband edge as a fraction of the lower Nyquist frequency, or a
    :data:`PROFILES` name (``"standard"``, ``"low-delay"``). Returns
    ``ceil(T * sr_out / sr_in)`` samples, float32 for float32 input, else float64.
    """
    sr_in, sr_out = _check_rate(sr_in, "input"), _check_rate(sr_out, "output")
    passband = _passband(passband)
    x = np.asarray(x)
    out_dtype = np.float32 if x.dtype == np.float32 else np.float64
    if x.ndim not in (1, 2):
        raise ValueError(f"resample expects (T,) or (T, C) samples, got shape {x.shape}")
    if sr_in == sr_out:
        return x.astype(out_dtype, copy=True)
    xf = x.astype(np.float64, copy=False)
    n_out = output_length(len(xf), sr_in, sr_out)
    if n_out == 0:
        return np.zeros((0,) + xf.shape[1:], dtype=out_dtype)
    d = _design(sr_in, sr_out, passband)
    if d.table is not None:
        from scipy.signal import upfirdn

        # Fast path: scipy's C polyphase. Pre-pad the filter so its centre falls on a
        # multiple of `down`, then drop that many whole outputs -> zero delay.
        lead = -(-d.half // d.down) * d.down
        h = d.kernel(np.arange(-lead, d.half + 1))
        y = upfirdn(h, xf, d.up, d.down, axis=0)[lead // d.down:]
        if len(y) < n_out:  # never expected; keeps the length contract regardless
            y = np.concatenate([y, np.zeros((n_out - len(y),) + y.shape[1:])])
        return y[:n_out].astype(out_dtype, copy=False)
    # Unusual ratios (huge `up`): same filter, taps computed per output block.
    pad_l = d.ntaps
    last_hi = ((n_out - 1) * d.down + d.half) // d.up
    pad_r = max(0, last_hi + 1 - len(xf))
    xp = np.pad(xf, [(pad_l, pad_r)] + [(0, 0)] * (xf.ndim - 1))
    y = np.concatenate([_block_outputs(d, xp, -pad_l, a, min(a + _BLOCK, n_out))
                        for a in range(0, n_out, _BLOCK)])
    return y.astype(out_dtype, copy=False)


class StreamResampler:
    """Chunk-invariant streaming version of :func:`resample` for mono audio.

    ``process(chunk)`` accepts any number of samples (including 0) and returns every
    output sample whose inputs are complete; ``flush()`` returns the rest (the signal
    is zero after the last input) and resets the stream for reuse. The concatenation
    of all returned arrays equals ``resample(whole_signal, sr_in, sr_out)`` to float
    rounding, whatever the chunk sizes (with the same ``passband``).
    """

    def __init__(self, sr_in: int, sr_out: int, passband: float | str = PASSBAND_FRACTION) -> None:
        self.sr_in = _check_rate(sr_in, "input")
        self.sr_out = _check_rate(sr_out, "output")
        self.passband = _passband(passband)
        self._identity = self.sr_in == self.sr_out
        if not self._identity:
            self._d = _design(self.sr_in, self.sr_out, self.passband)
        self.reset()

    @property
    def latency_s(self) -> float:
        """Worst-case signal held back by the filter look-ahead, in seconds."""
        if self._identity:
            return 0.0
        return (self._d.half / self._d.up + 1) / self.sr_in

    def inputs_needed(self, n_outputs: int) -> int:
        """Input samples still to feed before :meth:`process` can return ``n_outputs``
        more samples than it has so far (at least 1 when ``n_outputs >= 1``)."""
        if n_outputs <= 0:
            return 0
        if self._identity:
            return int(n_outputs)
        d = self._d
        target = self._n_out + int(n_outputs)
        # Output n is released once n*down + K < n_in*up (see process()).
        n_in = ((target - 1) * d.down + d.half) // d.up + 1
        return max(1, n_in - self._n_in)

    def reset(self) -> None:
        """Forget all input; the next sample is time zero again."""
        ntaps = 1 if self._identity else self._d.ntaps
        # Zeros stand in for the signal before time zero (input indices -Q .. -1). The
        # pending input lives at the front of one preallocated float64 store (_buf is a
        # view of its used part): a call copies its chunk in and moves the kept tail
        # down, with the same assignment routine the rest of the live loop uses, instead
        # of a float64 conversion and a concatenation (after a sleep each distinct numpy
        # routine costs 20-50 µs the first time).
        self._store = np.zeros(max(ntaps, 4096), dtype=np.float64)
        self._len = ntaps
        self._buf = self._store[:ntaps]
        self._buf_start = -ntaps
        self._n_in = 0
        self._n_out = 0

    def _emit_until(self, n_end: int) -> np.ndarray:
        d = self._d
        if n_end <= self._n_out:
            return np.zeros(0, dtype=np.float64)
        y = _block_outputs(d, self._buf, self._buf_start, self._n_out, n_end)
        self._n_out = n_end
        # Drop input no future output needs: keep from hi(n_out) - Q + 1 on.
        keep_from = (self._n_out * d.down + d.half) // d.up - (d.ntaps - 1)
        cut = min(max(0, keep_from - self._buf_start), self._len)
        if cut:
            keep = self._len - cut
            self._store[:keep] = self._store[cut:self._len]  # overlap-safe (numpy copies)
            self._len = keep
            self._buf = self._store[:keep]
            self._buf_start += cut
        return y

    def _append(self, x: np.ndarray) -> None:
        """Copy samples (any real dtype, converted to float64) after the pending input."""
        end = self._len + len(x)
        if end > len(self._store):
            grown = np.zeros(max(end, 2 * len(self._store)), dtype=np.float64)
            grown[:self._len] = self._store[:self._len]
            self._store = grown
        self._store[self._len:end] = x
        self._len = end
        self._buf = self._store[:end]

    def process(self, chunk: np.ndarray) -> np.ndarray:
        """Feed mono samples (any length); return the newly completed output (float64)."""
        if self._identity or type(chunk) is not np.ndarray or chunk.ndim != 1:
            chunk = np.asarray(chunk, dtype=np.float64).reshape(-1)
        self._n_in += len(chunk)
        if self._identity:
            return chunk.copy()
        if len(chunk):
            self._append(chunk)
        d = self._d
        # Output n is complete once input hi(n) = (n*down + K)//up has arrived:
        # n*down + K < n_in*up  <=>  n < (n_in*up - K) / down.
        avail = self._n_in * d.up - d.half
        n_ready = max(0, -(-avail // d.down))
        return self._emit_until(min(n_ready, output_length(self._n_in, self.sr_in, self.sr_out)))

    def flush(self) -> np.ndarray:
        """Return the remaining output (input is zero after the end) and reset."""
        if self._identity:
            self.reset()
            return np.zeros(0, dtype=np.float64)
        d = self._d
        n_total = output_length(self._n_in, self.sr_in, self.sr_out)
        if n_total > self._n_out:
            last_hi = ((n_total - 1) * d.down + d.half) // d.up
            need = last_hi + 1 - (self._buf_start + self._len)
            if need > 0:
                self._append(np.zeros(need))
        y = self._emit_until(n_total)
        self.reset()
        return y
