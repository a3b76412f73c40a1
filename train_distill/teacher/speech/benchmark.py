"""Synthesis speed per engine: seconds of audio per second of CPU (child processes included).

Run: ``OMP_NUM_THREADS=1 python -m anytalk_rt.train_distill.teacher.speech.benchmark [N]``.
"""
from __future__ import annotations

import os
import sys
import time

from anytalk_rt.train_distill.teacher.speech.engine_base import check_utterance
from anytalk_rt.train_distill.teacher.speech.engines import available_engines
from anytalk_rt.train_distill.teacher.speech.sentences import generate_sentences


def _cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def measure(n: int = 6, seed: int = 0) -> list[dict]:
    """Synthesise ``n`` generated sentences per engine (voices spread over its list)."""
    texts = generate_sentences(n, seed=seed)
    rows = []
    for eng in available_engines():
        voices = eng.voices()
        eng.synthesize("Warm up.", voices[0])  # model load / library init not counted
        audio = cpu = wall = 0.0
        bad = 0
        for i, text in enumerate(texts):
            v = voices[(i * 7919) % len(voices)]
            c0, w0 = _cpu(), time.perf_counter()
            utt = eng.synthesize(text, v)
            cpu += _cpu() - c0
            wall += time.perf_counter() - w0
            audio += utt.duration
            bad += bool(check_utterance(utt))
        rows.append({"engine": eng.name, "clips": n, "audio_s": round(audio, 1),
                     "cpu_s": round(cpu, 2), "wall_s": round(wall, 2),
                     "audio_per_cpu_s": round(audio / max(cpu, 1e-9), 1),
                     "clips_with_problems": bad})
    return rows


def main(argv: list[str] | None = None) -> int:
    """Print one line per engine."""
    argv = sys.argv[1:] if argv is None else argv
    n = int(argv[0]) if argv else 6
    for row in measure(n):
        print(" ".join(f"{k}={v}" for k, v in row.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
