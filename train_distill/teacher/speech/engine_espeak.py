"""espeak-ng through its C API (ctypes): audio plus espeakEVENT_PHONEME timings.

The library keeps global state and is not thread-safe: one process uses it at a time
(build workers are processes) and calls in this process are serialised by a lock.

Reproducibility: the library carries synthesis state from one utterance to the next (the
same text and voice said twice in one process differs in length and samples, so a build's
audio depended on which clips a worker had spoken before), and breathy variants draw
noise from libc ``rand()``. Where ``os.fork`` exists each utterance is therefore spoken
in a forked child of the initialised, never-used library, with ``rand()`` seeded from the
text and voice: the result is a function of (text, voice) alone. Elsewhere it is spoken
in process and the utterance says it is not byte-reproducible.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import os
import pickle
import threading
from collections import Counter

import numpy as np

from anytalk_rt.train_distill.teacher.speech import phones as ph
from anytalk_rt.train_distill.teacher.speech.engine_base import (Engine, Utterance, Voice, finalize_phones,
                                                                  reproducibility, to_16k, voice_id)

_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INIT_PHONEME_EVENTS = 0x0001
_INIT_DONT_EXIT = 0x8000
_POS_CHARACTER = 1
_CHARS_UTF8 = 1
_ENDPAUSE = 0x1000
_EV_END_LIST, _EV_WORD, _EV_PHONEME = 0, 1, 7
_RATE, _PITCH, _RANGE = 1, 3, 4

ACCENTS = ("en-us", "en-gb", "en-gb-x-rp", "en-gb-scotland", "en-029", "en-us-nyc",
           "en-gb-x-gbclan", "en-gb-x-gbcwmd")
# Variants that do not sound like a human talking (robots, whisper, test voices).
_EXCLUDE = ("robo", "robot", "demonic", "whisper", "croak", "fast", "announcer", "tweaky")
# (rate wpm, pitch 0-99, range 0-99) cycled over voices so the set spreads rate and pitch.
_SETTINGS = [(175, 50, 50), (150, 38, 40), (205, 62, 60), (165, 70, 70), (190, 30, 35),
             (140, 55, 80), (220, 45, 50), (180, 65, 30), (160, 42, 60)]


class _EvId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint),
                ("text_position", ctypes.c_int), ("length", ctypes.c_int),
                ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                ("user_data", ctypes.c_void_p), ("id", _EvId)]


class _VoiceStruct(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char_p), ("languages", ctypes.c_char_p),
                ("identifier", ctypes.c_char_p), ("gender", ctypes.c_ubyte),
                ("age", ctypes.c_ubyte), ("variant", ctypes.c_ubyte), ("xx1", ctypes.c_ubyte),
                ("score", ctypes.c_int), ("spare", ctypes.c_void_p)]


#: Utterances are spoken in a forked child of the untouched library (see the module docstring).
FORK_ISOLATED = hasattr(os, "fork")
NOT_REPRODUCIBLE = ("" if FORK_ISOLATED else
                    "espeak-ng carries state between utterances and os.fork is missing here")


def _seed(*parts) -> int:
    """A 31-bit seed from the utterance's text and voice (stable across runs and machines)."""
    h = hashlib.sha256("\0".join(str(p) for p in parts).encode("utf-8")).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def _libc_srand(seed: int) -> None:
    """Seed libc ``rand()``, which espeak-ng's breath noise draws from (no-op without libc)."""
    try:
        ctypes.CDLL(None).srand(ctypes.c_uint(seed))
    except (OSError, AttributeError):  # pragma: no cover - no C library symbols here
        pass


_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int,
                             ctypes.POINTER(_Event))


class _Lib:
    """The initialised library, one per process."""

    _instance: "_Lib | None" = None
    _lock = threading.Lock()

    def __init__(self) -> None:
        name = ctypes.util.find_library("espeak-ng") or "libespeak-ng.so.1"
        lib = ctypes.CDLL(name)
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_Synth.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int,
                                     ctypes.c_uint, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_ListVoices.restype = ctypes.POINTER(ctypes.POINTER(_VoiceStruct))
        lib.espeak_ListVoices.argtypes = [ctypes.c_void_p]
        sr = lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, None,
                                   _INIT_PHONEME_EVENTS | _INIT_DONT_EXIT)
        if sr <= 0:
            raise OSError("espeak_Initialize failed (espeak-ng-data missing?)")
        self.lib, self.sample_rate = lib, sr
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[int, int, str, int, int]] = []
        self._cb = _CALLBACK(self._on_synth)  # keep a reference: C holds the pointer
        lib.espeak_SetSynthCallback(self._cb)

    @classmethod
    def get(cls) -> "_Lib":
        with cls._lock:
            if cls._instance is None:
                cls._instance = _Lib()
            return cls._instance

    def _on_synth(self, wav, n, events) -> int:
        if n > 0:
            self._chunks.append(np.ctypeslib.as_array(wav, (n,)).copy())
        i = 0
        while events[i].type != _EV_END_LIST:
            e = events[i]
            label = bytes(e.id.string).split(b"\0")[0].decode("latin1") if e.type == _EV_PHONEME else ""
            self._events.append((e.type, e.sample, label, e.text_position, e.length))
            i += 1
        return 0

    def list_voices(self, language: bytes | None) -> list[tuple[str, str, str, int]]:
        spec = None
        if language is not None:
            spec = _VoiceStruct()
            spec.languages = language
        arr = self.lib.espeak_ListVoices(ctypes.byref(spec) if spec is not None else None)
        out, i = [], 0
        while arr[i]:
            v = arr[i].contents
            out.append((v.name.decode(), (v.languages or b"\0\0")[1:].decode("latin1"),
                        v.identifier.decode(), int(v.gender)))
            i += 1
        return out

    def synth(self, text: str, spec: str, rate: int, pitch: int, rng: int):
        """(audio float32, events) for ``text``; from the pristine library state where possible."""
        with self._lock:
            if FORK_ISOLATED:
                return self._synth_forked(text, spec, rate, pitch, rng)
            return self._synth_here(text, spec, rate, pitch, rng)

    def _synth_forked(self, text: str, spec: str, rate: int, pitch: int, rng: int):
        # The parent never synthesises, so every child starts from the same state.
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: speak, send the result, exit without Python clean-up
            code = 0
            try:
                os.close(r)
                try:
                    res = ("ok", self._synth_here(text, spec, rate, pitch, rng))
                except (OSError, ValueError) as exc:  # sent back and raised in the parent
                    res = ("error", exc)
                with os.fdopen(w, "wb") as fh:
                    pickle.dump(res, fh, protocol=pickle.HIGHEST_PROTOCOL)
            except BaseException:  # noqa: BLE001 - the child must reach os._exit whatever happens
                code = 1
            finally:
                os._exit(code)
        os.close(w)
        with os.fdopen(r, "rb") as fh:
            data = fh.read()
        _, status = os.waitpid(pid, 0)
        if not data:
            raise OSError(f"espeak-ng failed on voice {spec!r} (child exit status {status})")
        kind, res = pickle.loads(data)
        if kind == "error":
            raise res
        return res

    def _synth_here(self, text: str, spec: str, rate: int, pitch: int, rng: int):
        _libc_srand(_seed(text, spec, rate, pitch, rng))
        if self.lib.espeak_SetVoiceByName(spec.encode()) != 0:
            raise ValueError(f"espeak-ng has no voice {spec!r}")
        self.lib.espeak_SetParameter(_RATE, int(rate), 0)
        self.lib.espeak_SetParameter(_PITCH, int(pitch), 0)
        self.lib.espeak_SetParameter(_RANGE, int(rng), 0)
        self._chunks, self._events = [], []
        data = text.encode("utf-8")
        self.lib.espeak_Synth(data, len(data) + 1, 0, _POS_CHARACTER, 0,
                              _CHARS_UTF8 | _ENDPAUSE, None, None)
        self.lib.espeak_Synchronize()
        audio = (np.concatenate(self._chunks) if self._chunks
                 else np.zeros(0, np.int16)).astype(np.float32) / 32768.0
        return audio, list(self._events)


class EspeakEngine(Engine):
    """espeak-ng formant synthesis: 8 English accents x ~80 voice variants."""

    name = "espeak"

    def __init__(self) -> None:
        self._reason = ""
        self._voices: list[Voice] | None = None

    def available(self) -> bool:
        try:
            _Lib.get()
        except OSError as exc:
            self._reason = f"libespeak-ng.so.1 not loadable ({exc}); apt-get install espeak-ng"
            return False
        return True

    def voices(self) -> list[Voice]:
        if self._voices is not None:
            return self._voices
        lib = _Lib.get()
        # SetVoiceByName wants the voice file ("gmw/en"), not always the language code.
        files = {lang: ident for _, lang, ident, _ in lib.list_voices(None)}
        accents = [a for a in ACCENTS if a in files]
        variants = [("", 1)]
        for name, _, ident, gender in lib.list_voices(b"variant"):
            key = ident.split("/", 1)[-1]
            if not any(x in (name + key).lower() for x in _EXCLUDE):
                variants.append((key, gender))
        out, k = [], 0
        for var, gender in variants:
            for acc in accents:
                rate, pitch, rng = _SETTINGS[k % len(_SETTINGS)]
                k += 1
                label = acc + (f"+{var}" if var else "")
                spec = files[acc] + (f"+{var}" if var else "")
                settings = {"voice": spec, "rate": rate, "pitch": pitch, "range": rng}
                speaker = f"espeak:{label}"
                out.append(Voice(voice_id("espeak", label, {"rate": rate, "pitch": pitch, "range": rng}),
                                 "espeak", speaker, {1: "male", 2: "female"}.get(gender), settings))
        self._voices = out
        return out

    def synthesize(self, text: str, voice: Voice | None = None) -> Utterance:
        voice = voice or self.default_voice()
        s = voice.settings
        lib = _Lib.get()
        raw, events = lib.synth(text, s.get("voice", "en-us"), s.get("rate", 175),
                                s.get("pitch", 50), s.get("range", 50))
        sr = lib.sample_rate
        n = len(raw)
        marks = [(min(max(smp, 0), n), lab) for typ, smp, lab, _, _ in events if typ == _EV_PHONEME]
        segs = []
        for (s0, lab), (s1, _) in zip(marks, marks[1:] + [(n, "")]):
            if s1 > s0:
                segs.append((lab, s0 / sr, s1 / sr))
        words = []
        wev = [(smp, pos, ln) for typ, smp, _, pos, ln in events if typ == _EV_WORD]
        for (s0, pos, ln), nxt in zip(wev, wev[1:] + [(n, 0, 0)]):
            words.append((text[pos - 1:pos - 1 + ln], s0 / sr, nxt[0] / sr))
        unknown: Counter = Counter()
        phones = ph.map_segments("espeak", segs, unknown)
        audio16 = to_16k(raw, sr)
        duration = len(audio16) / 16000
        return Utterance(audio=audio16, phones=finalize_phones(phones, duration),
                         engine=self.name, voice=voice, speaker=voice.speaker, text=text,
                         words=words,
                         meta={"source_sample_rate": sr, "raw_symbols": [t for t, _, _ in segs],
                               "unknown_symbols": dict(unknown), **reproducibility(NOT_REPRODUCIBLE)})
