#!/usr/bin/env python3
"""Retarget check (issue 7): retarget to a new 50-shape character, time it, measure it on its rig.

Builds a "new character" from the built-in head that differs from it in every way the
retargeting must not depend on:

* **shape set**: the 52 ARKit shapes minus two that speech does not use (``tongueOut``,
  ``cheekPuff``), renamed to a game-style spelling (``mouthSmileLeft`` -> ``Mouth_Smile_L``)
  and stored in alphabetical order: 50 shapes;
* **topology**: 1-to-4 midpoint subdivision (:func:`anytalk_rt.remesh.subdivide_rig`) and a
  seeded shuffle of the vertex order;
* **scale and orientation**: x3, turned a little (8 deg yaw, -5 deg pitch, 3 deg roll) and
  moved up, carried by the glTF node transform as an exporter would write it;

writes it as ``OUT_DIR/new_character.glb`` (:func:`anytalk_rt.gltf_write.write_gltf`, with
its 68 landmark vertex ids in the mesh extras unless ``--auto-landmarks``), then runs, as a
user would::

    anytalk-rt retarget --rig new_character.glb --data SET --out OUT_DIR/model      (timed)
    anytalk-rt eval --model OUT_DIR/model --data SET --model-rig new_character.glb --json
    anytalk-rt eval --model default --data SET --json                               (reference)

and prints a table and one JSON object: retarget wall-clock minutes, and closure / opening /
silence / lip-gap jerk relative to the teacher / lip-gap correlation with the teacher, of the
retargeted model on the new rig next to the default model on the built-in rig, against the
issue's targets (retarget <= 10 min; closure >= 95 %, opening >= 95 %, silence >= 98 %).
The JSON is also written to ``OUT_DIR/retarget_check.json``, the two eval reports next to it.

Example (quick, a few minutes)::

    python3 scripts/retarget_check.py --data /work/sets/phonetic1600 --out-dir /tmp/rc --max-clips 40
"""
from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

#: ARKit shapes the new character leaves out (no lip-sync use).
DROPPED = ("tongueOut", "cheekPuff")
#: Issue 7's targets.
TARGETS = {"retarget_minutes": 10.0, "closure": 0.95, "opening": 0.95, "silence": 0.98}
SCALE = 3.0
ROTATION_DEG = (-5.0, 8.0, 3.0)  # about x (pitch), y (yaw), z (roll)
TRANSLATION = (0.0, 4.8, 0.3)


def game_name(arkit: str) -> str:
    """``mouthSmileLeft`` -> ``Mouth_Smile_L``, ``jawOpen`` -> ``Jaw_Open`` (game-engine spelling)."""
    parts = re.findall(r"[A-Z]?[a-z]+", arkit)
    return "_".join({"Left": "L", "Right": "R"}.get(p.capitalize(), p.capitalize()) for p in parts)


def rotation_quaternion(deg_xyz: tuple[float, float, float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of rotations about x, then y, then z (degrees)."""
    q = np.array([0.0, 0.0, 0.0, 1.0])
    for axis, deg in enumerate(deg_xyz):
        h = math.radians(deg) / 2
        r = np.zeros(4)
        r[axis], r[3] = math.sin(h), math.cos(h)
        # q <- r * q (apply r after q)
        x1, y1, z1, w1 = r
        x2, y2, z2, w2 = q
        q = np.array([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2])
    return q / np.linalg.norm(q)


def new_character(seed: int = 0, landmarks: bool = True):
    """The new character (world space) built from the built-in head (see the module docstring)."""
    from anytalk_rt.arkit import match_arkit
    from anytalk_rt.builtin import builtin_rig
    from anytalk_rt.gltf_write import quaternion_matrix
    from anytalk_rt.remesh import permute_vertices, subdivide_rig
    from anytalk_rt.rig import Rig

    base = builtin_rig()
    keep = [n for n in base.names if n not in DROPPED]
    order = sorted(keep, key=game_name)
    rig = Rig(neutral=base.neutral, deltas=np.stack([base.deltas[base.names.index(n)] for n in order]),
              names=[game_name(n) for n in order], faces=base.faces,
              landmark_vertices=base.landmark_vertices, rig_id="new_character")
    if len(match_arkit(rig.names)) != len(order):  # the spelling must still read as ARKit
        raise SystemExit("error: game-style names lost their ARKit meaning (bug in game_name)")
    rig = subdivide_rig(rig)
    rig = permute_vertices(rig, np.random.default_rng(seed).permutation(rig.n_vertices))
    rot = quaternion_matrix(rotation_quaternion(ROTATION_DEG))
    t = np.asarray(TRANSLATION)

    def place(p: np.ndarray) -> np.ndarray:
        return (SCALE * np.asarray(p, np.float64)) @ rot.T + t

    extra = {k: (place(v), f) for k, (v, f) in base.extra_meshes.items()}
    return Rig(neutral=place(rig.neutral), deltas=SCALE * rig.deltas.astype(np.float64) @ rot.T,
               names=rig.names, faces=rig.faces,
               landmark_vertices=rig.landmark_vertices if landmarks else None,
               extra_meshes=extra, rig_id="new_character", source="retarget_check")


def write_character(path: Path, seed: int = 0, landmarks: bool = True):
    """Write :func:`new_character` as a GLB whose face node carries the scale/rotation/translation."""
    from anytalk_rt.gltf_write import write_gltf
    from anytalk_rt.rig_io import load_rig

    rig = new_character(seed, landmarks)
    write_gltf(path, rig, node_scale=SCALE, node_rotation=rotation_quaternion(ROTATION_DEG),
               node_translation=TRANSLATION, generator="anytalk-rt scripts/retarget_check.py")
    back = load_rig(path)
    err = float(np.abs(back.neutral - rig.neutral).max())
    if back.names != rig.names or err > 1e-4 * SCALE:
        raise SystemExit(f"error: {path} does not read back as written (max error {err:.2e})")
    return back


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "anytalk_rt", *args]


def _eval(cmd: list[str], out: Path) -> dict[str, Any]:
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    res = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if res.returncode != 0:
        raise SystemExit(res.returncode)
    return json.loads(out.read_text())


def _figures(r: dict[str, Any]) -> dict[str, Any]:
    s, lg = r.get("student") or {}, r.get("lip_gap") or {}

    def frac(k: str) -> dict[str, Any]:
        sec = s.get(k) or {}
        return {"fraction": sec.get("fraction"), "pass": sec.get("pass"), "n": sec.get("n")}

    return {"closure": frac("closure"), "opening": frac("opening"), "silence": frac("silence"),
            "jerk_ratio": (s.get("jerk") or {}).get("relative_to_reference"),
            "lip_gap_corr": lg.get("pearson"), "lip_gap_best_lag": lg.get("best_lag_frames"),
            "n_clips": r.get("n_clips"), "rig": (r.get("measured_on") or {}).get("student"),
            "not_measured": r.get("not_measured", [])}


def _pct(sec: dict[str, Any]) -> str:
    f = sec.get("fraction")
    return "n/a" if f is None else f"{100 * f:.1f}% ({sec['pass']}/{sec['n']})"


def _num(x: float | None, fmt: str) -> str:
    return "n/a" if x is None else fmt.format(x)


def table(result: dict[str, Any]) -> list[str]:
    """The check as a readable table."""
    new, ref, ok = result["new_rig"], result["builtin_default"], result["pass"]

    def verdict(k: str) -> str:
        return "" if ok.get(k) is None else ("PASS" if ok[k] else "FAIL")

    rows = [("", f"new rig ({result['character']['n_shapes']} shapes)", "default, built-in", "target", ""),
            ("retarget wall clock", f"{result['retarget']['minutes']:.2f} min", "-",
             f"<= {TARGETS['retarget_minutes']:g} min", verdict("retarget_minutes")),
            ("closure on P/B/M", _pct(new["closure"]), _pct(ref["closure"]),
             f">= {100 * TARGETS['closure']:g}%", verdict("closure")),
            ("opening on AA/AE/AH/AO", _pct(new["opening"]), _pct(ref["opening"]),
             f">= {100 * TARGETS['opening']:g}%", verdict("opening")),
            ("silence stillness", _pct(new["silence"]), _pct(ref["silence"]),
             f">= {100 * TARGETS['silence']:g}%", verdict("silence")),
            ("lip-gap jerk vs teacher", _num(new["jerk_ratio"], "{:.2f}x"), _num(ref["jerk_ratio"], "{:.2f}x"),
             "", ""),
            ("lip-gap corr vs teacher", _num(new["lip_gap_corr"], "{:.3f}"), _num(ref["lip_gap_corr"], "{:.3f}"),
             "", "")]
    w = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ["  ".join(f"{c:<{w[i]}}" for i, c in enumerate(r)).rstrip() for r in rows]
    lines.append(f"({new['n_clips']} clips of split '{result['split']}'; lip gaps in jaw gaps of each rig; "
                 f"teacher on the built-in rig in both columns)")
    return lines


def main(argv: list[str] | None = None) -> int:
    """Build the character, retarget (timed), evaluate both models, print table + JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Writes OUT_DIR/new_character.glb, OUT_DIR/model/, eval reports and "
                                        "OUT_DIR/retarget_check.json.")
    ap.add_argument("--data", required=True, metavar="SET", help="teacher set (e.g. /work/sets/phonetic1600)")
    ap.add_argument("--out-dir", default="retarget_check", metavar="OUT_DIR",
                    help="folder for the character, the model and the reports (default ./retarget_check)")
    ap.add_argument("--max-clips", type=int, default=None, metavar="N",
                    help="quick run: retarget on the set's first N clips and evaluate the first N of the split")
    ap.add_argument("--split", default="val", help="split evaluated (default val: held-out voices)")
    ap.add_argument("--run", default=None, metavar="RUN",
                    help="training run whose Audio2Feat is kept (default: the built-in default's checkpoint)")
    ap.add_argument("--baseline-model", default="default", metavar="M",
                    help="model evaluated on the built-in rig for comparison (default: default); "
                         "give the ONNX exported from --run when you pass --run")
    ap.add_argument("--minutes", type=float, default=None, metavar="M",
                    help="retarget's Feat2BS fit budget (default: retarget's own, 4)")
    ap.add_argument("--threads", type=int, default=1, help="torch / onnxruntime threads (default 1)")
    ap.add_argument("--auto-landmarks", action="store_true",
                    help="write the character without landmark ids: retarget and eval assign them (dlib)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the vertex shuffle (default 0)")
    for name in ("seal", "open", "still"):
        ap.add_argument(f"--{name}-weight", type=float, default=None, metavar="W",
                        help=f"passed to retarget: its {name} cue's weight (default: retarget's)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars from retarget")
    args = ap.parse_args(argv)

    data = Path(args.data)
    if not (data / "set.json").is_file():
        print(f"error: {data}: not a teacher set (no set.json); build one with 'anytalk-rt teacher build'",
              file=sys.stderr)
        return 2
    if args.max_clips is not None and args.max_clips < 1:
        print(f"error: --max-clips must be >= 1, got {args.max_clips}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    glb, model_dir = out / "new_character.glb", out / "model"
    rig = write_character(glb, args.seed, landmarks=not args.auto_landmarks)
    print(f"wrote {glb}: {rig.n_shapes} shapes, {rig.n_vertices} vertices, {len(rig.faces)} triangles",
          file=sys.stderr, flush=True)

    clips = ["--max-clips", str(args.max_clips)] if args.max_clips else []
    cmd = _cli("retarget", "--rig", str(glb), "--data", str(data), "--out", str(model_dir),
               "--threads", str(args.threads), *clips)
    cmd += ["--run", args.run] if args.run else []
    cmd += ["--minutes", f"{args.minutes:g}"] if args.minutes is not None else []
    cmd += ["--no-progress"] if args.no_progress else []
    for opt in ("seal_weight", "open_weight", "still_weight"):  # the fit's cues, when given
        if getattr(args, opt) is not None:
            cmd += ["--" + opt.replace("_", "-"), f"{getattr(args, opt):g}"]
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    rc = subprocess.run(cmd).returncode
    minutes = (time.perf_counter() - t0) / 60.0
    if rc != 0:
        return rc
    rep = json.loads((model_dir / "retarget_report.json").read_text())

    common = ["--data", str(data), "--split", args.split, "--threads", str(args.threads), "--json", "--quiet",
              *clips]
    new_out, ref_out = out / "eval_new_rig.json", out / "eval_builtin_default.json"
    r_new = _eval(_cli("eval", "--model", str(model_dir), "--model-rig", str(glb), *common,
                       "--out", str(new_out)), new_out)
    r_ref = _eval(_cli("eval", "--model", args.baseline_model, *common, "--out", str(ref_out)), ref_out)

    new, ref = _figures(r_new), _figures(r_ref)
    ok: dict[str, bool | None] = {"retarget_minutes": minutes <= TARGETS["retarget_minutes"]}
    for k in ("closure", "opening", "silence"):
        f = new[k]["fraction"]
        ok[k] = None if f is None else bool(f >= TARGETS[k])
    result = {
        "data": str(data), "split": args.split, "max_clips": args.max_clips,
        "character": {"path": str(glb), "n_shapes": rig.n_shapes, "n_vertices": rig.n_vertices,
                      "n_triangles": int(len(rig.faces)), "dropped": list(DROPPED), "scale": SCALE,
                      "rotation_deg_xyz": list(ROTATION_DEG), "landmarks": r_new["model_rig"]["landmarks"]},
        "retarget": {"minutes": round(minutes, 3), "command": cmd, "timings_s": rep.get("timings"),
                     "n_clips": rep.get("n_clips"), "fit_steps": (rep.get("fit") or {}).get("steps"),
                     "solved_phonetic": rep.get("phonetic"), "flags": rep.get("flags")},
        "new_rig": new, "builtin_default": ref, "targets": TARGETS, "pass": ok,
        "all_targets_met": all(v is True for v in ok.values()),
        "reports": {"new_rig": str(new_out), "builtin_default": str(ref_out)},
    }
    text = json.dumps(result, indent=1)
    (out / "retarget_check.json").write_text(text + "\n")
    print("\n".join(table(result)))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
