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

#: TrainConfig fields with a flag of their own (``--max-minutes`` for ``max_minutes``): the
#: ones set per run; type and help come from the field, every other knob is ``--set``.
FLAG_FIELDS = ("data", "out", "seed", "epochs", "max_minutes", "threads", "batch_workers", "max_clips")
_METAVARS = {"data": "DIR", "out": "RUN", "max_minutes": "M", "batch_workers": "K", "max_clips": "N"}


def _recipes_help() -> str:
    from anytalk_rt.train_distill.student.recipe import recipe_names

    return (f"recipes shipped: {', '.join(recipe_names())} (or a path to a recipe JSON file).\n"
            "Every key for --set, with its type, default and meaning: anytalk-rt train --list-keys")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``anytalk-rt train``."""
    parser.epilog = _recipes_help()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter  # the epilog's lines stay whole
    parser.add_argument("--recipe", metavar="NAME|FILE",
                        help="the knobs of a shipped recipe (default, lowlatency) or of a recipe file; "
                             "default: the dataclass defaults (the paper's setup)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="set one knob, after the recipe and the flags (repeatable): e.g. "
                             "jerk_weight=22, student.n_fft=320, augment.p_vtlp=0.5; see --list-keys")
    _add_field_flags(parser)
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    parser.add_argument("--no-progress", "--quiet", dest="no_progress", action="store_true",
                        help="no progress bar")
    parser.add_argument("--list-keys", action="store_true",
                        help="print every key --set and recipes accept (type, default, meaning) and exit")


def _add_field_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per :data:`FLAG_FIELDS` entry, typed and documented by its TrainConfig field."""
    import dataclasses
    import typing

    from anytalk_rt.train_distill.student.recipe import field_docs
    from anytalk_rt.train_distill.student.train_config import TrainConfig

    docs, hints = field_docs(TrainConfig), typing.get_type_hints(TrainConfig)
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    for name in FLAG_FIELDS:
        tp = next((a for a in typing.get_args(hints[name]) if a is not type(None)), hints[name])
        text = docs[name].replace("``", "").rstrip(".")
        if name not in ("data", "out"):
            text += f" (default: the recipe's, else {'none' if defaults[name] is None else defaults[name]})"
        parser.add_argument("--" + name.replace("_", "-"), dest=name, type=tp, metavar=_METAVARS.get(name),
                            help=text)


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
    for name in FLAG_FIELDS:
        v = getattr(args, name, None)
        if v is not None:
            base[name] = v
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
