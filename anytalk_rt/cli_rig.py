"""``anytalk-rt rig info PATH``: what a rig contains and what would make it speak badly."""
from __future__ import annotations

import argparse
import json

from anytalk_rt.errors import RigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``rig`` sub-commands."""
    sub = parser.add_subparsers(dest="rig_command", metavar="ACTION")
    info = sub.add_parser("info", help="vertices, shapes, ARKit coverage, bounding box, warnings")
    info.add_argument("rig", metavar="PATH", help="a .glb/.gltf, .npz, an OBJ folder, or 'builtin'")
    info.add_argument("--landmark-vertices", metavar="JSON", default=None,
                      help="JSON file with 68 iBUG vertex ids overriding the rig's own")
    info.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def rig_summary(rig) -> dict:
    """Machine-readable description of a rig (what ``rig info --json`` prints)."""
    from anytalk_rt.arkit import ARKIT_52

    cov = rig.arkit_coverage()
    lo, hi = rig.neutral.min(0), rig.neutral.max(0)
    return {
        "source": rig.source,
        "rig_id": rig.rig_id,
        "vertices": rig.n_vertices,
        "triangles": int(rig.faces.shape[0]),
        "shapes": rig.n_shapes,
        "shape_names": list(rig.names),
        "arkit_covered": len(cov),
        "arkit_missing": [n for n in ARKIT_52 if n not in cov],
        "non_arkit_shapes": [n for i, n in enumerate(rig.names) if i not in set(cov.values())],
        "bbox_min": [round(float(v), 6) for v in lo],
        "bbox_max": [round(float(v), 6) for v in hi],
        "extra_meshes": {k: int(v.shape[0]) for k, (v, _) in rig.extra_meshes.items()},
        "landmarks": rig.landmark_vertices is not None,
        "warnings": rig.warnings(),
    }


def _text(s: dict) -> str:
    lines = [
        f"rig        {s['source'] or s['rig_id']} (id '{s['rig_id']}')",
        f"vertices   {s['vertices']}",
        f"triangles  {s['triangles']}",
        f"shapes     {s['shapes']}",
        f"ARKit      {s['arkit_covered']}/52 covered"
        + (f"; missing: {', '.join(s['arkit_missing'])}" if s["arkit_missing"] else ""),
    ]
    if s["non_arkit_shapes"]:
        extra = s["non_arkit_shapes"]
        lines.append(f"other      {len(extra)}: {', '.join(extra[:12])}" + (" ..." if len(extra) > 12 else ""))
    lo, hi = s["bbox_min"], s["bbox_max"]
    size = [b - a for a, b in zip(lo, hi)]
    lines.append("bbox       min ({:.4g}, {:.4g}, {:.4g})  max ({:.4g}, {:.4g}, {:.4g})  size ({:.4g}, {:.4g}, {:.4g})"
                 .format(*lo, *hi, *size))
    if s["extra_meshes"]:
        lines.append("extra      " + ", ".join(f"{k} ({n} vertices)" for k, n in s["extra_meshes"].items()))
    lines.append(f"landmarks  {'68 iBUG vertex ids' if s['landmarks'] else 'none'}")
    for w in s["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``rig info``; user errors raise :class:`RigError` (the CLI prints one line, exit 2)."""
    if getattr(args, "rig_command", None) != "info":
        raise RigError("missing action: use 'anytalk-rt rig info PATH'")
    from anytalk_rt.rig_io import load_rig

    rig = load_rig(args.rig, landmark_vertices=args.landmark_vertices)
    s = rig_summary(rig)
    print(json.dumps(s) if args.json else _text(s))
    return 0
