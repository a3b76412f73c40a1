"""User-facing errors: one line that says what is wrong and how to fix it."""
from __future__ import annotations


class AnyTalkError(Exception):
    """An error caused by the user's input or environment.

    The CLI prints ``error: <message>`` and exits with :attr:`exit_code`; it never
    shows a traceback for these.
    """

    exit_code = 2


class RigError(AnyTalkError):
    """A rig file is missing, unreadable or unusable."""


class AudioError(AnyTalkError):
    """An audio file is missing, empty, corrupt or unusable."""


class ModelError(AnyTalkError):
    """A model file is missing, not ONNX or does not match its card."""


class MissingDependency(AnyTalkError):
    """An optional package is needed; the message names the extra to install."""


def require(module: str, extra: str):
    """Import an optional module or raise :class:`MissingDependency` with an install hint."""
    import importlib

    from anytalk_rt.extras import CHECKOUT_HINT

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependency(
            f"this command needs the '{module}' package: pip install 'anytalk-rt[{extra}]' "
            f"(from a source checkout: {CHECKOUT_HINT})"
        ) from exc
