"""Audio reading: every format libsndfile offers decodes to the same 16 kHz mono signal;
every kind of bad file gives a one-line AudioError naming the file."""
from __future__ import annotations

import os

import numpy as np
import pytest
import soundfile as sf

from anytalk_rt.errors import AudioError
from anytalk_rt.runtime.audio_io import list_audio_files, load_mono_16k, read_audio, to_mono
from anytalk_rt.runtime.resample import resample
from fixtures_audio import snr_db, write_variant

# (file ending, soundfile format, subtype, sample rate, channels, minimum SNR in dB)
VARIANTS = [
    ("wav", "WAV", "PCM_U8", 8000, 1, 24),
    ("wav", "WAV", "PCM_16", 11025, 1, 65),
    ("wav", "WAV", "PCM_16", 16000, 2, 65),
    ("wav", "WAV", "PCM_24", 22050, 2, 100),
    ("wav", "WAV", "PCM_32", 32000, 1, 100),
    ("wav", "WAV", "FLOAT", 44100, 2, 100),
    ("wav", "WAV", "DOUBLE", 48000, 6, 100),
    ("wav", "WAV", "PCM_16", 96000, 4, 65),
    ("wav", "WAV", "PCM_64", 22050, 1, 100),  # libsndfile refuses it: scipy fallback
    ("flac", "FLAC", "PCM_16", 44100, 2, 65),
    ("flac", "FLAC", "PCM_24", 96000, 1, 100),
    # Lossy codecs: the SNR bound still proves sample-accurate alignment (no codec delay).
    ("ogg", "OGG", "VORBIS", 44100, 2, 15),
    ("ogg", "OGG", "OPUS", 48000, 1, 14),
    ("mp3", "MP3", "MPEG_LAYER_III", 44100, 1, 20),
]


def _available(fmt: str, subtype: str) -> bool:
    if subtype == "PCM_64":
        return True
    return fmt in sf.available_formats() and subtype in sf.available_subtypes(fmt)


@pytest.mark.parametrize("ext,fmt,subtype,sr,channels,min_snr", VARIANTS,
                         ids=[f"{v[2]}-{v[3]}-{v[4]}ch" for v in VARIANTS])
def test_formats_decode_to_16k_mono_reference(tmp_path, speech_audio, ext, fmt, subtype, sr,
                                              channels, min_snr):
    if not _available(fmt, subtype):
        pytest.skip(f"libsndfile here cannot write {fmt}/{subtype}")
    x, sr_x = speech_audio
    path = tmp_path / f"speech_{subtype}_{sr}.{ext}"
    mono = write_variant(path, x, sr_x, sr=sr, channels=channels, subtype=subtype, fmt=fmt)
    data, got_sr = read_audio(path)
    assert got_sr == sr and data.dtype == np.float32 and data.shape[1] == channels
    assert np.all(np.abs(data) <= 1.0)
    got = load_mono_16k(path)
    ref = resample(mono, sr, 16000)  # the same audio at 16 kHz mono, never quantised
    assert got.dtype == np.float32 and got.ndim == 1
    assert abs(len(got) - len(ref)) <= 1
    assert snr_db(ref, got) >= min_snr, snr_db(ref, got)


def test_low_rate_variant_matches_direct_16k_in_its_band(tmp_path, speech_audio):
    """An 8 kHz file and the 22.05 kHz original agree below 3.6 kHz after conversion."""
    x, sr_x = speech_audio
    write_variant(tmp_path / "a.wav", x, sr_x, sr=8000, subtype="PCM_16")
    low = load_mono_16k(tmp_path / "a.wav")
    direct = resample(x, sr_x, 16000)
    n = min(len(low), len(direct))
    band = lambda v: resample(resample(v[:n], 16000, 7000), 7000, 16000)  # keep < 3.15 kHz
    assert snr_db(band(direct), band(low)) >= 35


def test_to_mono_is_mean_of_channels():
    x = np.array([[1.0, 0.0, -0.5], [0.25, 0.25, 0.25]], dtype=np.float32)
    np.testing.assert_allclose(to_mono(x), [1 / 6, 0.25], rtol=1e-6)
    np.testing.assert_array_equal(to_mono(np.array([0.1, 0.2], np.float32)), np.array([0.1, 0.2], np.float32))
    with pytest.raises(ValueError):
        to_mono(np.zeros((2, 2, 2)))


def _good_wav_bytes(tmp_path) -> bytes:
    p = tmp_path / "good.wav"
    sf.write(str(p), 0.1 * np.sin(np.arange(16000) / 7.0), 16000, subtype="PCM_16")
    return p.read_bytes()


def _bad_files(tmp_path) -> dict[str, tuple[bytes, str]]:
    """name -> (content, phrase the message must contain)."""
    good = _good_wav_bytes(tmp_path)
    flac = tmp_path / "good.flac"
    sf.write(str(flac), np.zeros(16000), 16000)
    return {
        "empty.wav": (b"", "empty"),
        "trunc_header.wav": (good[:30], "truncated"),
        "trunc_data.wav": (good[:5000], "truncated"),
        "header_only.wav": (good[:44], "truncated"),
        "trunc.flac": (flac.read_bytes()[:40], "truncated"),
        "notes.wav": (b"this is not audio at all\n" * 20, "text"),
        "image.wav": (b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4, "PNG"),
        "noise.ogg": (np.random.default_rng(0).bytes(3000), "not a recognised audio format"),
    }


@pytest.mark.parametrize("name", ["empty.wav", "trunc_header.wav", "trunc_data.wav", "header_only.wav",
                                  "trunc.flac", "notes.wav", "image.wav", "noise.ogg"])
def test_bad_files_raise_one_line_audio_error_naming_file(tmp_path, name):
    content, phrase = _bad_files(tmp_path)[name]
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(AudioError) as exc:
        read_audio(p)
    msg = str(exc.value)
    assert name in msg and phrase.lower() in msg.lower() and "\n" not in msg, msg


def test_missing_folder_zero_length_nan_and_rate_errors(tmp_path):
    with pytest.raises(AudioError, match="nope.wav: file not found"):
        read_audio(tmp_path / "nope.wav")
    with pytest.raises(AudioError, match="is a folder"):
        read_audio(tmp_path)
    sf.write(str(tmp_path / "zero.wav"), np.zeros((0, 1)), 16000)
    with pytest.raises(AudioError, match=r"zero\.wav: contains no audio samples"):
        read_audio(tmp_path / "zero.wav")
    x = np.zeros(1000, np.float32)
    x[[3, 10, 500]] = np.nan
    x[7] = np.inf
    sf.write(str(tmp_path / "nan.wav"), x, 16000, subtype="FLOAT")
    with pytest.raises(AudioError, match=r"nan\.wav: 4 of 1000 samples are NaN or infinite"):
        read_audio(tmp_path / "nan.wav")
    for sr in (4000, 384000):
        sf.write(str(tmp_path / f"r{sr}.wav"), np.zeros(800), sr)
        with pytest.raises(AudioError, match=rf"r{sr}\.wav: sample rate {sr} Hz is outside"):
            read_audio(tmp_path / f"r{sr}.wav")


def test_streaming_placeholder_sizes_are_not_truncation(tmp_path):
    """Recorders that never finalise write 0xFFFFFFFF as the data size; the audio is fine."""
    raw = bytearray(_good_wav_bytes(tmp_path))
    i = raw.index(b"data")
    raw[i + 4:i + 8] = b"\xff\xff\xff\xff"
    raw[4:8] = b"\xff\xff\xff\xff"
    p = tmp_path / "stream.wav"
    p.write_bytes(bytes(raw))
    data, sr = read_audio(p)
    assert sr == 16000 and len(data) == 16000


def test_list_audio_files_sorted_and_filtered(tmp_path):
    for n in ("b.wav", "a.FLAC", "c.ogg", "notes.txt", ".hidden.wav"):
        (tmp_path / n).write_bytes(b"x")
    (tmp_path / "sub.wav").mkdir()
    assert [p.name for p in list_audio_files(tmp_path)] == ["a.FLAC", "b.wav", "c.ogg"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root can read files without permission")
def test_unreadable_file(tmp_path):
    p = tmp_path / "locked.wav"
    p.write_bytes(_good_wav_bytes(tmp_path))
    p.chmod(0)
    with pytest.raises(AudioError, match="locked.wav: cannot be read"):
        read_audio(p)
