"""``anytalk-rt train``: distil a teacher set into the Audio2Feat/Feat2BS student.

Examples::

    anytalk-rt train --data teacher/ --out runs/default --recipe default
    anytalk-rt train --data teacher/ --out runs/ll --recipe lowlatency --seed 2
    anytalk-rt train --data teacher/ --out runs/x --recipe default --set jerk_weight=22 --set student.n_fft=320
    anytalk-rt train --out runs/default --resume          # continue an interrupted run
    anytalk-rt train --list-keys                         # every knob, its type, default and meaning

The knobs are the fields of the config dataclasses (``TrainConfig``, ``StudentConfig``,
``AugmentConfig``): a recipe file sets some, ``--set`` any, and the flags below the few
a user needs every day. Later wins: dataclass defaults, recipe, flags, ``--set``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from anytalk_rt.errors import AnyTalkError

#: First-class flag -> TrainConfig field.
_FLAGS = {"data": "data", "out": "out", "seed": "seed", "epochs": "epochs", "max_minutes": "max_minutes",
          "threads": "threads", "batch_workers": "batch_workers", "max_clips": "max_clips"}


def _recipes_help() -> str:
    from anytalk_rt.train_distill.student.recipe import recipe_names

    return (f"recipes shipped: {', '.join(recipe_names())} (or a path to a recipe JSON file).\n"
            "Every key for --set, with its type, default and meaning: anytalk-rt train --list-keys")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``anytalk-rt train``."""
    parser.epilog = _recipes_help()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter  # the epilog's lines stay whole
    parser.add_argument("--data", metavar="DIR", help="teacher set directory (anytalk-rt teacher build)")
    parser.add_argument("--out", metavar="RUN", help="run directory to create (or resume)")
    parser.add_argument("--recipe", metavar="NAME|FILE",
                        help="the knobs of a shipped recipe (default, lowlatency) or of a recipe file; "
                             "default: the dataclass defaults (the paper's setup)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="set one knob, after the recipe (repeatable): e.g. jerk_weight=22, "
                             "student.n_fft=320, augment.p_vtlp=0.5; see --list-keys")
    parser.add_argument("--seed", type=int, help="random seed (the recipe's, else 0)")
    parser.add_argument("--epochs", type=int, help="passes over the training audio (the recipe's, else 360)")
    parser.add_argument("--max-minutes", type=float, metavar="M",
                        help="wall-clock budget; the one-cycle schedule is compressed to fit")
    parser.add_argument("--threads", type=int, help="torch threads (default 1)")
    parser.add_argument("--batch-workers", type=int, metavar="K",
                        help="child processes making the next batches while the trainer steps "
                             "(default 1; 0 = in-process; the run is the same either way)")
    parser.add_argument("--max-clips", type=int, metavar="N", help="use only the first N clips (quick tests)")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    parser.add_argument("--no-progress", "--quiet", dest="no_progress", action="store_true",
                        help="no progress bar")
    parser.add_argument("--list-keys", action="store_true",
                        help="print every key --set and recipes accept (type, default, meaning) and exit")


def resolve_config(args: argparse.Namespace):
    """TrainConfig from the recipe (or the run's own config with ``--resume``), the flags and ``--set``."""
    from anytalk_rt.train_distill.student.recipe import apply_recipe, apply_set, load_recipe
    from anytalk_rt.train_distill.student.train import CONFIG_FILE
    from anytalk_rt.train_distill.student.train_config import TrainConfig, TrainError

    run_cfg = Path(args.out) / CONFIG_FILE if args.out else None
    if args.resume and run_cfg is not None and run_cfg.is_file():
        if args.recipe:
            raise TrainError("--resume continues the run with the config it recorded: drop --recipe")
        base = TrainConfig.load(run_cfg).to_dict()
    else:
        base = TrainConfig().to_dict()
        if args.recipe:
            base = apply_recipe(base, load_recipe(args.recipe))
    for opt, key in _FLAGS.items():
        v = getattr(args, opt, None)
        if v is not None:
            base[key] = v
    if args.no_progress:
        base["progress"] = False
    for assignment in args.overrides:
        base = apply_set(base, assignment)
    cfg = TrainConfig.from_dict(base)
    if not cfg.data:
        raise TrainError("no teacher set given: pass --data DIR (a directory made by 'anytalk-rt teacher build')")
    if not cfg.out:
        raise TrainError("no run directory given: pass --out RUN")
    return cfg


def run(args: argparse.Namespace) -> int:
    """Train, then print where the run is and its validation headline."""
    from anytalk_rt.errors import require

    require("torch", "train")
    if args.list_keys:
        from anytalk_rt.train_distill.student.recipe import describe_keys

        print("\n".join(describe_keys()))
        return 0
    from anytalk_rt.train_distill.student.train import METRICS_FILE, train

    cfg = resolve_config(args)
    data = Path(cfg.data)
    if not data.is_dir():
        raise AnyTalkError(f"{data}: teacher set directory not found (build one with "
                           "'anytalk-rt teacher build --out DIR')")
    run_dir = train(cfg, resume=bool(args.resume))
    m = json.loads((run_dir / METRICS_FILE).read_text())
    print(f"run: {run_dir}")
    if cfg.recipe:
        print(f"  recipe: {cfg.recipe['name']} v{cfg.recipe['version']} ({cfg.recipe['sha256'][:12]})")
    for k, v in m.get("headline", {}).items():
        print(f"  {k}: {v:.4f}" if isinstance(v, float) else f"  {k}: {v}")
    for line in m.get("summary", []):
        print(f"  {line}")
    return 0
