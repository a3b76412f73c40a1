"""Shared plumbing of the option dataclasses (solver, student, training, augmentation, card).

Every config round-trips through plain JSON (``to_dict``/``from_dict``) and refuses keys
it does not know, so a typo in a config file is an error rather than a silent default.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from anytalk_rt.errors import AnyTalkError


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON-able dict of every field of a dataclass instance (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def read_json_file(path: str | os.PathLike, what: str,
                   error: type[AnyTalkError] = AnyTalkError) -> Any:
    """The parsed JSON of ``path``; a missing, unreadable or malformed file raises ``error``
    with one line naming the file and ``what`` it should hold (e.g. ``"name map"``)."""
    p = Path(path)
    try:
        return json.loads(p.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise error(f"{p}: {what} file not found") from None
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise error(f"{p}: {what} is not valid JSON ({exc})") from None


def check_config_keys(cls: type, data: Any, what: str,
                      error: type[AnyTalkError] = AnyTalkError) -> dict[str, Any]:
    """Return ``data`` if it is a dict whose keys are all fields of ``cls``, else raise ``error``.

    ``what`` names the config in the message (e.g. ``"training config"``).
    """
    if not isinstance(data, dict):
        raise error(f"{what} must be a JSON object, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise error(f"{what}: unknown key(s) {unknown}; known: {sorted(known)}")
    return data
