"""Input level normaliser: a slow, causal, boost-only gain in front of the model.

The student was trained on TTS speech whose speech RMS (over the aligned phones) has a
median of about -19 dBFS (measured on 208 clips of three phonetic teacher sets:
-19.5, -18.9 and -23.6 dBFS medians), with a random gain of -20..+6 dB in augmentation
(``train_distill/student/augment.py``). Quiet microphones (speech around -42 dBFS) sit
below most of what it saw, and it closes and opens the mouth less there. This stage
brings speech up towards :data:`TARGET_DB`:

* the gain is measured per 10 ms hop (:data:`anytalk_rt.timebase.FRAME_S` of the input's
  own rate) on **speech-like** hops only: above :data:`MIN_SPEECH_DB` and at least
  :data:`FLOOR_MARGIN_DB` above a noise-floor tracker (on the level smoothed over
  :data:`FLOOR_SMOOTH_S`; falls at once, rises slowly), so steady fan noise or room tone
  alone never raises the gain, and the gain never lifts that floor above the gate's close
  level (:data:`FLOOR_CEILING_DB`: continuous music stays as it is);
* the speech level is the power mean of those hops (a plain mean over the first
  :data:`WARMUP_HOPS`, then a one-pole average of :data:`AVERAGE_S`);
* the gain is bounded to 0..:data:`MAX_GAIN_DB` (it never attenuates), rises at most
  :data:`RISE_DB_PER_S` and is held so that the recent peak stays below
  :data:`PEAK_LIMIT` (no clipping added);
* it is fully causal: the gain applied to a hop is decided from the hops before it, so
  there is no lookahead and the output is the same whatever the block size.

The silence gate of :class:`~anytalk_rt.runtime.postprocess.PostChain` keeps reading the
raw input: the callers meter the audio before this stage.
"""
from __future__ import annotations

import math

import numpy as np

from anytalk_rt.runtime.post_options import GATE_CLOSE_DB, GATE_OPEN_DB
from anytalk_rt.timebase import FRAME_S

TARGET_DB = -19.0  #: speech RMS of the training teacher sets (median), dBFS
MAX_GAIN_DB = 24.0  #: most boost, dB (-42 dBFS speech -> -18 dBFS)
MIN_SPEECH_DB = GATE_OPEN_DB  #: a hop quieter than the gate's open level never counts as speech
#: The gain never lifts the noise floor above the gate's close level (continuous sound --
#: music, babble, a fan -- has a high floor and stays as it is; speech in a quiet room has pauses).
FLOOR_CEILING_DB = GATE_CLOSE_DB
FLOOR_MARGIN_DB = 12.0  #: a speech-like hop is this far above the noise floor, dB
FLOOR_RISE_DB_PER_S = 3.0  #: the noise-floor tracker's upward drift (it falls at once)
FLOOR_SMOOTH_S = 0.05  #: the floor tracker follows the level averaged over this long (brief dips
#: inside continuous sound such as babble do not pull it down; pauses in speech do)
WARMUP_HOPS = 30  #: speech hops averaged plainly before the slow average takes over
AVERAGE_S = 3.0  #: time constant of the speech power average, s (speech hops only)
RISE_DB_PER_S = 30.0  #: fastest gain increase (slow release), dB/s
PEAK_LIMIT = 0.9  #: the gain keeps the recent peak (decaying 20 dB/s) below this
PEAK_DECAY_DB_PER_S = 20.0


class LevelNormaliser:
    """Streaming boost-only gain; :meth:`process` blocks of mono float32 in order.

    Args:
        sample_rate: the audio's rate, Hz (the measurement hop is 10 ms of it).
        target_db: speech RMS to bring speech up to, dBFS.
        max_gain_db: the gain's upper bound, dB (the lower one is 0 dB).
    """

    def __init__(self, sample_rate: int, target_db: float = TARGET_DB, max_gain_db: float = MAX_GAIN_DB):
        self.hop = max(1, round(int(sample_rate) * FRAME_S))
        self.target_db = float(target_db)
        self.max_gain_db = float(max_gain_db)
        self._hop_s = self.hop / float(sample_rate)
        self._pos = 0  # samples of the current hop seen
        self._hopbuf = np.zeros(self.hop, np.float64)  # the current hop's raw samples
        self._peak_env = 0.0  # decaying recent peak (raw)
        self._floor_db: float | None = None
        self._smooth_p: float | None = None  # power averaged over FLOOR_SMOOTH_S
        self._speech_p = 0.0  # power mean of speech-like hops
        self._n_speech = 0
        self.gain_db = 0.0  # applied to the current hop

    @property
    def gain(self) -> float:
        """The linear gain applied to the current hop."""
        return 10.0 ** (self.gain_db / 20.0)

    def process(self, x: np.ndarray) -> np.ndarray:
        """Apply the gain to ``x`` ((T,) float, any length); returns a new float32 array."""
        x = np.asarray(x, dtype=np.float32)
        out = np.empty_like(x)
        i, n, hop = 0, len(x), self.hop
        while i < n:
            k = min(hop - self._pos, n - i)
            seg = x[i:i + k]
            g = np.float32(self.gain)
            if g == 1.0:
                out[i:i + k] = seg
            else:  # boosted: clip at full scale (the peak limit makes this rare)
                np.clip(seg * g, -1.0, 1.0, out=out[i:i + k])
            # Measured once the hop is whole (one sum in one order: chunk-invariant bits).
            self._hopbuf[self._pos:self._pos + k] = seg
            self._pos += k
            i += k
            if self._pos == hop:
                self._end_hop()
        return out

    def _end_hop(self) -> None:
        """One hop measured: update floor, speech level and the next hop's gain."""
        h = self._hopbuf
        p = float(np.dot(h, h)) / self.hop
        peak = float(np.max(np.abs(h)))
        lvl = 10.0 * math.log10(p + 1e-12)
        dt = self._hop_s
        a = min(1.0, dt / FLOOR_SMOOTH_S)
        self._smooth_p = p if self._smooth_p is None else self._smooth_p + a * (p - self._smooth_p)
        slvl = 10.0 * math.log10(self._smooth_p + 1e-12)
        if self._floor_db is None or slvl < self._floor_db:
            self._floor_db = slvl
        else:
            self._floor_db += FLOOR_RISE_DB_PER_S * dt
        speech = lvl >= MIN_SPEECH_DB and lvl >= self._floor_db + FLOOR_MARGIN_DB
        if speech:
            self._n_speech += 1
            if self._n_speech <= WARMUP_HOPS:
                self._speech_p += (p - self._speech_p) / self._n_speech
            else:
                self._speech_p += (p - self._speech_p) * (dt / AVERAGE_S)
        self._peak_env = max(peak, self._peak_env * 10.0 ** (-PEAK_DECAY_DB_PER_S * dt / 20.0))
        want = 0.0
        if self._n_speech:
            want = self.target_db - 10.0 * math.log10(self._speech_p + 1e-12)
            want = min(self.max_gain_db, FLOOR_CEILING_DB - self._floor_db, want)
            want = max(0.0, want)
        if self._peak_env > 0.0:  # never push the recent peak past PEAK_LIMIT
            want = min(want, max(0.0, 20.0 * math.log10(PEAK_LIMIT / self._peak_env)))
        g = self.gain_db
        self.gain_db = min(want, g + RISE_DB_PER_S * dt) if want > g else want
        self._pos = 0


def normalise(x: np.ndarray, sample_rate: int) -> np.ndarray:
    """A whole clip through a fresh :class:`LevelNormaliser` (the streaming result)."""
    return LevelNormaliser(sample_rate).process(x)
