#!/usr/bin/env python3
"""Where a retargeted model loses closure: the phonetic checks of each stage on held-out clips.

For a teacher set of the built-in rig and models retargeted onto the built-in rig
(``anytalk-rt retarget --rig builtin``), prints closure / opening / silence on the set's
val clips for: the teacher's weights, ``weights_resolved``, the retarget's re-solve (the
refit's targets); then for the shipped Feat2BS and each model's: the per-frame MLP on the
teacher's features, on Audio2Feat's features, with the speech gate, and the full graph
(gate + weight FIR). See docs/RETARGET.md, "Where closure was lost".

    scripts/retarget_stages.py --data SET MODEL_DIR [MODEL_DIR ...]
"""
from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    """Print one line per stage."""
    import torch

    from anytalk_rt.builtin import builtin_rig
    from anytalk_rt.export.retarget import load_source_run
    from anytalk_rt.export.retarget_solve import solver_config
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.solver import solve_features
    from anytalk_rt.train_distill.student.checkpoint import load_checkpoint
    from anytalk_rt.train_distill.student.model import weights_from_logits
    from anytalk_rt.train_distill.teacher.metrics import merge_reports, phonetic_report
    from anytalk_rt.train_distill.teacher.rig_checks import solve_mask
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="teacher set of the built-in rig")
    ap.add_argument("models", nargs="*", help="retargeted model folders (with run/checkpoint.pt)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ts = TeacherSet(args.data)
    rig = builtin_rig()
    rl = RigLandmarks(rig)
    mask = solve_mask(rig)
    src, _ = load_source_run(None)
    nets = {"shipped": src} | {m: load_checkpoint(f"{m}/run/checkpoint.pt")[0] for m in args.models}
    std = src.feat_std.numpy().reshape(-1)
    rows: dict[str, list] = {}

    def add(key: str, w: np.ndarray, phones) -> None:
        rows.setdefault(key, []).append(phonetic_report(w, ts.shape_names, phones, ts.fps, rig))

    def mlp(net, z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return weights_from_logits(net.feat2bs(torch.from_numpy(z.astype(np.float32))), net.cfg.logit_bound).numpy()

    for cid in ts.ids("val"):
        c = ts.clip(cid)
        add("teacher weights", c.weights, c.phones)
        add("weights_resolved", c.weights_resolved, c.phones)
        add("re-solve (refit targets)", solve_features(rl, c.feat, solver_config(rl), mask=mask).raw_weights, c.phones)
        pcm = torch.from_numpy(np.ascontiguousarray(c.audio, np.float32))[None]
        with torch.no_grad():
            feat, _, gate_logit = src(pcm, n_frames=len(c.feat), return_gate=True)
        z_teacher = c.feat.reshape(len(c.feat), -1) / std
        z_audio = feat[0].numpy().reshape(len(c.feat), -1) / std
        gate = torch.sigmoid(gate_logit[0]).numpy()[:, None]
        for name, net in nets.items():
            add(f"{name}: MLP(teacher feat)", mlp(net, z_teacher), c.phones)
            w = mlp(net, z_audio)
            add(f"{name}: MLP(audio feat)", w, c.phones)
            add(f"{name}: + gate", w * gate, c.phones)
            with torch.no_grad():
                add(f"{name}: + FIR (the model)", net(pcm, n_frames=len(c.feat))[1][0].numpy(), c.phones)
    for key, reps in rows.items():
        r = merge_reports(reps)
        pct = {k: 100 * (r[k]["fraction"] or 0.0) for k in ("closure", "opening", "silence")}
        print(f"{key:40s} closure {pct['closure']:5.1f}%  opening {pct['opening']:5.1f}%  "
              f"silence {pct['silence']:5.1f}%  (n={r['closure']['n']})")


if __name__ == "__main__":
    main()
