"""The noises of ``anytalk-rt bench noise``: made here, seeded, 16 kHz mono float32.

Every generator takes ``(seconds, rng)`` and returns samples in [-1, 1] at
:data:`~anytalk_rt.timebase.SAMPLE_RATE`; :func:`make_noise` scales the result to an
RMS level in dBFS with the silence gate's own meter
(:func:`anytalk_rt.runtime.postprocess.rms_db`: a full-scale sine reads -3 dBFS).

* ``keyboard`` — typing: key presses are 4-12 ms band-passed noise clicks with a
  quieter release ~70-110 ms later, at random intervals (exponential, mean 0.17 s,
  with pauses of 0.5-1.5 s between words).
* ``mouse`` — mouse clicks: a sharp 2-4 ms press and release ~80-140 ms apart,
  every 0.4-2 s; higher pitched and shorter than a key.
* ``fan`` — a desk fan: low-passed (600 Hz) noise plus a 50 Hz mains hum and its
  harmonics and a slowly wobbling blade tone near 120 Hz.
* ``breathing`` — breaths: 0.8-1.4 s bursts of 300-2500 Hz band-passed noise under a
  raised-sine envelope, inhale and exhale alternating, a breath every ~3-4.5 s.
* ``music`` — synthesised music: a I-V-vi-IV chord loop (additive tones with 6
  harmonics) at 100 bpm, a bass note, and kick / snare / hi-hat hits on the beat.
* ``game`` — game-like audio: explosions (low-passed noise, 1-2 s exponential decay
  with a sub-bass thump), square-wave beeps (440-1760 Hz, 60-200 ms) and laser
  sweeps (2000 -> 300 Hz in 150 ms).
* ``babble`` — several people talking: four TTS voices (one per engine available,
  then more voices of the first) each reading the project's generated sentences
  (:func:`~anytalk_rt.train_distill.teacher.speech.sentences.generate_sentences`),
  summed. Speech-like on purpose: alone it *should* move the mouth; the bench uses it
  under speech (case B) and reports it alone for information only.
* ``chorale`` — music a package ships: J. S. Bach's chorale BWV 66.6 from the score
  corpus of ``music21`` (``pip install music21``; docs/SOURCES.md), its four voices
  rendered here with additive tones at 90 bpm and looped. Left out of the default list
  with a note when music21 is not installed.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from anytalk_rt.timebase import SAMPLE_RATE

_SR = SAMPLE_RATE


def _bandpass(x: np.ndarray, lo: float | None, hi: float | None, order: int = 2) -> np.ndarray:
    """Butterworth band/low/high-pass (``lo``/``hi`` None = open side)."""
    from scipy.signal import butter, sosfilt

    if lo and hi:
        sos = butter(order, [lo, hi], btype="bandpass", fs=_SR, output="sos")
    elif hi:
        sos = butter(order, hi, btype="lowpass", fs=_SR, output="sos")
    else:
        sos = butter(order, lo, btype="highpass", fs=_SR, output="sos")
    return sosfilt(sos, x).astype(np.float32)


def _add(out: np.ndarray, at: int, sig: np.ndarray) -> None:
    """Mix ``sig`` into ``out`` from sample ``at`` (cut at the end)."""
    if at >= len(out):
        return
    n = min(len(sig), len(out) - at)
    out[at:at + n] += sig[:n]


def _click(rng: np.random.Generator, ms: float, lo: float, hi: float) -> np.ndarray:
    n = max(8, int(ms * _SR / 1000))
    env = np.exp(-np.arange(n) / (n / 5.0))
    return _bandpass(rng.standard_normal(n + 64), lo, hi)[64:] * env.astype(np.float32)


def keyboard(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Typing: press + release clicks at random intervals with pauses between words."""
    out = np.zeros(int(seconds * _SR), np.float32)
    t, in_word = 0.1, 0
    while t < seconds:
        amp = rng.uniform(0.4, 1.0)
        at = int(t * _SR)
        _add(out, at, amp * _click(rng, rng.uniform(4, 12), 1500, 6000))
        _add(out, at + int(rng.uniform(0.07, 0.11) * _SR), 0.4 * amp * _click(rng, 5, 2000, 7000))
        in_word += 1
        if in_word >= rng.integers(3, 9):
            t += rng.uniform(0.5, 1.5)
            in_word = 0
        else:
            t += rng.exponential(0.17) + 0.05
    return out


def mouse(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Mouse clicks: sharp press + release pairs every 0.4-2 s."""
    out = np.zeros(int(seconds * _SR), np.float32)
    t = 0.2
    while t < seconds:
        at = int(t * _SR)
        _add(out, at, _click(rng, rng.uniform(2, 4), 3000, 7500))
        _add(out, at + int(rng.uniform(0.08, 0.14) * _SR), 0.7 * _click(rng, 3, 3000, 7500))
        t += rng.uniform(0.4, 2.0)
    return out


def fan(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """A fan: low-passed noise, mains hum (50 Hz + harmonics) and a wobbling blade tone."""
    n = int(seconds * _SR)
    t = np.arange(n) / _SR
    air = _bandpass(rng.standard_normal(n), None, 600.0)
    air /= np.abs(air).max() + 1e-9
    hum = sum(a * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
              for f, a in ((50, 0.3), (100, 0.15), (150, 0.08)))
    blade = 0.1 * np.sin(2 * np.pi * 120 * t + 3 * np.sin(2 * np.pi * 0.3 * t))
    return (air + hum + blade).astype(np.float32)


def breathing(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Breaths: shaped band-passed noise bursts, inhale/exhale alternating."""
    out = np.zeros(int(seconds * _SR), np.float32)
    t, k = 0.3, 0
    while t < seconds:
        dur = rng.uniform(0.8, 1.4)
        m = int(dur * _SR)
        env = np.sin(np.pi * np.arange(m) / m) ** 2
        lo, hi = (300, 2500) if k % 2 == 0 else (250, 1800)  # exhale a little darker
        _add(out, int(t * _SR), _bandpass(rng.standard_normal(m), lo, hi) * env.astype(np.float32))
        t += dur + (rng.uniform(0.3, 0.8) if k % 2 == 0 else rng.uniform(1.2, 2.2))
        k += 1
    return out


def _tone(freq: float, n: int, harmonics: int = 6) -> np.ndarray:
    t = np.arange(n) / _SR
    sig = sum(np.sin(2 * np.pi * freq * h * t) / h for h in range(1, harmonics + 1))
    return (sig * np.exp(-t * 1.5)).astype(np.float32)


def music(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Chords (I-V-vi-IV in a random key) + bass + kick/snare/hi-hat at 100 bpm."""
    out = np.zeros(int(seconds * _SR), np.float32)
    beat = 60.0 / 100.0
    root = 220.0 * 2 ** (rng.integers(0, 12) / 12)
    chords = ((0, 4, 7), (7, 11, 14), (9, 12, 16), (5, 9, 12))
    bar = 4 * beat
    n_bar = int(bar * _SR)
    for b in range(math.ceil(seconds / bar)):
        ch = chords[b % 4]
        at = int(b * bar * _SR)
        for semi in ch:
            _add(out, at, 0.12 * _tone(root * 2 ** (semi / 12), n_bar))
        _add(out, at, 0.2 * _tone(root / 2 * 2 ** (ch[0] / 12), n_bar, 3))
    n_kick = int(0.25 * _SR)
    tk = np.arange(n_kick) / _SR
    kick = (np.sin(2 * np.pi * (50 * tk + 60 * (1 - np.exp(-tk * 30)) / 30)) * np.exp(-tk * 14)).astype(np.float32)
    for i in range(int(seconds / beat) + 1):
        at = int(i * beat * _SR)
        if i % 2 == 0:
            _add(out, at, 0.6 * kick)
        else:
            _add(out, at, 0.35 * _click(rng, 120, 200, 5000))  # snare
        _add(out, at + int(beat / 2 * _SR), 0.12 * _click(rng, 30, 6000, 7900))  # hi-hat
    return out


def game(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Explosions, square-wave beeps and laser sweeps at random times."""
    out = np.zeros(int(seconds * _SR), np.float32)
    t = 0.2
    while t < seconds:
        at = int(t * _SR)
        kind = rng.integers(0, 3)
        if kind == 0:  # explosion
            m = int(rng.uniform(1.0, 2.0) * _SR)
            tt = np.arange(m) / _SR
            boom = _bandpass(rng.standard_normal(m), None, 900.0) * np.exp(-tt * 3.0)
            thump = np.sin(2 * np.pi * 45 * tt) * np.exp(-tt * 6.0)
            _add(out, at, (boom / (np.abs(boom).max() + 1e-9) + 0.6 * thump).astype(np.float32))
        elif kind == 1:  # beep
            m = int(rng.uniform(0.06, 0.2) * _SR)
            f = rng.choice([440.0, 660.0, 880.0, 1320.0, 1760.0])
            _add(out, at, 0.3 * np.sign(np.sin(2 * np.pi * f * np.arange(m) / _SR)).astype(np.float32))
        else:  # laser sweep 2000 -> 300 Hz
            m = int(0.15 * _SR)
            f = np.geomspace(2000.0, 300.0, m)
            _add(out, at, (0.35 * np.sin(2 * np.pi * np.cumsum(f) / _SR)).astype(np.float32))
        t += rng.uniform(0.3, 1.5)
    return out


def babble(seconds: float, rng: np.random.Generator, talkers: int = 4) -> np.ndarray:
    """``talkers`` TTS voices reading generated sentences, summed (needs a TTS engine)."""
    from anytalk_rt.train_distill.teacher.speech.engines import available_engines
    from anytalk_rt.train_distill.teacher.speech.sentences import generate_sentences

    from anytalk_rt.errors import AnyTalkError

    engines = available_engines(quiet=True)
    if not engines:
        raise AnyTalkError("the babble noise needs a TTS engine (espeak-ng, flite, festival or piper); "
                           "install one or leave babble out of --noises")
    voices = [(e, e.voices()[0]) for e in engines]
    more = engines[0].voices()[1:]
    while len(voices) < talkers and more:
        voices.append((engines[0], more.pop(int(rng.integers(0, len(more))))))
    n = int(seconds * _SR)
    out = np.zeros(n, np.float32)
    texts = generate_sentences(4 * talkers + int(seconds), int(rng.integers(0, 2 ** 31)))
    k = 0
    for eng, voice in voices[:talkers]:
        track = np.zeros(n, np.float32)
        pos = int(rng.uniform(0, 0.5) * _SR)
        while pos < n:
            a = eng.synthesize(texts[k % len(texts)], voice).audio.astype(np.float32)
            k += 1
            a /= float(np.sqrt(np.mean(a * a))) + 1e-9  # every talker at one level
            _add(track, pos, a)
            pos += len(a) + int(rng.uniform(0.05, 0.3) * _SR)
        out += track
    return out


def chorale(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Bach's chorale BWV 66.6 (music21's corpus) rendered with additive tones, looped."""
    from music21 import corpus

    score = corpus.parse("bach/bwv66.6")
    beat = 60.0 / 90.0
    notes = [(float(n.offset) * beat, float(n.quarterLength) * beat, float(p.frequency))
             for n in score.flatten().notes for p in n.pitches]
    length = max(s + d for s, d, _ in notes)
    out = np.zeros(int(seconds * _SR), np.float32)
    start = -rng.uniform(0, length / 2)  # a seeded place in the piece
    while start < seconds:
        for s, d, f in notes:
            at = start + s
            if at + d > 0 and at < seconds:
                tone = 0.15 * _tone(f, int(d * _SR), 4)
                tone[-min(len(tone), 160):] *= np.linspace(1, 0, min(len(tone), 160), dtype=np.float32)
                if at < 0:
                    tone, at = tone[int(-at * _SR):], 0.0
                _add(out, int(at * _SR), tone)
        start += length + 0.5
    return out


def available(name: str) -> str | None:
    """Why noise ``name`` cannot be made here (None: it can)."""
    import importlib.util

    if name == "chorale" and importlib.util.find_spec("music21") is None:
        return "the chorale noise needs music21 (pip install music21)"
    return None


#: Noise name -> generator (see the module docstring).
NOISES: dict[str, Callable[[float, np.random.Generator], np.ndarray]] = {
    "keyboard": keyboard, "mouse": mouse, "fan": fan, "breathing": breathing,
    "music": music, "game": game, "babble": babble, "chorale": chorale,
}
#: Noises that are speech: the mouth may follow them, so case A reports them for information.
SPEECH_LIKE = ("babble",)


def scale_to_db(x: np.ndarray, level_db: float) -> np.ndarray:
    """``x`` scaled so its RMS is ``level_db`` dBFS (the gate's meter), peaks clipped to [-1, 1]."""
    x = np.asarray(x, np.float64)
    rms = math.sqrt(float(np.mean(x * x))) if x.size else 0.0
    if rms <= 0:
        return x.astype(np.float32)
    return np.clip(x * (10 ** (level_db / 20) / rms), -1.0, 1.0).astype(np.float32)


def make_noise(name: str, seconds: float, seed: int, cache: Path | None = None) -> np.ndarray:
    """Noise ``name`` (:data:`NOISES`), ``seconds`` long, unit RMS; ``cache``: folder that
    keeps it as ``<name>-<seconds>s-seed<seed>.npy`` (babble takes seconds of TTS)."""
    from anytalk_rt.errors import AnyTalkError

    if name not in NOISES:
        raise AnyTalkError(f"unknown noise {name!r}; choose from {', '.join(NOISES)}")
    why = available(name)
    if why:
        raise AnyTalkError(f"{why}, or leave {name} out of --noises/--under")
    path = cache / f"{name}-{seconds:g}s-seed{seed}.npy" if cache is not None else None
    if path is not None and path.is_file():
        return np.load(path)
    # One stream per noise so adding a noise never changes another's samples.
    rng = np.random.default_rng([seed, sorted(NOISES).index(name)])
    x = np.asarray(NOISES[name](seconds, rng), np.float64)
    rms = math.sqrt(float(np.mean(x * x))) or 1.0
    x = (x / rms).astype(np.float32)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npy")
        np.save(tmp, x)
        tmp.replace(path)
    return x
