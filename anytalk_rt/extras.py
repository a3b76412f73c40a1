"""Which install extra brings which optional package: the hint a command prints when one is missing.

The extras themselves are declared in ``pyproject.toml``; this table maps the *import* names
(which differ from the distribution names: ``cv2`` is ``opencv-python-headless``) to them, and
``tests/test_cli_extras.py`` checks the two agree.
"""
from __future__ import annotations

#: import name -> (distribution in pyproject, the extra to suggest: one that installs it)
OPTIONAL_PACKAGES: dict[str, tuple[str, str]] = {
    "torch": ("torch", "train"),
    "librosa": ("librosa", "train"),
    "onnx": ("onnx", "train"),  # also in [teacher]; export needs it with torch
    "cv2": ("opencv-python-headless", "teacher"),
    "matplotlib": ("matplotlib", "teacher"),
    "pocketsphinx": ("pocketsphinx", "teacher"),
    "piper": ("piper-tts", "teacher"),
    "numba": ("numba", "teacher"),
    "dlib": ("dlib-bin", "teacher"),
    "meshopt": ("meshopt", "teacher"),
    "openfacefx": ("openfacefx", "teacher"),
    "ray": ("ray", "cluster"),
    "websockets": ("websockets", "vtubestudio"),  # live --protocol vtubestudio
    "pytest": ("pytest", "test"),
}

#: how a source checkout gets every extra at once (scripts/install.sh)
CHECKOUT_HINT = "bash scripts/install.sh dev"


def install_hint(module: str | None) -> str | None:
    """``pip install 'anytalk-rt[EXTRA]'`` for a missing optional module, or None if not optional.

    ``module`` is ``ModuleNotFoundError.name`` (may be dotted: ``torch.nn`` counts as torch).
    """
    if not module:
        return None
    entry = OPTIONAL_PACKAGES.get(module.split(".")[0])
    if entry is None:
        return None
    extra = entry[1]
    return f"pip install 'anytalk-rt[{extra}]' (from a source checkout: {CHECKOUT_HINT})"


def missing_message(command: str, module: str) -> str | None:
    """One line saying that ``anytalk-rt COMMAND`` needs ``module`` and how to install it."""
    hint = install_hint(module)
    if hint is None:
        return None
    top = module.split(".")[0]
    dist = OPTIONAL_PACKAGES[top][0]
    name = top if dist == top else f"{top} ({dist})"
    return f"'anytalk-rt {command}' needs {name}, which this install lacks: {hint}"
