"""Retargeting fixtures: VRM files written by the tests, rig variants, retargeted models.

* :func:`write_vrm` writes a rig as a ``.vrm`` (GLB via ``write_glb`` plus the VRM 0.x
  ``blendShapeMaster`` or VRM 1.0 ``VRMC_vrm.expressions`` JSON). VRM 0.x avatars face -Z,
  so the rig is turned 180 degrees about Y before writing (the loader turns it back).
* :data:`VRM_GROUPS`: A/I/U/E/O/Blink expressions over ``second_rig``'s morphs.
* :func:`rig_subset`: a copy of a rig with only some shapes (optionally a new neutral).
* ``retargeted_pair`` (session): ``random_run`` retargeted with ``tiny_teacher_set`` onto the
  built-in rig (the reference) and onto ``second_rig``; paths of both model folders.
"""
from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np
import pytest

#: name -> (VRM0 preset, VRM1 preset, {second_rig morph: weight 0..1})
VRM_GROUPS: dict[str, tuple[str, str, dict[str, float]]] = {
    "A": ("a", "aa", {"Mouth_Open": 1.0, "LowerLip_Drop": 0.3}),
    "I": ("i", "ih", {"Wide": 0.8, "Mouth_Open": 0.15}),
    "U": ("u", "ou", {"Pucker_Lips": 1.0}),
    "E": ("e", "ee", {"Wide": 0.5, "Mouth_Open": 0.4}),
    "O": ("o", "oh", {"Funnel": 1.0, "Mouth_Open": 0.6}),
    "Blink": ("blink", "blink", {"Blink": 1.0}),
}


def _turned(rig):
    from anytalk_rt.rig import Rig

    f = np.array([-1.0, 1.0, -1.0])
    return Rig(neutral=rig.neutral * f, deltas=rig.deltas * f, names=rig.names, faces=rig.faces,
               landmark_vertices=rig.landmark_vertices, rig_id=rig.rig_id)


def vrm_extension(version: str, names: list[str], groups: dict, custom: dict | None = None) -> dict:
    """The VRM extension JSON binding ``groups`` (name -> (p0, p1, {morph: w})) over ``names``."""
    custom = custom or {}
    if version == "0.x":
        items = [{"name": g, "presetName": p0,
                  "binds": [{"mesh": 0, "index": names.index(m), "weight": 100.0 * w} for m, w in mix.items()],
                  "materialValues": [], "isBinary": False}
                 for g, (p0, _p1, mix) in groups.items()]
        items += [{"name": g, "presetName": "unknown",
                   "binds": [{"mesh": 0, "index": names.index(m), "weight": 100.0 * w} for m, w in mix.items()]}
                  for g, mix in custom.items()]
        return {"VRM": {"specVersion": "0.0", "blendShapeMaster": {"blendShapeGroups": items}}}
    preset = {p1: {"morphTargetBinds": [{"node": 0, "index": names.index(m), "weight": w} for m, w in mix.items()],
                   "isBinary": False} for _g, (_p0, p1, mix) in groups.items()}
    cust = {g: {"morphTargetBinds": [{"node": 0, "index": names.index(m), "weight": w} for m, w in mix.items()]}
            for g, mix in custom.items()}
    return {"VRMC_vrm": {"specVersion": "1.0", "expressions": {"preset": preset, "custom": cust}}}


def write_vrm(path, rig, version: str = "0.x", groups: dict | None = None, custom: dict | None = None) -> Path:
    """Write ``rig`` as a ``.vrm`` GLB with expression groups (see the module docstring)."""
    from fixtures_rig import write_glb

    path = Path(path)
    src = _turned(rig) if version == "0.x" else rig
    tmp = path.with_suffix(".gltf")
    write_glb(tmp, src, node_scale=2.0, fmt="gltf")
    doc = json.loads(tmp.read_text())
    tmp.unlink()
    blob = base64.b64decode(doc["buffers"][0].pop("uri").split(",", 1)[1])
    doc["extensionsUsed"] = ["VRM" if version == "0.x" else "VRMC_vrm"]
    doc["extensions"] = vrm_extension(version, list(rig.names), VRM_GROUPS if groups is None else groups,
                                      custom)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(blob))
    out += struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(out)
    return path


def rig_subset(rig, names: list[str], neutral_offset: dict[str, float] | None = None, rig_id: str = "subset"):
    """A rig with only ``names``; ``neutral_offset`` (shape -> weight) is baked into the neutral."""
    from anytalk_rt.rig import Rig

    neutral = rig.neutral.astype(np.float64).copy()
    for n, w in (neutral_offset or {}).items():
        neutral += w * rig.deltas[rig.names.index(n)]
    return Rig(neutral=neutral, deltas=np.stack([rig.deltas[rig.names.index(n)] for n in names]),
               names=names, faces=rig.faces, landmark_vertices=rig.landmark_vertices, rig_id=rig_id,
               source=f"{rig_id} (test rig)")


@pytest.fixture(scope="session")
def retargeted_pair(tmp_path_factory, random_run, tiny_teacher_set, builtin_rig, second_rig):
    """(reference model folder on the built-in rig, model folder on second_rig, their reports)."""
    from anytalk_rt.export.retarget import retarget
    from anytalk_rt.export.retarget_config import RetargetConfig

    root = tmp_path_factory.mktemp("retarget")
    # minutes=0: exactly min_steps steps, so the fit does not depend on the machine's speed.
    # random_run's Audio2Feat carries no speech, so fit on the teacher's features only, and
    # without the sealing, closure and opening cues (they correct a trained Audio2Feat's errors).
    cfg = RetargetConfig(minutes=0.0, min_steps=1500, max_steps=1500, audio_pass=False, seal_weight=0.0,
                         close_weight=0.0, open_weight=0.0)
    ref = retarget(builtin_rig, tiny_teacher_set, root / "ref", random_run, cfg, progress=False)
    tgt = retarget(second_rig, tiny_teacher_set, root / "second", random_run, cfg, progress=False)
    return ref.out_dir, tgt.out_dir, ref.report, tgt.report
