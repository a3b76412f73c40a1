"""The registry of TTS engines: which engines exist and which work on this machine.

:func:`available_engines` returns the engines that work here and prints one line for each
one that is skipped. The interface they share is in :mod:`.engine_base`.
"""
from __future__ import annotations

import sys
from typing import Callable

from anytalk_rt.train_distill.teacher.speech.engine_base import Engine


def _factories() -> dict[str, Callable[[], Engine]]:
    from anytalk_rt.train_distill.teacher.speech.engine_espeak import EspeakEngine
    from anytalk_rt.train_distill.teacher.speech.engine_festival import FestivalEngine
    from anytalk_rt.train_distill.teacher.speech.engine_flite import FliteEngine
    from anytalk_rt.train_distill.teacher.speech.engine_piper import PiperEngine

    return {"piper": PiperEngine, "espeak": EspeakEngine, "flite": FliteEngine,
            "festival": FestivalEngine}


ENGINE_NAMES: tuple[str, ...] = ("piper", "espeak", "flite", "festival")


def get_engine(name: str) -> Engine:
    """Engine object by name (it may still be unavailable: check :meth:`Engine.available`)."""
    from anytalk_rt.errors import AnyTalkError

    factories = _factories()
    if name not in factories:
        raise AnyTalkError(f"unknown TTS engine {name!r}: choose from {', '.join(factories)}")
    return factories[name]()


def available_engines(names: list[str] | None = None, quiet: bool = False) -> list[Engine]:
    """The engines that run here, in preference order; skipped ones get a message on stderr."""
    out = []
    for name in names or list(ENGINE_NAMES):
        eng = get_engine(name)
        if eng.available():
            out.append(eng)
        elif not quiet:
            print(f"note: skipping TTS engine {name}: {eng.unavailable_reason()}", file=sys.stderr)
    return out
