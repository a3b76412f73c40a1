"""The per-clip work of a teacher build (run in worker processes): speech -> viseme weights -> re-solve.

Per clip: speech with phone timings (an engine of :mod:`.speech.engines`, or
:mod:`.speech.align` for a WAV + transcript), :class:`.viseme.VisemeModel` ARKit weights
for the built-in rig, ``feat = RigLandmarks(rig).features(weights)``, and
``weights_resolved = solver.solve_features(rl, feat)`` (checks that the features carry the
motion: landmark RMSE in pixels and inner-lip-gap error are recorded per clip).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.timebase import FPS, SAMPLE_RATE
from anytalk_rt.train_distill.teacher.build_plan import MAX_S, MIN_S, ClipPlan
from anytalk_rt.train_distill.teacher.store import n_frames_for

VISEME_VERSION = "phonetic-v1"
#: Per-process caches (rig, landmarks, engines, dictionary).
_CACHE: dict[str, Any] = {}


# ------------------------------------------------------------------------------- per clip
def _rig_tools():
    """(rig, RigLandmarks, SolverConfig) for the built-in rig, cached per process."""
    if "rl" not in _CACHE:
        from anytalk_rt.landmarks import RigLandmarks
        from anytalk_rt.rig_io import load_rig
        from anytalk_rt.solver_config import SolverConfig

        rig = load_rig("builtin")
        _CACHE.update(rig=rig, rl=RigLandmarks(rig), cfg=SolverConfig())
    return _CACHE["rig"], _CACHE["rl"], _CACHE["cfg"]


def teacher_arrays(phones: Sequence[tuple[str, float, float]], audio: np.ndarray, clip_id: str
                   ) -> dict[str, Any]:
    """Viseme weights, features, re-solved weights and check figures for one utterance."""
    from anytalk_rt.arkit import ARKIT_52
    from anytalk_rt.solver import solve_features
    from anytalk_rt.train_distill.teacher import metrics
    from anytalk_rt.train_distill.teacher.viseme import VisemeModel

    rig, rl, cfg = _rig_tools()
    n = n_frames_for(len(audio) / SAMPLE_RATE, FPS)
    w = VisemeModel().animate(phones, audio, n, fps=FPS, variety=clip_id)
    feat = rl.features(w)
    res = solve_features(rl, feat, cfg)
    wr = np.clip(np.asarray(res.weights, np.float32), 0.0, 1.0)
    d = rl.talk_px(wr) - rl.talk_px(w)
    rmse = float(np.sqrt((d ** 2).sum(-1).mean()))
    jg = metrics.jaw_gap(rig)
    gap_err = float(np.abs(metrics.inner_lip_gap(rl, wr) - metrics.inner_lip_gap(rl, w)).mean() / jg)
    rep = metrics.phonetic_report(w, ARKIT_52, phones, FPS, rig)
    rep_r = metrics.phonetic_report(wr, ARKIT_52, phones, FPS, rig, reference=w)
    return {"weights": w, "feat": feat.astype(np.float32), "weights_resolved": wr,
            "resolve": {"landmark_rmse_px": round(rmse, 4), "lip_gap_err_rel": round(gap_err, 5)},
            "report": rep, "report_resolved": rep_r, "solver": dataclasses.asdict(cfg)}


def _engine(name: str):
    if name not in _CACHE.setdefault("engines", {}):
        from anytalk_rt.train_distill.teacher.speech.engines import get_engine

        _CACHE["engines"][name] = get_engine(name)
    return _CACHE["engines"][name]


def make_phonetic_clip(plan: ClipPlan) -> dict[str, Any]:
    """Worker: synthesise one planned clip and compute its teacher arrays (or an error)."""
    try:
        eng = _engine(plan.voice.engine)
        utt = None
        for text in [plan.text] + list(plan.alt_texts):
            u = eng.synthesize(text, plan.voice)
            if MIN_S <= u.duration <= MAX_S and u.phones:
                utt = u
                break
        if utt is None:
            return {"clip_id": plan.clip_id, "error": "no take within 2-12 s"}
        arr = teacher_arrays(utt.phones, utt.audio, plan.clip_id)
        v = plan.voice
        meta = {"source": "phonetic", "engine": v.engine, "voice": v.id, "speaker": v.speaker,
                "gender": v.gender, "settings": dict(v.settings), "split": plan.split,
                "text": utt.text, **arr["resolve"], **_reproducible(utt.meta),
                "provenance": {"viseme": VISEME_VERSION, "variety_seed": plan.clip_id,
                               "solver": arr["solver"], "speech": _small_meta(utt.meta)}}
        return {"clip_id": plan.clip_id, "audio": np.asarray(utt.audio, np.float32),
                "phones": list(utt.phones), "meta": meta, **arr}
    except AnyTalkError as exc:
        return {"clip_id": plan.clip_id, "error": str(exc)}
    except Exception as exc:  # an engine failing on one text must not stop a 1,600-clip build
        return {"clip_id": plan.clip_id, "error": f"{type(exc).__name__}: {exc}"}


def _reproducible(meta: dict) -> dict:
    """Manifest fields: is this clip's npz byte-identical in a rebuild, and if not, why not."""
    if meta.get("reproducible", False):
        return {"reproducible": True}
    return {"reproducible": False,
            "not_reproducible": meta.get("not_reproducible", "the engine does not say it is")}


def _small_meta(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k != "raw_symbols"}


# ------------------------------------------------------------------------------- alignment
#: Longest real-speech clip accepted (LibriSpeech utterances reach ~35 s).
MAX_ALIGNED_S = 60.0


def make_aligned_clip(task: tuple[str, str, str, str, str]) -> dict[str, Any]:
    """Worker: align one corpus file (clip_id, audio path, transcript, speaker, split)."""
    clip_id, path, text, speaker, split = task
    try:
        from anytalk_rt.train_distill.teacher.speech import align as A
        from anytalk_rt.train_distill.teacher.speech.engine_base import to_16k

        if not Path(path).exists():
            return {"clip_id": clip_id, "error": f"{path}: listed in a transcript but missing"}
        if not text.strip():
            return {"clip_id": clip_id, "error": f"{path}: no transcript (add {Path(path).stem}.txt)"}
        x, sr = A.read_wav(Path(path))
        audio = to_16k(x, sr)
        peak = float(np.abs(audio).max()) if audio.size else 0.0
        if peak > 1.0:  # float files may exceed full scale: keep the store's [-1, 1] range
            audio = audio / peak
        duration = len(audio) / SAMPLE_RATE
        if not MIN_S <= duration <= MAX_ALIGNED_S:
            return {"clip_id": clip_id, "error": f"{path}: duration {duration:.1f} s outside "
                                                 f"{MIN_S:.0f}-{MAX_ALIGNED_S:.0f} s"}
        phones = A.align(audio, text, SAMPLE_RATE)
        arr = teacher_arrays(phones, audio, clip_id)
        meta = {"source": "align", "engine": "pocketsphinx", "voice": speaker, "speaker": speaker,
                "gender": None, "settings": {}, "split": split, "text": text.strip(),
                "source_file": str(path), **arr["resolve"], "reproducible": True,
                "provenance": {"viseme": VISEME_VERSION, "variety_seed": clip_id,
                               "solver": arr["solver"], "aligner": "pocketsphinx"}}
        return {"clip_id": clip_id, "audio": np.asarray(audio, np.float32), "phones": list(phones),
                "meta": meta, **arr}
    except AnyTalkError as exc:
        return {"clip_id": clip_id, "error": str(exc)}
    except Exception as exc:  # one bad file must not stop the corpus
        return {"clip_id": clip_id, "error": f"{path}: {type(exc).__name__}: {exc}"}
