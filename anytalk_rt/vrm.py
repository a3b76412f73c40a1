"""VRM avatars (``.vrm``, VRM 0.x and 1.0): glTF morph targets plus expression groups.

A ``.vrm`` file is a GLB whose ``extensions`` say how the avatar's morph targets form
expressions:

* VRM 0.x: ``extensions.VRM.blendShapeMaster.blendShapeGroups[]`` with ``name``,
  ``presetName`` (``a i u e o blink blink_l blink_r joy angry sorrow fun lookup ...``,
  ``unknown`` for custom groups) and ``binds[] = {mesh, index, weight 0..100}``.
* VRM 1.0: ``extensions.VRMC_vrm.expressions.preset.<name>`` (``aa ih ou ee oh blink
  blinkLeft happy ...``) and ``.custom.<name>``, each with ``morphTargetBinds[] =
  {node, index, weight 0..1}``.

:func:`load_vrm` reads the file with :mod:`anytalk_rt.rig_io`'s glTF reader and, when the
avatar defines expressions, returns a :class:`VrmRig` whose shapes **are the
expressions** (each the weighted sum of its morph targets on the face mesh), so the
solver and the student drive what VRM applications (VSeeFace, Warudo, VNyan) animate.
A file without expressions gives the plain morph-target rig.

Orientation: VRM 0.x avatars face -Z; they are turned 180 degrees about Y so every rig
faces +Z (the frontal camera's convention). VRM 1.0 avatars already face +Z.

Landmark vertices come, in this order, from the ``landmark_vertices`` argument (68 ids
or a JSON file), or ``landmark_vertices`` in the face mesh's / node's glTF ``extras``;
otherwise the rig has none and :func:`anytalk_rt.landmarks.require_landmarks` says how
to add them (``anytalk-rt retarget`` also tries the automatic dlib assignment).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anytalk_rt.arkit import MOUTH_OPENING_SHAPES, SPEECH_SHAPES, arkit_name
from anytalk_rt.errors import RigError
from anytalk_rt.rig import Rig
from anytalk_rt.vrm_names import OPENING_PRESETS, V1_TO_V0, VOWEL_PRESETS, VRM0_PRESET_NAMES



@dataclass
class VrmExpression:
    """One VRM expression: its name, preset (VRM 0.x vocabulary or None) and morph binds.

    ``binds`` are ``(mesh index, morph target index, weight 0..1)``.
    """

    name: str
    preset: str | None
    binds: list[tuple[int, int, float]]


@dataclass
class VrmRig(Rig):
    """A rig whose shapes are VRM expressions (see the module docstring).

    Extra attributes: ``presets`` (per shape, VRM 0.x preset or None for custom groups),
    ``vrm_version`` (``"0.x"`` or ``"1.0"``), ``morph_names`` (the face mesh's morph
    targets) and ``binds`` (n_shapes, n_morphs) float32, the weight of each morph in each
    expression: ``deltas = binds @ morph_deltas``.
    """

    presets: list[str | None] = field(default_factory=list)
    vrm_version: str = "0.x"
    morph_names: list[str] = field(default_factory=list)
    binds: np.ndarray | None = None

    def speech_mask(self) -> np.ndarray:
        """Vowel presets (A I U E O / aa ih ou ee oh) plus custom groups named after ARKit
        mouth/jaw shapes (perfect-sync avatars); blinks, looks and emotions are left out."""
        mask = np.zeros(self.n_shapes, dtype=bool)
        for i, (n, p) in enumerate(zip(self.names, self.presets)):
            a = arkit_name(n)
            mask[i] = p in VOWEL_PRESETS or (p is None and a is not None and a in SPEECH_SHAPES)
        if not mask.any():
            return super().speech_mask()
        return mask & (np.abs(self.deltas).reshape(self.n_shapes, -1).max(axis=1) > 0)

    def opening_shapes(self) -> list[int]:
        """The ``A``/``aa`` preset first, then ``O`` and ``E``, then ARKit opening shapes."""
        found = [self.presets.index(p) for p in OPENING_PRESETS if p in self.presets]
        found += [i for i, n in enumerate(self.names)
                  if self.presets[i] is None and arkit_name(n) in MOUTH_OPENING_SHAPES]
        return found or super().opening_shapes()


# ---------------------------------------------------------------------------- parsing
def _num(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
        raise RigError(f"{where}: bind weight must be a number, got {x!r}")
    return float(x)


def _idx(x: Any, where: str, what: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise RigError(f"{where}: bind {what} must be a non-negative integer, got {x!r}")
    return x


def vrm_version(gltf_json: dict) -> str | None:
    """``"1.0"`` (VRMC_vrm), ``"0.x"`` (VRM) or ``None`` when the glTF is no VRM."""
    ext = gltf_json.get("extensions") or {}
    if "VRMC_vrm" in ext:
        return "1.0"
    if "VRM" in ext:
        return "0.x"
    return None


def vrm_expressions(gltf_json: dict, source: str = "vrm") -> list[VrmExpression]:
    """The expressions a VRM glTF defines, binds expressed as (mesh, morph, weight 0..1)."""
    ext = gltf_json.get("extensions") or {}
    version = vrm_version(gltf_json)
    out: list[VrmExpression] = []
    if version == "0.x":
        groups = ((ext["VRM"].get("blendShapeMaster") or {}).get("blendShapeGroups")) or []
        if not isinstance(groups, list):
            raise RigError(f"{source}: VRM blendShapeGroups must be a list")
        for k, g in enumerate(groups):
            where = f"{source}: VRM blendShapeGroups[{k}]"
            if not isinstance(g, dict):
                raise RigError(f"{where} is not an object")
            preset = str(g.get("presetName") or "unknown").lower()
            preset = None if preset == "unknown" else preset
            name = str(g.get("name") or "") or VRM0_PRESET_NAMES.get(preset or "", f"group{k}")
            if preset in VRM0_PRESET_NAMES:
                name = VRM0_PRESET_NAMES[preset]  # what VRM 0.x receivers call it
            binds = [(_idx(b.get("mesh"), where, "mesh"), _idx(b.get("index"), where, "index"),
                      _num(b.get("weight", 100), where) / 100.0) for b in g.get("binds") or []]
            out.append(VrmExpression(name, preset, binds))
    elif version == "1.0":
        exprs = ext["VRMC_vrm"].get("expressions") or {}
        nodes = gltf_json.get("nodes", [])
        for kind in ("preset", "custom"):
            for name, e in (exprs.get(kind) or {}).items():
                where = f"{source}: VRMC_vrm expressions.{kind}.{name}"
                if not isinstance(e, dict):
                    raise RigError(f"{where} is not an object")
                binds = []
                for b in e.get("morphTargetBinds") or []:
                    ni = _idx(b.get("node"), where, "node")
                    mesh = nodes[ni].get("mesh") if ni < len(nodes) else None
                    if mesh is None:
                        raise RigError(f"{where}: bind node {ni} has no mesh")
                    binds.append((int(mesh), _idx(b.get("index"), where, "index"),
                                  _num(b.get("weight", 1.0), where)))
                preset = V1_TO_V0.get(name.lower(), name.lower()) if kind == "preset" else None
                out.append(VrmExpression(str(name), preset, binds))
    return out


# ---------------------------------------------------------------------------- loading
def _turn_y180(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, np.float64) * np.array([-1.0, 1.0, -1.0])


def load_vrm(path: str | os.PathLike, landmark_vertices: str | os.PathLike | Sequence[int] | None = None,
             groups: bool = True) -> Rig:
    """Load a ``.vrm`` avatar; its expressions become the shapes (see the module docstring).

    ``groups=False`` (or an avatar without expressions) gives the face mesh's morph
    targets as shapes. Expressions that bind no morph of the face mesh are dropped;
    binds to other meshes (teeth, tongue) are ignored because the rig has one face mesh.
    """
    from anytalk_rt.gltf_read import gltf_rig, read_gltf
    from anytalk_rt.landmark_ids import with_landmark_ids

    path = Path(path)
    doc = read_gltf(path)
    version = vrm_version(doc.json)
    if version is None:
        raise RigError(f"{path}: no VRM extension (VRM or VRMC_vrm) in this file; load it as .glb "
                       "or export it as VRM")
    base, face_node = gltf_rig(doc)
    if landmark_vertices is not None:
        base = with_landmark_ids(base, landmark_vertices)
    neutral, deltas = base.neutral, base.deltas
    extras = dict(base.extra_meshes)
    if version == "0.x":
        neutral, deltas = _turn_y180(neutral), _turn_y180(deltas)
        extras = {k: (_turn_y180(v), f) for k, (v, f) in extras.items()}
    rig_id = path.stem
    exprs = vrm_expressions(doc.json, str(path)) if groups else []
    face_mesh = doc.json["nodes"][face_node]["mesh"]
    n_morph = base.n_shapes
    rows, names, presets = [], [], []
    for e in exprs:
        row = np.zeros(n_morph)
        for mesh, idx, w in e.binds:
            if mesh != face_mesh:
                continue
            if idx >= n_morph:
                raise RigError(f"{path}: expression '{e.name}' binds morph target {idx} but the face "
                               f"mesh has {n_morph}")
            row[idx] += w
        if not row.any() or e.name in names:
            continue
        rows.append(row)
        names.append(e.name)
        presets.append(e.preset)
    if not rows:
        return Rig(neutral=neutral, deltas=deltas, names=base.names, faces=base.faces,
                   landmark_vertices=base.landmark_vertices, extra_meshes=extras,
                   rig_id=rig_id, source=str(path))
    binds = np.stack(rows).astype(np.float32)
    group_deltas = np.tensordot(binds.astype(np.float64), np.asarray(deltas, np.float64), axes=([1], [0]))
    return VrmRig(neutral=neutral, deltas=group_deltas, names=names, faces=base.faces,
                  landmark_vertices=base.landmark_vertices, extra_meshes=extras, rig_id=rig_id,
                  source=str(path), presets=presets, vrm_version=version,
                  morph_names=list(base.names), binds=binds)
