"""The mouth and jaw channels the VMC merge relay takes over: the one home of that set.

A face tracker's ``/VMC/Ext/Blend/Val`` message is *ours* when its name is

* an ARKit mouth or jaw shape (:data:`MOUTH_ARKIT`: every ARKit name starting with
  ``jaw`` or ``mouth``, 27 shapes), in any spelling (``JawOpen``, ``jawOpen``,
  ``mouthSmile_L``; matched by :func:`anytalk_rt.arkit.arkit_name`), or
* a VRM vowel preset (:data:`anytalk_rt.vrm_names.VMC_VOWELS` ``A I U E O``, or the VRM
  1.0 ``aa ih ou ee oh``; matched by :func:`anytalk_rt.vrm_names.vrm_preset_name`).

Everything else (blinks, eye look, squint, brows, cheeks, nose, tongue, other presets,
custom names) stays the tracker's. :class:`MouthValues` turns one of our frames into the
value of each such channel: for ARKit frames the ARKit weight itself and the VRM0 vowel
of :mod:`anytalk_rt.runtime.sinks.vrm0`; for models with their own shape names (e.g.
retargeted to a VRM's expressions) the columns whose names are in the set.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from anytalk_rt.runtime.sinks.base import is_arkit_layout
from anytalk_rt.runtime.sinks.vrm0 import vrm0_presets_list

from anytalk_rt.arkit import ARKIT_52, arkit_name, pascal
from anytalk_rt.vrm_names import VMC_VOWELS, vrm_preset_name

#: ARKit shapes (camelCase, Apple's order) that the relay replaces with ours.
MOUTH_ARKIT: tuple[str, ...] = tuple(n for n in ARKIT_52 if n.startswith(("jaw", "mouth")))

_MOUTH_ARKIT_SET = frozenset(MOUTH_ARKIT)


def mouth_key(name: str) -> str | None:
    """The channel ``name`` stands for when it is a mouth/jaw channel, else None.

    ARKit names give their camelCase spelling (``JawOpen`` -> ``jawOpen``), vowel presets
    their VRM0 spelling (``aa`` -> ``A``)."""
    a = arkit_name(name)
    if a is not None:
        return a if a in _MOUTH_ARKIT_SET else None
    p = vrm_preset_name(name)
    return p if p in VMC_VOWELS else None


class MouthValues:
    """Our value of each mouth channel, from a live frame (see the module docstring).

    :attr:`keys` lists the channels (:func:`mouth_key` spellings) in slot order,
    :meth:`slot` maps a tracker's name to its slot (None: not ours), :meth:`values`
    gives the slot values of one frame and :attr:`send_names` the names the relay
    sends on its own when the tracker is silent."""

    def __init__(self, shape_names: Sequence[str] = ARKIT_52, vmc_shapes: str = "both"):
        names = list(shape_names)
        self.arkit = is_arkit_layout(names)
        if self.arkit:
            self._cols = np.array([ARKIT_52.index(n) for n in MOUTH_ARKIT], dtype=np.int64)
            self.keys = list(MOUTH_ARKIT) + list(VMC_VOWELS)
            vowels = list(VMC_VOWELS) if vmc_shapes in ("both", "vrm") else []
            arkit = [pascal(n) for n in MOUTH_ARKIT] if vmc_shapes in ("both", "arkit") else []
            self.send_names = vowels + arkit
            self._send_slots = [self.keys.index(mouth_key(n)) for n in self.send_names]
        else:
            seen: dict[str, int] = {}
            for i, n in enumerate(names):
                k = mouth_key(n)
                if k is not None and k not in seen:
                    seen[k] = i
            self._cols = np.array(list(seen.values()), dtype=np.int64)
            self.keys = list(seen)
            # The model's own names, spelt as the VMC sink spells them.
            own = {k: vrm_preset_name(names[i]) or names[i] for k, i in seen.items()}
            self.send_names = [own[k] for k in self.keys
                               if vmc_shapes != "vrm" or k in VMC_VOWELS]
            self._send_slots = [self.keys.index(mouth_key(n)) for n in self.send_names]
        self._index = {k: i for i, k in enumerate(self.keys)}

    def slot(self, name: str) -> int | None:
        """Slot of a tracker's channel ``name``, or None when it is not one we replace."""
        k = mouth_key(name)
        return None if k is None else self._index.get(k)

    def values(self, weights: np.ndarray) -> list[float]:
        """Slot values (Python floats in [0, 1]) of one frame's weights."""
        w = np.asarray(weights, dtype=np.float32)
        out = np.clip(w[self._cols], 0.0, 1.0).tolist()
        if self.arkit:
            out += vrm0_presets_list(w.tolist())[:len(VMC_VOWELS)]
        return out

    def send_values(self, slot_values: Sequence[float]) -> list[float]:
        """The values of :attr:`send_names` from :meth:`values`."""
        return [slot_values[s] for s in self._send_slots]
