"""Phones -> ARKit mouth motion: a JALI-style two-channel model with dominance coarticulation.

The phonetic teacher turns timed ARPABET phones (plus the audio, for loudness) into 100 fps
ARKit weights for the built-in facecap rig. Design:

* **Jaw channel** (``jawOpen``): each phone has a jaw target (vowel openness; consonants
  nearly closed) and a *dominance* (Cohen-Massaro): flat at ``alpha`` inside the segment,
  Gaussian tails outside (``exp(-(d/tau)^2)``; anticipatory tau before the segment,
  carry-over tau after). The weight at time t is the dominance-weighted mean of the
  targets, so motion is continuous and smooth (no snapping) and weak phones (T, D, K,
  HH) inherit the jaw of their vowel neighbours. Vowel targets are scaled by loudness:
  each vowel's RMS energy relative to the clip's median vowel energy, ``(rms/ref)^0.4``
  clipped to 0.85..1.15.
* **Lip channel** (shape vectors over pucker/funnel/stretch/smile/roll/upper-up ...):
  place and rounding, blended the same way with its own dominance. Rounded phones
  (UW UH OW OY W, and the second half of AW) anticipate by ``tau = 60..120 ms``
  (drawn per clip), so rounding starts across preceding consonants as in real speech.
  Diphthongs are split into two half-segments with their start and end targets.
* **Seal** for bilabials P/B/M: a dedicated envelope S(t) that is exactly 1 for the whole
  segment, rises before it over the anticipation time (``60..120 ms``, but not before the
  middle of the preceding phone, so the preceding vowel still opens at its centre, and
  never faster than 35 ms) with a slow-start/fast-end profile, and falls after it over
  25-50 ms (the release). Opening shapes are multiplied by (1-S), the jaw is low,
  ``mouthPress`` rises to 0.3 over 60 ms around the closure (it moves no lip-gap
  landmark, so it may ramp slowly), and ``mouthClose`` is *tied to the jaw*: it takes the
  value that makes the rig's inner-lip gap zero (on facecap ``mouthClose ~= jawOpen``,
  measured: jawOpen=j with mouthClose=j leaves |gap| < 0.003 of the jawOpen=1 gap).
  On an ARKit rig the lips only meet when mouthClose cancels the jaw (DESIGN.md s. 7).
* **Silence** -> neutral: pauses of >= 120 ms multiply everything by an envelope that is
  exactly 0 inside the pause, falls over the last <= 60 ms of speech + 40 ms of the pause
  and rises over the 45 ms before speech (+ <= 30 ms of its first phone): smoothstep, C1.
* **Variety** (seeded by the clip id): per-clip jaw scale 0.9..1.15, lip scale
  0.8..1.2, anticipation 60..120 ms, per-phone target jitter (sd 6 %).

Reference magnitudes from the facecap capture animation (``builtin.capture_animation()``,
335 frames at 30 fps; an expressive performance, not only speech). Measured there:
jawOpen p25/p50/p75/p90 = 0.05/0.16/0.93/0.97 (bimodal: wide-open expressions); jaw
speed p95 3.1 /s, p99 9.2 /s. Co-activation with jawOpen (linear fit slope, r):
mouthLowerDown +0.73 (r .96), mouthStretch +0.70 (.93), mouthFunnel +0.34 (.74),
jawForward +0.16 (.63), mouthUpperUp +0.11 (.33); anti-correlated: mouthPress -0.17
(r -.73; mean 0.21 with the jaw nearly closed, 0.04 with it open), mouthRollLower -0.17
(r -.45), mouthSmile -0.30. mouthClose stays at 0.08-0.13 in the capture.
What was taken: speech jaw targets stay in the capture's lower mode (0.06..0.5, not the
expressive ~1.0); lower-lip-down (0.45 x jaw), upper-lip-up (0.12 x jaw), funnel (0.10 x
jaw) and jaw-forward (0.10 x jaw) co-activate with the jaw, scaled down from the capture's
slopes because its stretch/funnel partly belong to the expressions; mouthPress on closures
0.3 (the capture's closed-jaw press 0.2-0.33); the jaw speed is kept below ~10 /s by the
dominance tails (tau >= 40 ms).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.timebase import SAMPLE_RATE
from anytalk_rt.train_distill.teacher.speech.phones import BILABIAL, is_silence_label

_IX = {n: i for i, n in enumerate(ARKIT_52)}
#: Shapes whose opening effect the bilabial seal removes.
OPENERS = ("mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight",
           "mouthFunnel", "mouthShrugUpper", "mouthStretchLeft", "mouthStretchRight")

# --- jaw: (target jawOpen, dominance alpha) ------------------------------------------------
JAW: dict[str, tuple[float, float]] = {
    "AA": (0.50, 1.0), "AE": (0.44, 1.0), "AH": (0.43, 1.0), "AO": (0.46, 1.0),
    "EH": (0.32, 1.0), "ER": (0.20, 0.9), "IH": (0.20, 1.0), "IY": (0.13, 1.0),
    "UH": (0.20, 1.0), "UW": (0.13, 1.0),
    "P": (0.05, 0.8), "B": (0.05, 0.8), "M": (0.05, 0.8),
    "F": (0.08, 0.7), "V": (0.08, 0.7), "TH": (0.12, 0.5), "DH": (0.12, 0.3),
    "S": (0.05, 0.7), "Z": (0.05, 0.6), "SH": (0.08, 0.6), "ZH": (0.08, 0.6),
    "CH": (0.07, 0.6), "JH": (0.07, 0.6),
    "T": (0.12, 0.35), "D": (0.12, 0.3), "N": (0.12, 0.3), "L": (0.15, 0.3),
    "K": (0.16, 0.3), "G": (0.16, 0.3), "NG": (0.14, 0.3), "R": (0.14, 0.35),
    "W": (0.08, 0.6), "Y": (0.08, 0.5), "HH": (0.25, 0.05),
    "sil": (0.0, 0.6),
}
#: Each diphthong (``speech.phones.DIPHTHONGS``) as (first half, second half) monophthong targets.
DIPHTHONG_TARGETS: dict[str, tuple[str, str]] = {
    "AW": ("AA", "UH"), "AY": ("AA", "IH"), "EY": ("EH", "IY"), "OW": ("OW1", "UH"),
    "OY": ("OW1", "IY"),
}
JAW["OW1"] = (0.34, 1.0)
#: Segment labels that are vowels (loudness-scaled, wide jaw dominance tails).
VOWEL_TARGETS = frozenset("AA AE AH AO EH ER IH IY UH UW OW1".split())

# --- lips: shape targets and dominance (alpha, anticipation scale) -------------------------
_Z: dict[str, float] = {}
LIPS: dict[str, tuple[dict[str, float], float, float]] = {
    # rounded (anticipation scale 1.0 = the clip's rounding anticipation)
    "UW": ({"mouthPucker": 0.55, "mouthFunnel": 0.25}, 1.0, 1.0),
    "UH": ({"mouthPucker": 0.35, "mouthFunnel": 0.22}, 0.9, 1.0),
    "OW1": ({"mouthFunnel": 0.42, "mouthPucker": 0.25}, 1.0, 1.0),
    "W": ({"mouthPucker": 0.65, "mouthFunnel": 0.18}, 1.0, 1.0),
    "AO": ({"mouthFunnel": 0.25, "mouthPucker": 0.08}, 0.7, 0.8),
    # protruded post-alveolars, R
    "SH": ({"mouthFunnel": 0.35, "mouthPucker": 0.22, "mouthShrugUpper": 0.1}, 0.8, 0.8),
    "ZH": ({"mouthFunnel": 0.35, "mouthPucker": 0.22, "mouthShrugUpper": 0.1}, 0.8, 0.8),
    "CH": ({"mouthFunnel": 0.30, "mouthPucker": 0.20, "mouthShrugUpper": 0.1}, 0.8, 0.8),
    "JH": ({"mouthFunnel": 0.30, "mouthPucker": 0.20, "mouthShrugUpper": 0.1}, 0.8, 0.8),
    "R": ({"mouthPucker": 0.22, "mouthFunnel": 0.15}, 0.5, 0.7),
    "ER": ({"mouthPucker": 0.18, "mouthFunnel": 0.12}, 0.6, 0.7),
    # spread
    "IY": ({"mouthStretchLeft": 0.22, "mouthStretchRight": 0.22, "mouthSmileLeft": 0.14,
            "mouthSmileRight": 0.14}, 0.9, 0.6),
    "IH": ({"mouthStretchLeft": 0.12, "mouthStretchRight": 0.12, "mouthSmileLeft": 0.06,
            "mouthSmileRight": 0.06}, 0.6, 0.6),
    "EH": ({"mouthStretchLeft": 0.12, "mouthStretchRight": 0.12}, 0.6, 0.6),
    "AE": ({"mouthStretchLeft": 0.15, "mouthStretchRight": 0.15, "mouthUpperUpLeft": 0.06,
            "mouthUpperUpRight": 0.06}, 0.6, 0.6),
    "Y": ({"mouthStretchLeft": 0.15, "mouthStretchRight": 0.15, "mouthSmileLeft": 0.08,
           "mouthSmileRight": 0.08}, 0.6, 0.6),
    "S": ({"mouthStretchLeft": 0.10, "mouthStretchRight": 0.10}, 0.4, 0.5),
    "Z": ({"mouthStretchLeft": 0.08, "mouthStretchRight": 0.08}, 0.4, 0.5),
    # labiodental: lower lip to upper teeth
    "F": ({"mouthRollLower": 0.50, "mouthUpperUpLeft": 0.12, "mouthUpperUpRight": 0.12,
           "mouthShrugLower": 0.10}, 1.5, 0.7),
    "V": ({"mouthRollLower": 0.45, "mouthUpperUpLeft": 0.12, "mouthUpperUpRight": 0.12,
           "mouthShrugLower": 0.08}, 1.5, 0.7),
    # bilabials: neutral lip shape, strongly (the seal does the closing)
    "P": (_Z, 1.5, 0.6), "B": (_Z, 1.5, 0.6), "M": (_Z, 1.5, 0.6),
    # open vowels: relaxed
    "AA": (_Z, 0.5, 0.5), "AH": (_Z, 0.4, 0.5),
    "sil": (_Z, 1.0, 0.5),
}
#: Lip shapes of phones not listed: neutral with low dominance (they coarticulate).
LIP_DEFAULT: tuple[dict[str, float], float, float] = (_Z, 0.15, 0.5)
LIP_SHAPES: tuple[str, ...] = tuple(sorted({k for t, _, _ in LIPS.values() for k in t}))

#: Jaw co-activation (fraction of jawOpen), scaled-down capture slopes (module docstring).
CO_ACTIVATION = {"mouthLowerDownLeft": 0.45, "mouthLowerDownRight": 0.45,
                 "mouthUpperUpLeft": 0.12, "mouthUpperUpRight": 0.12,
                 "mouthFunnel": 0.10, "jawForward": 0.10}
PRESS = 0.30
#: Shortest closure anticipation and release (s): lips close/part fast, but never in one frame.
MIN_RAMP = 0.035
MIN_RELEASE = 0.025
#: Rise/fall time of mouthPress around a closure (s).
PRESS_RAMP = 0.06


@dataclass(frozen=True)
class VisemeConfig:
    """Timing constants of the model (seconds)."""

    jaw_tau_vowel: float = 0.06
    """Gaussian tail of a vowel's jaw dominance."""
    jaw_tau_consonant: float = 0.04
    """Gaussian tail of a consonant's jaw dominance."""
    jaw_tau_silence: float = 0.025
    """Gaussian tail of a short pause's jaw dominance (long pauses use the envelope)."""
    lip_tau_carry: float = 0.05
    """Carry-over tail of lip dominance after a segment."""
    anticipation: tuple[float, float] = (0.06, 0.12)
    """Range of the per-clip closure/rounding anticipation."""
    release: tuple[float, float] = (0.03, 0.05)
    """Range of the bilabial release time."""
    min_pause: float = 0.12
    """Silences at least this long go fully neutral."""
    pause_fall: float = 0.04
    """Time into a pause by which the face is neutral."""
    pause_rise: float = 0.045
    """Time before speech at which the face starts to leave neutral."""
    jaw_scale: tuple[float, float] = (0.9, 1.15)
    lip_scale: tuple[float, float] = (0.8, 1.2)
    jitter: float = 0.06


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def clip_rng(seed: int | str | None) -> np.random.Generator | None:
    """A generator seeded from a clip id (stable across runs and machines), or None."""
    if seed is None:
        return None
    if isinstance(seed, str):
        seed = int.from_bytes(hashlib.sha256(seed.encode()).digest()[:8], "little")
    return np.random.default_rng(seed)


def _segments(phones: Sequence[tuple[str, float, float]], duration: float
              ) -> list[tuple[str, float, float]]:
    """Sorted segments with gaps filled by silence and diphthongs split in halves."""
    segs = []
    t = 0.0
    for p, s, e in sorted(((str(p), float(s), float(e)) for p, s, e in phones), key=lambda x: x[1]):
        p = "sil" if is_silence_label(p) else p
        if e <= s:
            continue
        if s > t + 1e-4:
            segs.append(("sil", t, s))
        s = max(s, t)
        if e <= s:
            continue
        if p in DIPHTHONG_TARGETS:
            a, b = DIPHTHONG_TARGETS[p]
            m = s + 0.5 * (e - s)
            segs += [(a, s, m), (b, m, e)]
        else:
            segs.append((p, s, e))
        t = e
    if duration > t + 1e-4:
        segs.append(("sil", t, duration))
    # merge neighbouring silences
    out: list[tuple[str, float, float]] = []
    for seg in segs:
        if out and seg[0] == "sil" and out[-1][0] == "sil":
            out[-1] = ("sil", out[-1][1], seg[2])
        else:
            out.append(seg)
    return out


def _dominance(t: np.ndarray, s: np.ndarray, e: np.ndarray, alpha: np.ndarray,
               tau_before: np.ndarray, tau_after: np.ndarray) -> np.ndarray:
    """(P,F) dominance: alpha inside [s,e], Gaussian tails outside."""
    d_before = np.maximum(s[:, None] - t[None, :], 0.0) / tau_before[:, None]
    d_after = np.maximum(t[None, :] - e[:, None], 0.0) / tau_after[:, None]
    return alpha[:, None] * np.exp(-(d_before ** 2 + d_after ** 2)) + 1e-12


def _frame_rms(audio: np.ndarray, t: np.ndarray, sr: int) -> np.ndarray:
    """RMS in a 25 ms window centred at each frame time."""
    half = int(0.0125 * sr)
    x2 = np.concatenate([[0.0], np.cumsum(np.asarray(audio, np.float64) ** 2)])
    c = np.round(t * sr).astype(np.int64)
    a = np.clip(c - half, 0, len(audio))
    b = np.clip(c + half, 0, len(audio))
    return np.sqrt((x2[b] - x2[a]) / np.maximum(b - a, 1))


@lru_cache(maxsize=4)
def _gap_model(rig_key: str) -> tuple[np.ndarray, float]:
    """Inner-lip gap as a linear function of ARKit weights on the rig: (coef (52,), g0)."""
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.train_distill.teacher.metrics import inner_lip_gap, to_rig_weights

    rig = load_rig(rig_key)
    rl = RigLandmarks(rig)
    eye = np.vstack([np.zeros(len(ARKIT_52)), np.eye(len(ARKIT_52))])
    g = inner_lip_gap(rl, to_rig_weights(eye, ARKIT_52, rig))
    return g[1:] - g[0], float(g[0])


class VisemeModel:
    """Timed ARPABET phones (+ audio for loudness) -> (F,52) ARKit weights (ARKIT_52 order).

    ``rig`` names the rig whose lip geometry the bilabial seal is solved for (default the
    built-in facecap head, the rig these targets were designed for).
    """

    def __init__(self, config: VisemeConfig | None = None, rig: str = "builtin") -> None:
        self.config = config or VisemeConfig()
        self.rig = rig

    def animate(self, phones: Sequence[tuple[str, float, float]], audio: np.ndarray | None,
                n_frames: int, fps: float = 100, variety: int | str | None = None,
                sample_rate: int = SAMPLE_RATE) -> np.ndarray:
        """ARKit weights (n_frames, 52) float32 for phone segments ``(label, start_s, end_s)``.

        ``audio`` (mono, ``sample_rate``) scales vowel openness by loudness (None = flat).
        ``variety`` (e.g. the clip id) seeds per-clip intensity, timing and jitter; None
        gives the nominal model.
        """
        cfg = self.config
        rng = clip_rng(variety)
        u = (lambda lo, hi: lo + (hi - lo) * float(rng.random())) if rng else (lambda lo, hi: 0.5 * (lo + hi))
        jaw_scale, lip_scale = u(*cfg.jaw_scale), u(*cfg.lip_scale)
        antic, release = u(*cfg.anticipation), u(*cfg.release)
        t = np.arange(n_frames) / fps
        duration = max(n_frames / fps, max((e for _, _, e in phones), default=0.0))
        segs = _segments(phones, duration)
        out = np.zeros((n_frames, len(ARKIT_52)))
        if n_frames == 0 or not segs:
            return out.astype(np.float32)
        lab = [p for p, _, _ in segs]
        s = np.array([x[1] for x in segs])
        e = np.array([x[2] for x in segs])
        P = len(segs)
        jitter = (1.0 + cfg.jitter * rng.standard_normal(P)).clip(0.8, 1.2) if rng else np.ones(P)

        # ---- jaw channel
        jt = np.array([JAW.get(p, (0.12, 0.3))[0] for p in lab]) * jaw_scale * jitter
        ja = np.array([JAW.get(p, (0.12, 0.3))[1] for p in lab])
        vowel = np.array([p in VOWEL_TARGETS for p in lab])
        if audio is not None and len(audio) and vowel.any():
            rms = _frame_rms(audio, t, sample_rate)
            seg_rms = np.array([rms[(t >= a) & (t < b)].mean() if np.any((t >= a) & (t < b)) else 0.0
                                for a, b in zip(s, e)])
            ref = np.median(seg_rms[vowel])
            if ref > 1e-6:
                gain = np.clip((np.maximum(seg_rms, 1e-9) / ref) ** 0.4, 0.85, 1.15)
                jt = np.where(vowel, jt * gain, jt)
        jtau = np.where(vowel, cfg.jaw_tau_vowel, cfg.jaw_tau_consonant)
        jtau[np.array([p == "sil" for p in lab])] = cfg.jaw_tau_silence
        D = _dominance(t, s, e, ja, jtau, jtau)
        jaw = (D * jt[:, None]).sum(0) / D.sum(0)

        # ---- lip channel
        lips = [LIPS.get(p, LIP_DEFAULT) for p in lab]
        T = np.array([[tg.get(k, 0.0) for k in LIP_SHAPES] for tg, _, _ in lips]) * lip_scale
        T *= jitter[:, None]
        la = np.array([a for _, a, _ in lips])
        ltau_b = np.array([max(antic * sc, 0.03) for _, _, sc in lips])
        ltau_a = np.full(P, cfg.lip_tau_carry)
        DL = _dominance(t, s, e, la, ltau_b, ltau_a)
        lipw = (DL.T @ T) / DL.sum(0)[:, None]

        # ---- bilabial seal envelope (and a symmetric one for the lip press)
        seal = np.zeros(n_frames)
        press_env = np.zeros(n_frames)
        for i, p in enumerate(lab):
            if p not in BILABIAL:
                continue
            prev_mid = 0.5 * (s[i - 1] + e[i - 1]) if i > 0 else s[i] - antic
            nxt_mid = 0.5 * (s[i + 1] + e[i + 1]) if i + 1 < P else e[i] + release
            # Anticipate, but not before the middle of the previous phone (its vowel must
            # still open) and never in less than MIN_RAMP (no snapping).
            a0 = min(max(s[i] - antic, prev_mid), s[i] - MIN_RAMP)
            r1 = e[i] + max(min(release, nxt_mid - e[i]), MIN_RELEASE)
            u = (t - a0) / (s[i] - a0)
            fall = 1.0 - _smoothstep((t - e[i]) / (r1 - e[i]))
            inside = (t >= s[i] - 0.5 / fps) & (t <= e[i] + 0.5 / fps)  # whole segment sealed
            env = np.where(t < s[i], _smoothstep(u) ** 1.5, np.where(t <= e[i], 1.0, fall))
            env[inside] = 1.0
            seal = np.maximum(seal, env)
            # The press moves no lip-gap landmark, so it may ramp slowly on both sides.
            penv = np.where(t < s[i], _smoothstep((t - s[i] + PRESS_RAMP) / PRESS_RAMP),
                            1.0 - _smoothstep((t - e[i]) / PRESS_RAMP))
            penv[inside] = 1.0
            press_env = np.maximum(press_env, penv)

        # ---- assemble
        out[:, _IX["jawOpen"]] = jaw
        for k, v in CO_ACTIVATION.items():
            out[:, _IX[k]] += v * jaw
        for j, k in enumerate(LIP_SHAPES):
            out[:, _IX[k]] += lipw[:, j]
        for k in OPENERS:
            out[:, _IX[k]] *= 1.0 - seal
        press = PRESS * lip_scale * press_env
        out[:, _IX["mouthPressLeft"]] += press
        out[:, _IX["mouthPressRight"]] += press

        env = self._speech_envelope(segs, t)
        out *= env[:, None]
        np.clip(out, 0.0, 1.0, out=out)
        # mouthClose tied to the jaw: exactly cancel the remaining inner-lip opening.
        coef, g0 = _gap_model(self.rig)
        ci = _IX["mouthClose"]
        others = out @ coef - out[:, ci] * coef[ci] + g0
        need = np.clip(others / max(-coef[ci], 1e-6), 0.0, 1.0)
        out[:, ci] = np.maximum(out[:, ci], seal * need)
        return out.astype(np.float32)

    def _speech_envelope(self, segs: list[tuple[str, float, float]], t: np.ndarray) -> np.ndarray:
        """1 in speech, exactly 0 inside pauses >= min_pause, smoothstep ramps at their edges."""
        cfg = self.config
        env = np.ones_like(t)
        last = len(segs) - 1
        for i, (p, s, e) in enumerate(segs):
            if p != "sil" or e - s < cfg.min_pause:
                continue
            fall = rise = None
            if i > 0:  # speech -> pause: neutral by s + pause_fall
                ps, pe = segs[i - 1][1], segs[i - 1][2]
                a, b = s - min(0.06, 0.5 * (pe - ps)), s + cfg.pause_fall
                fall = 1.0 - _smoothstep((t - a) / (b - a))
            if i < last:  # pause -> speech: leave neutral pause_rise before the sound
                ns, ne = segs[i + 1][1], segs[i + 1][2]
                a, b = e - cfg.pause_rise, e + min(0.03, 0.5 * (ne - ns))
                rise = _smoothstep((t - a) / (b - a))
            if fall is None and rise is None:
                f = np.zeros_like(t)
            elif fall is None:
                f = rise
            elif rise is None:
                f = fall
            else:
                f = np.where(t < 0.5 * (s + e), fall, rise)
            env = np.minimum(env, f)
        return env
