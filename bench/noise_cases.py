"""The two cases of ``anytalk-rt bench noise``, run through the path users get.

Every clip is written as a 16 kHz float WAV and converted by
:func:`anytalk_rt.runtime.file_convert.convert_stream` — the engine's streaming path and
the post-processing chain of ``live``/``wav2csv`` (:class:`~anytalk_rt.runtime.postprocess.PostChain`
with :meth:`PostConfig.offline` defaults: smoothing, silence gate; no blinks) — at the
teacher's 100 fps. Figures are the project's own (:mod:`anytalk_rt.train_distill.teacher.metrics`):

* **case A** (noise alone): the whole clip is one silence, so
  :func:`~metrics.phonetic_report` with no phones scores every frame with the silence
  stillness check (inner-lip gap <= 0.10 jaw gap and no weight faster than 0.5 units/s):
  ``still`` is the passing fraction; ``max_gap`` the largest gap in jaw gaps,
  ``max_speed`` the fastest weight change. ``raw_still`` is the same on the model's
  output without the chain, to show what the gate is doing.
* **case B** (speech + noise at ``snr_db``): the speech's power is taken over its
  phones (not its silences); the noise is scaled to ``snr_db`` below it. ``closure``
  (P/B/M) and ``opening`` (AA/AE/AH/AO) fractions of :func:`~metrics.phonetic_report`
  against the clip's phones, ``silence`` its stillness in the clip's pauses, and
  ``lip_gap_r`` the Pearson correlation of the inner-lip gap with the clean teacher's.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from anytalk_rt.timebase import FPS, SAMPLE_RATE


class _Frames:
    """A writer for ``convert_stream`` that keeps the frames in memory."""

    meta = None

    def __init__(self) -> None:
        self.n_frames = 0
        self._w: list[np.ndarray] = []

    def write(self, times: np.ndarray, weights: np.ndarray) -> None:
        self._w.append(np.clip(np.asarray(weights, np.float64), 0.0, 1.0))
        self.n_frames += len(weights)

    def weights(self, n_shapes: int) -> np.ndarray:
        return np.concatenate(self._w) if self._w else np.zeros((0, n_shapes))


#: ``bench noise --level-norm``: run wav2csv's chain with the input level normaliser
#: (None: the chain's default, :data:`anytalk_rt.runtime.post_options.LEVEL_NORM`).
LEVEL_NORM: bool | None = None


def convert(engine, audio: np.ndarray, wav: Path, raw: bool = False) -> tuple[np.ndarray, bool | None]:
    """Write ``audio`` to ``wav`` and convert it as ``wav2csv`` does (``raw``: ``--raw``);
    returns (F, N) weights at 100 fps and whether the silence gate ever opened."""
    import soundfile as sf
    from anytalk_rt.runtime.audio_io import open_audio
    from anytalk_rt.runtime.file_convert import convert_stream
    from anytalk_rt.runtime.postprocess import PostConfig

    sf.write(str(wav), np.asarray(audio, np.float32), SAMPLE_RATE, subtype="FLOAT")
    out = _Frames()
    post = PostConfig.raw() if raw else PostConfig.offline()
    if not raw and LEVEL_NORM is not None:
        post.level_norm = LEVEL_NORM
    with open_audio(wav) as reader:
        res = convert_stream(engine, reader, out, float(FPS), post=post)
    return out.weights(len(engine.card.shape_names)), res.gate_opened


def _rig():
    from anytalk_rt.train_distill.student.evaluate import set_rig
    from anytalk_rt.train_distill.teacher import metrics as M

    from anytalk_rt.builtin import RIG_ID

    rig, _ = set_rig(RIG_ID, None)
    return M.rig_landmarks(rig)


def peak_hop_db(x: np.ndarray) -> float:
    """Loudest 10 ms hop in dBFS, as the silence gate's meter reads it."""
    from anytalk_rt.runtime.postprocess import rms_db

    from anytalk_rt.timebase import HOP

    return max((rms_db(x[i:i + HOP]) for i in range(0, len(x) - HOP + 1, HOP)), default=-120.0)


def case_a(engine, model: str, noises: dict[str, np.ndarray], levels: Sequence[float],
           work: Path) -> list[dict[str, Any]]:
    """Noise alone at each level in dBFS: one row per (noise, level)."""
    from anytalk_rt.bench.noise_sources import SPEECH_LIKE, scale_to_db
    from anytalk_rt.train_distill.teacher import metrics as M

    rl = _rig()
    jg = M.jaw_gap(rl)
    names = list(engine.card.shape_names)
    rows = []
    for name, unit in noises.items():
        for level in levels:
            x = scale_to_db(unit, level)
            wav = work / f"a-{name}-{level:g}.wav"
            w, opened = convert(engine, x, wav)
            w_raw, _ = convert(engine, x, wav, raw=True)
            wav.unlink()
            rep = M.phonetic_report(w, names, [], float(FPS), rl)
            raw = M.phonetic_report(w_raw, names, [], float(FPS), rl)
            gap = M.inner_lip_gap(rl, M.to_rig_weights(w, names, rl.rig)) / jg
            rows.append({"model": model, "noise": name, "speech_like": name in SPEECH_LIKE,
                         "level_dbfs": float(level), "peak_hop_dbfs": round(peak_hop_db(x), 1),
                         "gate_opened": opened, "n_frames": int(w.shape[0]),
                         "still": rep["silence"]["fraction"], "max_gap": float(gap.max()) if gap.size else None,
                         "max_speed": rep["silence"]["max_speed"],
                         "raw_still": raw["silence"]["fraction"], "raw_max_speed": raw["silence"]["max_speed"]})
    return rows


def teacher_set(work: Path, clips: int, seed: int, progress: bool = False):
    """The held-out phonetic TTS teacher set (``teacher build --source phonetic``),
    built once under ``work`` and reused (a build resumes where it stopped)."""
    from anytalk_rt.train_distill.teacher.build import build_phonetic_set
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    out = work / f"teacher-phonetic-{clips}-seed{seed}"
    build_phonetic_set(out, clips=clips, seed=seed, workers=1, progress=progress)
    return TeacherSet(out)


def speech_power(audio: np.ndarray, phones, sample_rate: int) -> float:
    """Mean power of ``audio`` over its speech phones (silences left out)."""
    from anytalk_rt.train_distill.teacher.speech.phones import is_silence_label

    mask = np.zeros(len(audio), bool)
    for p, s, e in phones:
        if not is_silence_label(p):
            mask[int(s * sample_rate):math.ceil(e * sample_rate)] = True
    x = np.asarray(audio, np.float64)[mask] if mask.any() else np.asarray(audio, np.float64)
    return float(np.mean(x * x)) if x.size else 0.0


def mix_at_snr(speech: np.ndarray, noise: np.ndarray, snr_db: float, power: float) -> np.ndarray:
    """``speech`` + ``noise`` (unit RMS, at least as long) at ``snr_db`` below ``power``;
    the sum is scaled down as a whole if it would clip (the SNR stays)."""
    n = noise[:len(speech)].astype(np.float64)
    n *= math.sqrt(power / 10 ** (snr_db / 10)) / (math.sqrt(float(np.mean(n * n))) or 1.0)
    y = speech.astype(np.float64) + n
    peak = float(np.abs(y).max()) if y.size else 0.0
    return (y / peak * 0.99 if peak > 0.99 else y).astype(np.float32)


def case_b(engine, model: str, ts, ids: Sequence[str], interferers: dict[str, np.ndarray],
           snr_db: float, work: Path) -> list[dict[str, Any]]:
    """Speech of the clips ``ids`` of ``ts`` clean and with each interferer at ``snr_db``."""
    from anytalk_rt.train_distill.student.eval_report import match_shapes, pearson
    from anytalk_rt.train_distill.teacher import metrics as M

    rl = _rig()
    jg = M.jaw_gap(rl)
    match = match_shapes(engine.card.shape_names, ts.shape_names)
    conds: dict[str, np.ndarray | None] = {"clean": None, **interferers}
    reps: dict[str, list] = {c: [] for c in conds}
    gaps: dict[str, tuple[list, list]] = {c: ([], []) for c in conds}
    offset = 0
    for cid in ids:
        c = ts.clip(cid)
        power = speech_power(c.audio, c.phones, c.sample_rate)
        for cond, noise in conds.items():
            if noise is None:
                x = c.audio.astype(np.float32)
            else:
                start = offset % max(1, len(noise) - len(c.audio))
                x = mix_at_snr(c.audio, noise[start:start + len(c.audio)], snr_db, power)
            wav = work / f"b-{cid}-{cond}.wav"
            w, _ = convert(engine, x, wav)
            wav.unlink()
            n = min(len(w), c.weights.shape[0])
            w_s, w_t = match.to_set_space(w[:n]), c.weights[:n]
            reps[cond].append(M.phonetic_report(w_s, ts.shape_names, c.phones, c.fps, rl, reference=w_t))
            gaps[cond][0].append(M.inner_lip_gap(rl, M.to_rig_weights(w_s, ts.shape_names, rl.rig)) / jg)
            gaps[cond][1].append(M.inner_lip_gap(rl, M.to_rig_weights(w_t, ts.shape_names, rl.rig)) / jg)
        offset += int(1.7 * len(c.audio))  # each clip meets another stretch of the noise
    rows = []
    for cond in conds:
        r = M.merge_reports(reps[cond])
        gs, gt = np.concatenate(gaps[cond][0]), np.concatenate(gaps[cond][1])
        rows.append({"model": model, "condition": cond, "snr_db": None if cond == "clean" else float(snr_db),
                     "n_clips": len(reps[cond]), "n_frames": int(r["n_frames"]),
                     "closure": r["closure"]["fraction"], "closure_n": r["closure"]["n"],
                     "opening": r["opening"]["fraction"], "opening_n": r["opening"]["n"],
                     "silence": r["silence"]["fraction"], "silence_n": r["silence"]["n"],
                     "lip_gap_r": pearson(gs, gt)})
    return rows
