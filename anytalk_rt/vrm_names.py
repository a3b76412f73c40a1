"""VRM preset expression names, VRM 0.x and 1.0: the one home of these spellings.

The VRM loader (:mod:`anytalk_rt.vrm`), the VMC sink (:mod:`anytalk_rt.runtime.sinks.vmc`)
and the post-processing (:mod:`anytalk_rt.runtime.postprocess`) all read them from here.
Presets are kept in the VRM 0.x vocabulary, lower case (``a i u e o blink blink_l
blink_r joy angry sorrow fun lookup ...``); VRM 1.0 names (``aa ih ou ee oh blinkLeft
happy ...``) map onto it.
"""
from __future__ import annotations

#: VRM 1.0 preset name (lower case) -> the VRM 0.x preset vocabulary used here (lower case).
V1_TO_V0 = {"aa": "a", "ih": "i", "ou": "u", "ee": "e", "oh": "o", "blink": "blink",
            "blinkleft": "blink_l", "blinkright": "blink_r", "happy": "joy", "angry": "angry",
            "sad": "sorrow", "relaxed": "fun", "surprised": "surprised", "lookup": "lookup",
            "lookdown": "lookdown", "lookleft": "lookleft", "lookright": "lookright",
            "neutral": "neutral"}
#: VRM 0.x preset -> the display name VRM 0.x applications use for it (VMC ``Blend/Val``).
VRM0_PRESET_NAMES = {"a": "A", "i": "I", "u": "U", "e": "E", "o": "O", "blink": "Blink",
                     "blink_l": "Blink_L", "blink_r": "Blink_R", "joy": "Joy", "angry": "Angry",
                     "sorrow": "Sorrow", "fun": "Fun", "lookup": "LookUp", "lookdown": "LookDown",
                     "lookleft": "LookLeft", "lookright": "LookRight", "neutral": "Neutral"}
#: VRM 1.0 presets with no VRM 0.x preset, as VMC receivers spell them.
VRM1_ONLY_NAMES = {"surprised": "Surprised"}
#: Vowel presets: the mouth shapes of speech.
VOWEL_PRESETS = ("a", "i", "u", "e", "o")
#: Vowel presets that open the jaw (``i``/``u`` barely do on most avatars).
OPENING_PRESETS = ("a", "o", "e")
#: Blink presets (VRM 0.x vocabulary).
BLINK_PRESETS = ("blink", "blink_l", "blink_r")
#: Vowel names of either version, lower case (``a`` ... ``o``, ``aa`` ... ``oh``).
VOWEL_NAMES = VOWEL_PRESETS + tuple(v1 for v1, v0 in V1_TO_V0.items()
                                    if v0 in VOWEL_PRESETS and v1 != v0)
#: Blink names of either version, lower case.
BLINK_NAMES = BLINK_PRESETS + tuple(v1 for v1, v0 in V1_TO_V0.items()
                                    if v0 in BLINK_PRESETS and v1 != v0)

#: The VRM0 vowels as VMC receivers spell them.
VMC_VOWELS = tuple(VRM0_PRESET_NAMES[p] for p in VOWEL_PRESETS)
#: The VRM0 presets a VMC sink always sends for ARKit frames, in this order.
VMC_PRESETS = VMC_VOWELS + tuple(VRM0_PRESET_NAMES[p] for p in
                                 ("blink_l", "blink_r", "joy", "angry", "sorrow", "fun"))


def vrm_preset_name(name: str) -> str | None:
    """The VRM0 preset spelling VMC receivers use for ``name``, or None if it is not a
    VRM 0.x / 1.0 preset (``aa`` -> ``A``, ``blink_l`` -> ``Blink_L``, ``happy`` -> ``Joy``)."""
    low = name.strip().lower()
    if low in VRM0_PRESET_NAMES:
        return VRM0_PRESET_NAMES[low]
    v0 = V1_TO_V0.get(low)
    if v0 is None:
        return None
    return VRM0_PRESET_NAMES.get(v0) or VRM1_ONLY_NAMES.get(v0)
