"""Named crash points, so kill/resume tests stop a process at an exact place instead of after a sleep.

With ``ANYTALK_RT_CRASH_AT=NAME:N`` in the environment the process SIGKILLs itself the N-th
time it reaches :func:`crash_point` ``(NAME)``: no cleanup, no ``finally``, as a real kill
would leave it. Unset (always, outside tests), a crash point costs one dictionary lookup.
"""
from __future__ import annotations

import os
import signal
from collections import Counter

ENV = "ANYTALK_RT_CRASH_AT"
_passed: Counter = Counter()


def crash_point(name: str) -> None:
    """Kill this process here (SIGKILL) on the N-th pass when ``$ANYTALK_RT_CRASH_AT`` is ``name:N``."""
    spec = os.environ.get(ENV)
    if not spec:
        return
    target, _, count = spec.rpartition(":")
    if target != name:
        return
    _passed[name] += 1
    if str(_passed[name]) == count.strip():
        os.kill(os.getpid(), signal.SIGKILL)
