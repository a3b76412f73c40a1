"""Resampler: chunk invariance, zero delay, anti-aliasing, passband flatness, cost."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from anytalk_rt.runtime import resample as rs
from anytalk_rt.runtime.resample import StreamResampler, output_length, ratio, resample

RATES = (8000, 11025, 22050, 32000, 44100, 48000, 96000)
PAIRS = [(r, 16000) for r in RATES] + [(16000, r) for r in RATES if r != 16000]


def _stream(x: np.ndarray, sr_in: int, sr_out: int, sizes: list[int]) -> np.ndarray:
    s = StreamResampler(sr_in, sr_out)
    out, i, k = [], 0, 0
    while i < len(x):
        n = sizes[k % len(sizes)]
        out.append(s.process(x[i:i + n]))
        i, k = i + n, k + 1
    out.append(s.flush())
    return np.concatenate(out)


def _tone_level_db(y: np.ndarray, sr: int, f: float) -> float:
    """Amplitude (dB re 1) of the component at ``f`` by least-squares fit, ends trimmed."""
    y = y[len(y) // 8: -len(y) // 8]
    t = np.arange(len(y)) / sr
    basis = np.stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return float(20 * np.log10(np.hypot(*coef) + 1e-30))


def _rms_db(y: np.ndarray) -> float:
    y = y[len(y) // 8: -len(y) // 8]
    return float(20 * np.log10(np.sqrt(2) * np.std(y) + 1e-30))


def test_ratio_reduced_by_gcd():
    assert ratio(44100, 16000) == (160, 441)
    assert ratio(48000, 16000) == (1, 3)
    assert ratio(8000, 16000) == (2, 1)
    assert output_length(44100, 44100, 16000) == 16000
    assert output_length(1, 44100, 16000) == 1


@pytest.mark.parametrize("sr_in,sr_out", PAIRS)
def test_stream_equals_offline_random_chunks(sr_in, sr_out):
    rng = np.random.default_rng(sr_in * 7 + sr_out)
    x = rng.standard_normal(int(sr_in * 0.7)).astype(np.float32)
    ref = resample(x, sr_in, sr_out)
    assert len(ref) == output_length(len(x), sr_in, sr_out)
    sizes = [int(v) for v in rng.integers(1, 16001, 64)]
    got = _stream(x, sr_in, sr_out, sizes)
    assert got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= 1e-6


@pytest.mark.parametrize("sizes", [[1], [1, 2, 3, 5, 7], [160], [441, 0, 13, 0]])
def test_stream_tiny_and_empty_chunks(sizes):
    rng = np.random.default_rng(3)
    x = rng.standard_normal(3000)
    for sr_in, sr_out in ((44100, 16000), (16000, 48000), (11025, 16000)):
        s = StreamResampler(sr_in, sr_out)
        parts, i, k = [], 0, 0
        while i < len(x):  # zero-size entries feed empty chunks
            n = sizes[k % len(sizes)]
            parts.append(s.process(x[i:i + n]))
            i, k = i + n, k + 1
        got = np.concatenate(parts + [s.flush()])
        np.testing.assert_allclose(got, resample(x, sr_in, sr_out), atol=1e-9)


def test_stream_reusable_after_flush_and_latency_bound():
    rng = np.random.default_rng(4)
    x = rng.standard_normal(4800)
    s = StreamResampler(48000, 16000)
    first = np.concatenate([s.process(x), s.flush()])
    second = np.concatenate([s.process(x), s.flush()])
    np.testing.assert_array_equal(first, second)
    # Output held back never exceeds the documented latency.
    for sr_in, sr_out in PAIRS:
        s = StreamResampler(sr_in, sr_out)
        n_in = sr_in // 5
        got = len(s.process(np.zeros(n_in)))
        expected_min = int(np.floor((n_in / sr_in - s.latency_s) * sr_out))
        assert got >= expected_min, (sr_in, sr_out, got, expected_min)
        assert s.latency_s < 0.012


@pytest.mark.parametrize("sr_in,sr_out", PAIRS)
def test_passband_flat_and_zero_delay(sr_in, sr_out):
    nyq = min(sr_in, sr_out) / 2
    n = sr_in // 2
    t = np.arange(n) / sr_in
    for frac in (0.05, 0.3, 0.6, 0.85):
        f = frac * nyq
        y = resample(np.sin(2 * np.pi * f * t), sr_in, sr_out)
        assert abs(_tone_level_db(y, sr_out, f)) < 0.01, (f, _tone_level_db(y, sr_out, f))
        # Zero delay: output sample n is the signal at n / sr_out.
        expect = np.sin(2 * np.pi * f * np.arange(len(y)) / sr_out)
        mid = slice(len(y) // 8, -len(y) // 8)
        assert np.max(np.abs(y[mid] - expect[mid])) < 2e-3


@pytest.mark.parametrize("sr_in", [22050, 32000, 44100, 48000, 96000])
def test_downsampling_rejects_aliases(sr_in):
    """Tones the 16 kHz output cannot represent are removed (>= 60 dB), not folded back."""
    t = np.arange(sr_in // 2) / sr_in
    for f in (8000 * 1.01, 8700.0, 10000.0, 0.95 * sr_in / 2):
        y = resample(np.sin(2 * np.pi * f * t), sr_in, 16000)
        assert _rms_db(y) <= -60.0, (f, _rms_db(y))


@pytest.mark.parametrize("sr_out", [22050, 32000, 44100, 48000, 96000])
def test_upsampling_rejects_images(sr_out):
    """Upsampling 16 kHz: the images of an in-band tone above 8 kHz are >= 60 dB down."""
    f = 5000.0
    t = np.arange(8000) / 16000
    y = resample(np.sin(2 * np.pi * f * t), 16000, sr_out)
    assert abs(_tone_level_db(y, sr_out, f)) < 0.01
    seg = y[len(y) // 8: -len(y) // 8]
    spec = np.abs(np.fft.rfft(seg * np.blackman(len(seg))))
    freqs = np.fft.rfftfreq(len(seg), 1 / sr_out)
    peak = spec.max()
    above = spec[freqs > 8000]
    assert 20 * np.log10(above.max() / peak) <= -60.0


def test_multichannel_equals_per_channel_and_identity():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((2000, 3))
    y = resample(x, 44100, 16000)
    for c in range(3):
        np.testing.assert_allclose(y[:, c], resample(x[:, c], 44100, 16000), atol=1e-12)
    np.testing.assert_array_equal(resample(x, 16000, 16000), x)
    assert resample(np.zeros(0), 48000, 16000).shape == (0,)
    assert resample(x.astype(np.float32), 48000, 16000).dtype == np.float32
    s = StreamResampler(16000, 16000)
    np.testing.assert_array_equal(np.concatenate([s.process(x[:7, 0]), s.process(x[7:, 0]),
                                                  s.flush()]), x[:, 0])


def test_rejects_bad_rates():
    with pytest.raises(ValueError):
        resample(np.zeros(10), 0, 16000)
    with pytest.raises(ValueError):
        StreamResampler(44100.5, 16000)


def test_unusual_ratio_without_table_matches_stream_and_tables():
    """Rates with a huge reduced ``up`` use per-output taps; same filter, same results."""
    sr_in, sr_out = 16001, 16000  # up = 16000: no stored table
    assert rs._design(sr_in, sr_out).table is None
    rng = np.random.default_rng(6)
    x = rng.standard_normal(4000)
    ref = resample(x, sr_in, sr_out)
    got = _stream(x, sr_in, sr_out, [997, 1, 3001])
    np.testing.assert_allclose(got, ref, atol=1e-9)
    t = np.arange(sr_in // 2) / sr_in
    assert abs(_tone_level_db(resample(np.sin(2 * np.pi * 3000 * t), sr_in, sr_out), sr_out, 3000)) < 0.01
    # The table-free code path computes exactly the table's taps for an ordinary ratio.
    d = rs._design(44100, 16000)
    phases = np.arange(d.up)
    np.testing.assert_allclose(dataclasses.replace(d, table=None).rows(phases), d.table, atol=1e-15)


# ---------------------------------------------------------------- low-delay design
LOW_PAIRS = [(48000, 16000), (44100, 16000), (32000, 16000), (22050, 16000), (8000, 16000), (16000, 48000)]


@pytest.mark.parametrize("sr_in,sr_out", LOW_PAIRS)
def test_low_delay_design_is_a_proper_lowpass(sr_in, sr_out):
    """Flat passband up to 75% of the lower Nyquist, zero delay, aliases/images removed."""
    nyq = min(sr_in, sr_out) / 2
    t = np.arange(sr_in // 2) / sr_in
    for frac in (0.05, 0.4, 0.7, 0.75):
        f = frac * nyq
        y = resample(np.sin(2 * np.pi * f * t), sr_in, sr_out, passband="low-delay")
        assert abs(_tone_level_db(y, sr_out, f)) < 0.01, (f, _tone_level_db(y, sr_out, f))
        expect = np.sin(2 * np.pi * f * np.arange(len(y)) / sr_out)
        mid = slice(len(y) // 8, -len(y) // 8)
        assert np.max(np.abs(y[mid] - expect[mid])) < 2e-3
    if sr_in > sr_out:  # tones above the target's Nyquist must not fold back
        for f in (nyq * 1.01, nyq * 1.2, 0.95 * sr_in / 2):
            y = resample(np.sin(2 * np.pi * f * t), sr_in, sr_out, passband="low-delay")
            assert _rms_db(y) <= -60.0, (f, _rms_db(y))
    else:  # images of an in-band tone above the input's Nyquist are removed
        y = resample(np.sin(2 * np.pi * 0.5 * nyq * t), sr_in, sr_out, passband="low-delay")
        seg = y[len(y) // 8: -len(y) // 8]
        spec = np.abs(np.fft.rfft(seg * np.blackman(len(seg))))
        freqs = np.fft.rfftfreq(len(seg), 1 / sr_out)
        assert 20 * np.log10(spec[freqs > nyq].max() / spec.max()) <= -60.0


@pytest.mark.parametrize("sr_in,sr_out", LOW_PAIRS)
def test_low_delay_stream_equals_offline_and_is_shorter(sr_in, sr_out):
    rng = np.random.default_rng(sr_in + 1)
    x = rng.standard_normal(int(sr_in * 0.4))
    s = StreamResampler(sr_in, sr_out, passband="low-delay")
    parts, i = [], 0
    for n in [int(v) for v in rng.integers(1, 2000, 400)]:
        parts.append(s.process(x[i:i + n]))
        i += n
        if i >= len(x):
            break
    got = np.concatenate(parts + [s.flush()])
    np.testing.assert_allclose(got, resample(x, sr_in, sr_out, passband="low-delay"), atol=1e-9)
    std = StreamResampler(sr_in, sr_out)
    assert s.latency_s < 0.5 * std.latency_s


def test_low_delay_48k_latency_and_bad_passbands():
    assert StreamResampler(48000, 16000, passband="low-delay").latency_s * 1000 < 1.5
    assert StreamResampler(48000, 16000).latency_s * 1000 < 3.5
    for bad in (0.0, 1.0, 1.5, "fast"):
        with pytest.raises(ValueError):
            StreamResampler(48000, 16000, passband=bad)


@pytest.mark.parametrize("sr_in,sr_out", [(48000, 16000), (44100, 16000), (8000, 16000), (16000, 16000)])
def test_inputs_needed_is_exact(sr_in, sr_out):
    """Feeding inputs_needed(n) samples releases >= n outputs; one sample less releases < n."""
    rng = np.random.default_rng(9)
    for warm in (0, 1, 480, 1013):
        for want in (1, 160, 320):
            a, b = StreamResampler(sr_in, sr_out), StreamResampler(sr_in, sr_out)
            x = rng.standard_normal(warm + 10 * sr_in // 100)
            a.process(x[:warm])
            b.process(x[:warm])
            need = a.inputs_needed(want)
            assert need >= 1
            assert len(a.process(x[warm:warm + need])) >= want
            assert len(b.process(x[warm:warm + need - 1])) < want
