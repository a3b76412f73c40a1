"""The one way AnyTalk-RT imports onnxruntime: with onnxruntime's telemetry turned off.

Official onnxruntime wheels for Linux and macOS carry Microsoft's 1DS telemetry (1.32 does).
Left on, the import itself writes a device id and an event queue (SQLite) to
``~/.cache/Microsoft/DeveloperTools/.onnxruntime/`` and queues a ``ProcessInfo`` event for
upload; sessions add usage events. onnxruntime reads its opt-out, the environment variable
``ORT_DISABLE_TELEMETRY``, once, when the library initialises, so it is set here before the
first import; with it nothing is written or sent. A user who wants to share telemetry with
Microsoft sets ``ORT_DISABLE_TELEMETRY=0``. ``disable_telemetry_events()`` also suppresses the
per-session events when something else imported onnxruntime first (too late for the opt-out).
"""
from __future__ import annotations

import os

#: onnxruntime's own switch; "1"/"true" = collect nothing (README "Privacy")
TELEMETRY_ENV = "ORT_DISABLE_TELEMETRY"


def telemetry_opted_in() -> bool:
    """True when the user asked for onnxruntime's telemetry (``ORT_DISABLE_TELEMETRY=0``)."""
    return os.environ.get(TELEMETRY_ENV, "1").strip().lower() in ("0", "false", "no", "off")


def import_onnxruntime():
    """``import onnxruntime`` with its telemetry off unless the user opted in; returns the module."""
    os.environ.setdefault(TELEMETRY_ENV, "1")
    import onnxruntime

    if not telemetry_opted_in():
        onnxruntime.disable_telemetry_events()
    return onnxruntime
