"""The post-processing chain of blendshape frames, one for ``live`` and ``wav2csv``.

:class:`PostChain` (a level meter on the input audio + :class:`PostProcessor`) is what
both paths run on their output frames, with the same defaults
(:mod:`anytalk_rt.runtime.post_options`, where the reasons for them are given); only
blinks differ: on in live, off offline unless asked for. Each stage is optional.

Order per output frame: per-group gains -> closure-preserving smoothing -> silence
gate -> clip to [0, 1] -> random blinks.

* **Gains** (:data:`GROUPS`): multiply groups of ARKit shapes, e.g. ``jaw=1.2``,
  ``smile=0.5``; ``all`` applies to every shape first.
* **Smoothing** (:class:`ClosureSmoother`): a one-pole low-pass with time constant
  ``tau``, but movements *towards a closed mouth* pass unfiltered — opening shapes
  (jawOpen, mouthLowerDown*, mouthUpperUp*, mouthFunnel) may fall instantly and
  sealing shapes (mouthClose, mouthPress*, mouthRoll*) may rise instantly. A 60 ms
  bilabial closure therefore stays fully closed while jitter elsewhere is removed.
* **Silence gate** (:class:`SilenceGate`): input level in dBFS with hysteresis (opens
  above ``open_db``, closes only after ``hold`` seconds below ``close_db``); when closed
  the mouth relaxes to neutral (all-zero weights) over ``release``; level readings
  between the thresholds never change the state, so noise does not chatter.
* **Blinks** (:class:`BlinkGenerator`): the paper's triangular ramp
  (:func:`anytalk_rt.filters.blink_ramp`) at random, seeded audio times, scaled by
  ``peak``: the raw ramp tops out at 0.5, so ``peak=2`` closes the eyes fully and
  ``peak=1`` reproduces the formula literally. Blinks are added after the gate so a
  silent avatar still blinks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from anytalk_rt.arkit import arkit_name
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.filters import blink_ramp, clip_unit
from anytalk_rt.runtime import post_options as opt
from anytalk_rt.timebase import FRAME_S
from anytalk_rt.vrm_names import BLINK_NAMES, VOWEL_NAMES


def _group_of(name: str) -> str | None:
    """Gain group of an ARKit shape name (camelCase)."""
    if name.startswith("jaw"):
        return "jaw"
    if name.startswith(("mouthSmile", "mouthDimple", "cheekSquint")):
        return "smile"
    if name.startswith(("mouthFrown", "mouthStretch")):
        return "frown"
    if name.startswith("mouth"):
        return "lips"
    if name == "cheekPuff":
        return "cheek"
    if name == "tongueOut":
        return "tongue"
    if name.startswith("brow"):
        return "brow"
    if name.startswith("eye"):
        return "eyes"
    if name.startswith("nose"):
        return "nose"
    return None


#: Gain groups and what they cover (``all`` = every shape, applied first).
GROUPS: dict[str, str] = {
    "all": "every shape",
    "jaw": "jawOpen, jawForward, jawLeft, jawRight",
    "lips": "mouthClose, mouthFunnel, mouthPucker, mouthLeft/Right, mouthRoll*, mouthShrug*, "
            "mouthPress*, mouthLowerDown*, mouthUpperUp*",
    "smile": "mouthSmile*, mouthDimple*, cheekSquint*",
    "frown": "mouthFrown*, mouthStretch*",
    "cheek": "cheekPuff",
    "tongue": "tongueOut",
    "brow": "brow*",
    "eyes": "eye* (blinks are added after gains)",
    "nose": "noseSneer*",
}

#: Shapes whose *decrease* closes the mouth (smoothing lets it through at once).
OPENING_SHAPES = ("jawOpen", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
                  "mouthUpperUpRight", "mouthFunnel")
#: Shapes whose *increase* seals the lips (smoothing lets it through at once).
SEALING_SHAPES = ("mouthClose", "mouthPressLeft", "mouthPressRight", "mouthRollLower",
                  "mouthRollUpper")


def parse_gains(items: Sequence[str] | None) -> dict[str, float]:
    """``["jaw=1.2", "smile=0.5"]`` -> ``{"jaw": 1.2, "smile": 0.5}`` with checked names."""
    gains: dict[str, float] = {}
    for item in items or ():
        if "=" not in item:
            raise AnyTalkError(f"--gain {item!r}: write GROUP=FACTOR, e.g. jaw=1.2 "
                               f"(groups: {', '.join(GROUPS)})")
        key, val = item.split("=", 1)
        key = key.strip().lower()
        if key not in GROUPS:
            raise AnyTalkError(f"--gain {item!r}: unknown group {key!r}; "
                               f"choose from {', '.join(GROUPS)}")
        try:
            g = float(val)
        except ValueError:
            raise AnyTalkError(f"--gain {item!r}: {val!r} is not a number") from None
        if not math.isfinite(g) or g < 0:
            raise AnyTalkError(f"--gain {item!r}: the factor must be a finite number >= 0")
        gains[key] = g
    return gains


def gain_vector(shape_names: Sequence[str], gains: dict[str, float]) -> np.ndarray:
    """Per-shape multipliers for ``shape_names`` from group gains."""
    vec = np.full(len(shape_names), float(gains.get("all", 1.0)), dtype=np.float32)
    for i, n in enumerate(shape_names):
        a = arkit_name(n)
        grp = _group_of(a) if a else None
        if grp is not None and grp in gains:
            vec[i] *= float(gains[grp])
    return vec


# ---------------------------------------------------------------- level and gate
def rms_db(x: np.ndarray, floor_db: float = -120.0) -> float:
    """RMS level of samples in dBFS (full scale sine = -3 dBFS), floored."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return floor_db
    ms = float(np.mean(x * x))
    return max(floor_db, 10.0 * math.log10(ms)) if ms > 0 else floor_db


class LevelMeter:
    """Input level per 10 ms hop of the mono stream, queryable by audio time."""

    def __init__(self, sample_rate: int, hop_s: float = FRAME_S, keep_s: float = 5.0):
        self.sample_rate = int(sample_rate)
        self.hop = max(1, int(round(sample_rate * hop_s)))
        self.hop_s = self.hop / self.sample_rate
        self._pending = np.zeros(self.hop, dtype=np.float32)  # start of an unfinished hop
        self._n_pending = 0
        self._levels: list[float] = []
        self._first_hop = 0  # index of _levels[0]
        self._keep = int(keep_s / self.hop_s)

    def _add(self, hop: np.ndarray) -> None:
        # A dot product and math.log10 per 10 ms hop: after a sleep each distinct numpy
        # function costs tens of microseconds the first time, a repeated one ~1 us.
        ms = float(np.dot(hop, hop)) / self.hop
        self._levels.append(10.0 * math.log10(ms) if ms > 1e-12 else -120.0)

    def push(self, mono: np.ndarray) -> None:
        """Add samples (continuing the stream), any length.

        Live reads span several hops and rarely start on a hop boundary: the unfinished
        hop left by the previous call is completed first, then every whole hop is read
        in place (no copies), and the tail is kept for the next call.
        """
        mono = np.asarray(mono, dtype=np.float32).reshape(-1)
        hop, n, pos = self.hop, len(mono), 0
        if self._n_pending:
            take = min(n, hop - self._n_pending)
            self._pending[self._n_pending:self._n_pending + take] = mono[:take]
            self._n_pending += take
            pos = take
            if self._n_pending < hop:
                return
            self._add(self._pending)
            self._n_pending = 0
        while pos + hop <= n:
            self._add(mono[pos:pos + hop])
            pos += hop
        if pos < n:
            self._pending[:n - pos] = mono[pos:]
            self._n_pending = n - pos
        self._trim()

    def _trim(self) -> None:
        if len(self._levels) > 2 * self._keep:
            drop = len(self._levels) - self._keep
            del self._levels[:drop]
            self._first_hop += drop

    def level(self, t0: float, t1: float) -> float:
        """Loudest hop level (dBFS) overlapping audio times [t0, t1]; -120 if none."""
        a = max(int(math.floor(t0 / self.hop_s)) - self._first_hop, 0)
        b = min(int(math.floor(t1 / self.hop_s)) - self._first_hop + 1, len(self._levels))
        if b <= a:
            if self._levels and a >= len(self._levels):
                return self._levels[-1]  # not measured yet: hold the latest reading
            return -120.0
        return max(self._levels[a:b])

    @property
    def latest(self) -> float:
        """Most recent hop level (dBFS)."""
        return self._levels[-1] if self._levels else -120.0


@dataclass
class GateConfig:
    """Silence gate settings (dBFS and seconds)."""

    open_db: float = opt.GATE_OPEN_DB  #: level at or above which the gate opens at once
    close_db: float = opt.GATE_CLOSE_DB  #: level below which the hold timer runs
    hold: float = opt.GATE_HOLD_S  #: seconds below ``close_db`` before the gate closes
    attack: float = opt.GATE_ATTACK_S  #: seconds to fade the mouth back in
    release: float = opt.GATE_RELEASE_S  #: seconds to relax the mouth to neutral

    def validate(self) -> None:
        """Raise :class:`AnyTalkError` for inconsistent settings."""
        if self.close_db > self.open_db:
            raise AnyTalkError(f"silence gate: close level {self.close_db} dB must not exceed "
                               f"open level {self.open_db} dB (--gate-open-db/--gate-close-db)")
        if min(self.hold, self.attack, self.release) < 0:
            raise AnyTalkError("silence gate: hold, attack and release must be >= 0 seconds")


class SilenceGate:
    """Energy gate with hysteresis; :meth:`step` returns the mouth gain in [0, 1]."""

    def __init__(self, config: GateConfig | None = None):
        self.config = config or GateConfig()
        self.config.validate()
        self.is_open = False
        self.gain = 0.0
        self._below = 0.0
        self.transitions = 0  #: state changes so far (for chatter checks and status)

    def step(self, level_db: float, dt: float) -> float:
        """Advance by ``dt`` seconds with the current input level; returns the gain."""
        c = self.config
        if level_db >= c.open_db:
            self._below = 0.0
            if not self.is_open:
                self.is_open = True
                self.transitions += 1
        elif level_db < c.close_db:
            self._below += dt
            if self.is_open and self._below >= c.hold:
                self.is_open = False
                self.transitions += 1
        else:
            self._below = 0.0  # between thresholds: keep the state
        target = 1.0 if self.is_open else 0.0
        span = c.attack if target > self.gain else c.release
        rate = dt / span if span > 0 else 1.0
        if target > self.gain:
            self.gain = min(target, self.gain + rate)
        else:
            self.gain = max(target, self.gain - rate)
        return self.gain


# ---------------------------------------------------------------- smoothing
class ClosureSmoother:
    """One-pole smoothing that never delays a movement towards mouth closure."""

    def __init__(self, shape_names: Sequence[str], tau: float = opt.SMOOTHING_MS / 1000.0):
        if tau < 0:
            raise AnyTalkError(f"smoothing time constant must be >= 0 s, got {tau}")
        self.tau = float(tau)
        canon = [arkit_name(n) for n in shape_names]
        self._fast_down = np.array([c in OPENING_SHAPES or (c is None and n.lower() in VOWEL_NAMES)
                                    for c, n in zip(canon, shape_names)], dtype=bool)
        self._fast_up = np.array([c in SEALING_SHAPES for c in canon], dtype=bool)
        self._state: np.ndarray | None = None
        self._diff = np.zeros(len(canon), dtype=np.float32)
        self._falling = np.zeros(len(canon), dtype=bool)
        self._coef = np.zeros(len(canon), dtype=np.float32)
        # Per-shape step fractions for falling / rising weights (1 = follow at once),
        # rebuilt when the frame spacing changes.
        self._by_dir: tuple[float, np.ndarray, np.ndarray] | None = None

    def step(self, w: np.ndarray, dt: float) -> np.ndarray:
        """Smooth one frame ``w`` (N,) taken ``dt`` seconds after the previous one."""
        w = np.asarray(w, dtype=np.float32)
        if self._state is None or self.tau == 0:
            self._state = w.copy()
            return self._state.copy()
        if self._by_dir is None or self._by_dir[0] != dt:  # frames are evenly spaced: cache exp()
            alpha = np.float32(1.0 - math.exp(-dt / self.tau))
            self._by_dir = (dt, np.where(self._fast_down, np.float32(1.0), alpha).astype(np.float32),
                            np.where(self._fast_up, np.float32(1.0), alpha).astype(np.float32))
        _, down, up = self._by_dir
        st, d = self._state, self._diff
        # st += (w - st) * (down where falling else up): five small ufuncs per frame.
        np.subtract(w, st, out=d)
        np.less(d, 0.0, out=self._falling)
        np.copyto(self._coef, up)
        np.copyto(self._coef, down, where=self._falling)
        d *= self._coef
        st += d
        return st.copy()


# ---------------------------------------------------------------- blinks
class BlinkGenerator:
    """Random blinks on the audio clock: intervals uniform in ``interval`` seconds."""

    def __init__(self, seed: int = 0, interval: tuple[float, float] = opt.BLINK_INTERVAL_S,
                 duration: float = opt.BLINK_DURATION_S, peak: float = opt.BLINK_PEAK):
        lo, hi = interval
        if not (0 < lo <= hi) or duration <= 0 or peak < 0:
            raise AnyTalkError("blinks: need 0 < min interval <= max interval, duration > 0 "
                               "and peak >= 0 (--blink-interval, --blink-duration, --blink-peak)")
        self.rng = np.random.default_rng(seed)
        self.interval = (float(lo), float(hi))
        self.duration = float(duration)
        self.peak = float(peak)
        self._start: float | None = None
        self.count = 0

    def value(self, t: float) -> float:
        """Blink weight at audio time ``t`` (call with non-decreasing ``t``)."""
        if self._start is None:
            self._start = t + float(self.rng.uniform(*self.interval))
        if t >= self._start + self.duration:  # schedule the next one after this ends
            self._start = self._start + self.duration + float(self.rng.uniform(*self.interval))
            self.count += 1
        return min(1.0, self.peak * blink_ramp(float(t), self._start, self.duration))


# ---------------------------------------------------------------- the chain
@dataclass
class PostConfig:
    """Which stages run and with what settings (``None`` disables a stage); the defaults
    are live's, :meth:`offline` the same without blinks, :meth:`raw` none at all."""

    gains: dict[str, float] = field(default_factory=dict)
    smoothing_tau: float | None = opt.SMOOTHING_MS / 1000.0
    gate: GateConfig | None = field(default_factory=GateConfig)
    blinks: bool = True
    blink_seed: int = 0
    blink_interval: tuple[float, float] = opt.BLINK_INTERVAL_S
    blink_duration: float = opt.BLINK_DURATION_S
    blink_peak: float = opt.BLINK_PEAK
    level_norm: bool = opt.LEVEL_NORM  # input level normaliser before the model (runtime/level_norm.py)

    @classmethod
    def offline(cls) -> PostConfig:
        """The defaults of file conversion: live's chain, blinks off."""
        return cls(blinks=False)

    @classmethod
    def raw(cls) -> PostConfig:
        """No stage at all: frames pass as the model gave them, clipped to [0, 1]."""
        return cls(gains={}, smoothing_tau=None, gate=None, blinks=False, level_norm=False)


class PostProcessor:
    """Applies :class:`PostConfig` to successive frames of ``shape_names`` weights."""

    def __init__(self, shape_names: Sequence[str], config: PostConfig | None = None):
        self.config = config or PostConfig()
        self.names = list(shape_names)
        self.gains = gain_vector(self.names, self.config.gains)
        c = self.config
        self.smoother = ClosureSmoother(self.names, c.smoothing_tau) if c.smoothing_tau else None
        self.gate = SilenceGate(c.gate) if c.gate is not None else None
        self.blinker = (BlinkGenerator(c.blink_seed, c.blink_interval, c.blink_duration,
                                       c.blink_peak) if c.blinks else None)
        canon = [arkit_name(n) for n in self.names]
        self._blink_idx = [i for i, (c, n) in enumerate(zip(canon, self.names))
                           if c in ("eyeBlinkLeft", "eyeBlinkRight")
                           or (c is None and n.lower() in BLINK_NAMES)]
        self._unit_gains = bool(np.all(self.gains == 1.0))
        self._last_t: float | None = None

    def process(self, t: float, weights: np.ndarray, level_db: float = 0.0) -> np.ndarray:
        """Post-process the frame at audio time ``t`` with input level ``level_db``."""
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        w = np.asarray(weights, dtype=np.float32)
        if not self._unit_gains:
            w = w * self.gains
        if self.smoother is not None:
            w = self.smoother.step(w, dt)  # a new array
        elif self._unit_gains:
            w = w.copy()  # never write into the caller's frame
        if self.gate is not None:
            g = self.gate.step(level_db, dt)
            if g != 1.0:
                w *= np.float32(g)
        clip_unit(w, w)
        if self.blinker is not None and self._blink_idx:
            b = self.blinker.value(t)
            if b > 0:
                w[self._blink_idx] = np.maximum(w[self._blink_idx], b)
        return w


def post_config_from_args(args) -> PostConfig:
    """:class:`PostConfig` from the options of :func:`~anytalk_rt.runtime.post_options.add_post_arguments`
    (``live`` and ``wav2csv``); raises :class:`AnyTalkError` (one line) for bad values."""
    if args.raw:
        given = [flag for flag, on in (("--gain", bool(args.gain)), ("--blinks", bool(args.blinks)))
                 if on]
        if given:
            raise AnyTalkError(f"--raw turns every post-processing stage off; leave out {' and '.join(given)}")
        return PostConfig.raw()
    gate = None
    if not args.no_gate:
        gate = GateConfig(open_db=args.gate_open_db, close_db=args.gate_close_db, hold=args.gate_hold)
        gate.validate()
    if not (args.smoothing >= 0 and math.isfinite(args.smoothing)):
        raise AnyTalkError(f"--smoothing must be >= 0 ms, got {args.smoothing:g}")
    blinks = args.blinks_default if args.blinks is None else bool(args.blinks)
    return PostConfig(gains=parse_gains(args.gain), smoothing_tau=args.smoothing / 1000.0 or None,
                      gate=gate, blinks=blinks, blink_seed=args.seed,
                      blink_interval=tuple(args.blink_interval), blink_duration=args.blink_duration,
                      blink_peak=args.blink_peak, level_norm=bool(getattr(args, "level_norm", opt.LEVEL_NORM)))


class PostChain:
    """The chain both ``live`` and ``wav2csv`` run: input level meter + :class:`PostProcessor`.

    Feed the input audio with :meth:`push_audio` (mono, the input's own rate, in order)
    and each output frame, in time order, with :meth:`frame`. The gate reads the loudest
    10 ms hop from one hop before a frame to :data:`~anytalk_rt.runtime.post_options.GATE_AHEAD_S`
    after it, capped by the model's lookahead (audio already heard when the frame exists),
    so the same audio gives the same frames however it arrives.

    Args:
        shape_names: the frames' columns.
        sample_rate: the input audio's rate.
        lookahead_s: the model's lookahead (card ``lookahead_ms`` / 1000).
        config: the stages (None: :class:`PostConfig` defaults, i.e. live's).
        keep_s: input levels kept, s: at least the audio that can arrive ahead of the frames.
    """

    def __init__(self, shape_names: Sequence[str], sample_rate: int, lookahead_s: float,
                 config: PostConfig | None = None, keep_s: float = 5.0):
        self.processor = PostProcessor(shape_names, config)
        self.meter = LevelMeter(sample_rate, keep_s=keep_s)
        self.ahead = min(opt.GATE_AHEAD_S, max(0.0, float(lookahead_s)))

    @property
    def gate(self) -> SilenceGate | None:
        """The silence gate (None when off)."""
        return self.processor.gate

    def push_audio(self, mono: np.ndarray) -> None:
        """Add input samples (mono, continuing the stream) to the level meter."""
        self.meter.push(mono)

    def frame(self, t: float, weights: np.ndarray) -> np.ndarray:
        """Post-process the output frame at audio time ``t`` (a new array)."""
        level = self.meter.level(t - FRAME_S, t + self.ahead) if self.processor.gate is not None else 0.0
        return self.processor.process(t, weights, level)
