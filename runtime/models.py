"""Finding student models: the built-in ones shipped in the package, or a user's path.

The package ships ``anytalk_rt/models/default.onnx`` (lookahead <= 100 ms) and
``anytalk_rt/models/lowlatency.onnx`` (20 ms lookahead; default.onnx has 50 ms), each with its ``.json`` card.
"""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from anytalk_rt.errors import ModelError

#: Built-in model name -> file name inside ``anytalk_rt/models``.
BUILTIN_MODELS = {"default": "default.onnx", "lowlatency": "lowlatency.onnx"}


def builtin_model_path(name: str = "default") -> Path:
    """Path of a built-in model (``"default"`` or ``"lowlatency"``); ModelError if absent."""
    if name not in BUILTIN_MODELS:
        raise ModelError(f"unknown built-in model {name!r} (choose from {', '.join(BUILTIN_MODELS)})")
    path = Path(str(resources.files("anytalk_rt") / "models" / BUILTIN_MODELS[name]))
    if not path.is_file():
        raise ModelError(f"the built-in '{name}' model is missing from this installation ({path}); "
                         "reinstall anytalk-rt or pass --model PATH")
    return path


def available_builtin_models() -> dict[str, Path]:
    """The built-in models present in this installation."""
    out = {}
    for name, fname in BUILTIN_MODELS.items():
        path = Path(str(resources.files("anytalk_rt") / "models" / fname))
        if path.is_file():
            out[name] = path
    return out


def resolve_model(spec: str | os.PathLike | None = None) -> Path:
    """``None``/built-in name -> built-in model; a ``.onnx`` file; or a folder holding one.

    A folder is searched for ``model.onnx``, then ``default.onnx``, then its only ``.onnx``.
    """
    if spec is None:
        return builtin_model_path("default")
    if isinstance(spec, str) and spec in BUILTIN_MODELS and not Path(spec).exists():
        return builtin_model_path(spec)
    path = Path(spec)
    if path.is_dir():
        for name in ("model.onnx", "default.onnx"):
            if (path / name).is_file():
                return path / name
        found = sorted(path.glob("*.onnx"))
        if len(found) == 1:
            return found[0]
        raise ModelError(f"{path}: folder holds {len(found)} .onnx files; pass the model file itself")
    if not path.is_file():
        raise ModelError(f"{path}: model file not found (use an exported .onnx, or leave --model out "
                         "for the built-in model)")
    return path
