"""ARKit blendshape names, spelling normalisation and the Live Link Face CSV layout.

Rigs spell ARKit names in many ways (``mouthSmile_L``, ``mouthSmileLeft``,
``MouthSmileLeft``, ``mouth_smile_left``). :func:`canonical_key` reduces all of them to
one key so names can be matched case-insensitively with ``_L/_R`` == ``Left/Right``.
"""
from __future__ import annotations

import re
from typing import Iterable, Sequence

#: The 52 ARKit blendshapes in Apple's order.
ARKIT_52: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
    "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft",
    "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
    "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)

#: Head and eye rotation columns that follow the 52 shapes in Live Link Face files.
LLF_HEAD_EYE: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)


def pascal(name: str) -> str:
    """``jawOpen`` -> ``JawOpen`` (the perfect-sync / Live Link spelling)."""
    return name[:1].upper() + name[1:]


def _llf_shape_order() -> tuple[str, ...]:
    # Live Link Face swaps JawRight/JawLeft and MouthRight/MouthLeft relative to Apple's order.
    order = list(ARKIT_52)
    for a, b in (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")):
        i, j = order.index(a), order.index(b)
        order[i], order[j] = order[j], order[i]
    return tuple(order)


#: ARKit names (camelCase) in the order Live Link Face writes them.
LLF_SHAPE_ORDER: tuple[str, ...] = _llf_shape_order()

#: Exact header of a Live Link Face CSV export.
LLF_CSV_COLUMNS: tuple[str, ...] = (
    ("Timecode", "BlendshapeCount") + tuple(pascal(n) for n in LLF_SHAPE_ORDER) + LLF_HEAD_EYE
)

#: Number of values after ``BlendshapeCount`` in a Live Link row / packet.
LLF_VALUE_COUNT = 61

_SIDE_SUFFIX = re.compile(r"(?:[_.\- ]?)(l|r|left|right)$", re.IGNORECASE)
_KEY_INDEX: dict[str, str] = {}


def canonical_key(name: str) -> str:
    """Reduce a blendshape name to a spelling-independent key.

    Case, separators and the side suffix style are ignored: ``mouthSmile_L``,
    ``MouthSmileLeft``, ``mouth_smile_left`` and ``MOUTHSMILE.L`` all give
    ``mouthsmileleft``. Common exporter prefixes such as ``blendShape1.`` or
    ``ARKit_`` are stripped.
    """
    s = name.strip()
    if "." in s and not s.lower().endswith((".l", ".r")):
        s = s.rsplit(".", 1)[-1]  # "blendShape1.jawOpen" -> "jawOpen"
    s = re.sub(r"^(arkit|bs|blendshape)[_\-]", "", s, flags=re.IGNORECASE)
    m = _SIDE_SUFFIX.search(s)
    side = ""
    if m:
        tag = m.group(1).lower()
        stem = s[: m.start()]
        # Only treat a bare "l"/"r" as a side when it was separated or capitalised,
        # so names like "eyeWideL" work but words ending in "r" are untouched.
        if tag in ("left", "right") or m.group(0)[:1] in "_.- " or m.group(1).isupper():
            side = "left" if tag.startswith("l") else "right"
            s = stem
    key = re.sub(r"[^a-z0-9]", "", s.lower()) + side
    return key


def arkit_name(name: str) -> str | None:
    """Return the canonical ARKit name for ``name`` or ``None`` if it is not an ARKit shape."""
    if not _KEY_INDEX:
        _KEY_INDEX.update({canonical_key(n): n for n in ARKIT_52})
    return _KEY_INDEX.get(canonical_key(name))


def match_arkit(names: Sequence[str]) -> dict[str, int]:
    """Map each ARKit name covered by ``names`` to its index in ``names``.

    The first spelling wins when a rig has duplicates.
    """
    found: dict[str, int] = {}
    for i, n in enumerate(names):
        a = arkit_name(n)
        if a is not None and a not in found:
            found[a] = i
    return found


def reorder_to(names_from: Sequence[str], names_to: Iterable[str]) -> list[int | None]:
    """Indices into ``names_from`` for each of ``names_to`` (``None`` where absent), by canonical key."""
    index = {canonical_key(n): i for i, n in reversed(list(enumerate(names_from)))}
    return [index.get(canonical_key(n)) for n in names_to]


#: Shapes that move the mouth, jaw or cheeks: the default solver mask.
SPEECH_SHAPES: tuple[str, ...] = tuple(
    n for n in ARKIT_52 if n.startswith(("jaw", "mouth")) or n in ("cheekPuff", "tongueOut")
)

#: Shapes that open the mouth; a rig needs at least one of them to speak.
MOUTH_OPENING_SHAPES: tuple[str, ...] = ("jawOpen", "mouthLowerDownLeft", "mouthLowerDownRight",
                                         "mouthUpperUpLeft", "mouthUpperUpRight")
