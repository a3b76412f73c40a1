"""Training recipes as data, and ``key=value`` overrides checked against the config dataclasses.

A recipe is a small versioned JSON file holding only what differs from the dataclass
defaults::

    {"recipe": "default", "version": 1,
     "train": {<TrainConfig fields>}, "student": {<StudentConfig fields>}, "augment": {...}}

The shipped ones are in ``recipes/`` next to this module (``--recipe default``); any path
works too. Every key is a dataclass field (:class:`train_config.TrainConfig`,
:class:`config.StudentConfig`, :class:`augment.AugmentConfig`) and unknown keys are an
error. The resolved training config records the recipe's name, version and file hash
(``TrainConfig.recipe``), so a run's ``config.json`` and checkpoint say what made them.
"""
from __future__ import annotations

import ast
import dataclasses
import difflib
import hashlib
import inspect
import json
import os
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from anytalk_rt.config import read_json_file
from anytalk_rt.train_distill.student.augment import AugmentConfig
from anytalk_rt.train_distill.student.config import StudentConfig
from anytalk_rt.train_distill.student.train_config import TrainConfig, TrainError

RECIPES_DIR = Path(__file__).resolve().parent / "recipes"
#: Format version of the recipe files this code reads.
RECIPE_FORMAT = 1
#: TrainConfig fields that are sections of their own, or provenance, not ``train`` keys.
_NOT_TRAIN_KEYS = frozenset({"model", "augment", "recipe"})
#: StudentConfig fields that come from the teacher set or the training data, or from a
#: TrainConfig field (``lookahead_ms``), so a recipe cannot set them.
STUDENT_FIXED = frozenset({"n_shapes", "shape_names", "rig_id", "feat_std", "mel_mean", "mel_std",
                           "lookahead_ms"})


class RecipeError(TrainError):
    """A recipe file or a ``--set`` override is unusable."""


@dataclass(frozen=True)
class Recipe:
    """A parsed recipe: its identity and the overrides of each section."""

    name: str
    version: int
    sha256: str
    train: dict[str, Any]
    student: dict[str, Any]
    augment: dict[str, Any]

    def provenance(self) -> dict[str, Any]:
        """What the resolved config records about this recipe (``TrainConfig.recipe``)."""
        return {"name": self.name, "version": self.version, "sha256": self.sha256}


def recipe_names() -> list[str]:
    """Names of the shipped recipes (``recipes/*.json``)."""
    return sorted(p.stem for p in RECIPES_DIR.glob("*.json"))


def _section_fields() -> dict[str, tuple[type, list[str]]]:
    """section -> (dataclass, the field names a recipe or ``--set`` may give)."""
    student = StudentConfig
    return {"train": (TrainConfig, [f.name for f in dataclasses.fields(TrainConfig) if f.name not in _NOT_TRAIN_KEYS]),
            "student": (student, [f.name for f in dataclasses.fields(student) if f.name not in STUDENT_FIXED]),
            "augment": (AugmentConfig, [f.name for f in dataclasses.fields(AugmentConfig)])}


def all_keys() -> list[str]:
    """Every settable key as ``--set`` spells it: ``epochs``, ``student.n_fft``, ``augment.p_vtlp``."""
    return [k if section == "train" else f"{section}.{k}"
            for section, (_, names) in _section_fields().items() for k in names]


def _unknown(key: str, known: list[str], where: str) -> RecipeError:
    close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    return RecipeError(f"{where}: unknown key {key!r}{hint}; 'anytalk-rt train --list-keys' lists them all")


def load_recipe(name_or_path: str | os.PathLike) -> Recipe:
    """Read a recipe by shipped name (``default``) or by path; every key is checked."""
    text = str(name_or_path)
    path = Path(text)
    if not path.is_file() and os.sep not in text and not text.endswith(".json"):
        path = RECIPES_DIR / f"{text}.json"
        if not path.is_file():
            raise RecipeError(f"no recipe {text!r}: the shipped ones are {', '.join(recipe_names())} "
                              "(or give a path to a recipe file)")
    d = read_json_file(path, "recipe", RecipeError)
    raw = path.read_bytes()  # what the recipe's sha256 is taken of
    if not isinstance(d, dict):
        raise RecipeError(f"{path}: a recipe is a JSON object")
    extra = sorted(set(d) - {"recipe", "version", "train", "student", "augment"})
    if extra:
        raise RecipeError(f"{path}: unknown recipe key(s) {extra}; a recipe has recipe, version, "
                          "train, student and augment")
    name, version = d.get("recipe"), d.get("version")
    if not isinstance(name, str) or not name:
        raise RecipeError(f"{path}: \"recipe\" must be the recipe's name (a string)")
    if version != RECIPE_FORMAT:
        raise RecipeError(f"{path}: recipe version {version!r} is not supported (this code reads {RECIPE_FORMAT})")
    fields = _section_fields()
    sections: dict[str, dict[str, Any]] = {}
    for section, (_, known) in fields.items():
        values = d.get(section, {})
        if not isinstance(values, dict):
            raise RecipeError(f"{path}: \"{section}\" must be a JSON object")
        for key in values:
            if key not in known:
                raise _unknown(key, known, f"{path}: {section}")
        sections[section] = dict(values)
    return Recipe(name=name, version=version, sha256=hashlib.sha256(raw).hexdigest(), **sections)


def apply_recipe(base: dict[str, Any], recipe: Recipe) -> dict[str, Any]:
    """``base`` (a TrainConfig dict) with the recipe's overrides and provenance."""
    out = dict(base)
    out.update(recipe.train)
    out["model"] = {**out.get("model", {}), **recipe.student}
    out["augment"] = {**out.get("augment", {}), **recipe.augment}
    out["recipe"] = recipe.provenance()
    return out


def apply_set(base: dict[str, Any], assignment: str) -> dict[str, Any]:
    """``base`` (a TrainConfig dict) with one ``key=value`` override, parsed by the field's type."""
    key, sep, text = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise RecipeError(f"--set {assignment!r}: expected KEY=VALUE, e.g. --set jerk_weight=26")
    section, _, name = key.rpartition(".")
    section = section or "train"
    fields = _section_fields()
    if section not in fields or name not in fields[section][1]:
        raise _unknown(key, all_keys(), "--set")
    cls = fields[section][0]
    value = parse_value(text.strip(), typing.get_type_hints(cls)[name], key)
    out = dict(base)
    if section == "train":
        out[name] = value
    else:
        sub = "model" if section == "student" else "augment"
        out[sub] = {**out.get(sub, {}), name: value}
    return out


def parse_value(text: str, tp: Any, key: str) -> Any:
    """``text`` as a value of type ``tp`` (bool, int, float, str, lists, tuples, optionals)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in ("none", "null"):
            return None
        tp = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(tp), typing.get_args(tp)
    try:
        if tp is bool:
            low = text.lower()
            if low in ("true", "yes", "on", "1"):
                return True
            if low in ("false", "no", "off", "0"):
                return False
            raise ValueError(text)
        if tp in (int, float, str):
            return tp(text)
        if origin in (list, tuple):
            items = json.loads(text) if text.startswith("[") else [t for t in text.split(",") if t.strip()]
            if not isinstance(items, list):
                raise ValueError(text)
            return [parse_value(str(v).strip(), args[0], key) for v in items]
    except (ValueError, TypeError, RecipeError):
        pass
    else:
        raise RecipeError(f"--set {key}: values of type {tp} cannot be set from the command line")
    raise RecipeError(f"--set {key}={text!r}: expected {_type_name(tp)}")


def _type_name(tp: Any, plural: bool = False) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (list, tuple):
        return f"comma-separated {_type_name(args[0], plural=True)}"
    names = {bool: ("true or false", "booleans"), int: ("an integer", "integers"),
             float: ("a number", "numbers"), str: ("a string", "strings")}
    return names[tp][plural] if tp in names else str(tp)


def field_docs(cls: type) -> dict[str, str]:
    """First docstring sentence of every field of a dataclass (read from its source), on one line."""
    tree = ast.parse(inspect.getsource(cls)).body[0]
    docs: dict[str, str] = {}
    body = tree.body if isinstance(tree, ast.ClassDef) else []
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            text = " ".join(nxt.value.value.split())
            end = text.find(". ")
            docs[node.target.id] = text if end < 0 else text[:end + 1]
    return docs


def describe_keys() -> list[str]:
    """One line per settable key: ``key (type, default): first docstring sentence``."""
    lines = []
    for section, (cls, names) in _section_fields().items():
        docs, hints = field_docs(cls), typing.get_type_hints(cls)
        defaults = {f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
                    for f in dataclasses.fields(cls)}
        lines.append(f"[{section}]" + ("" if section == "train" else f"  (--set {section}.NAME=VALUE)"))
        for name in names:
            tp = str(hints[name]).replace("<class '", "").replace("'>", "")
            lines.append(f"  {name} ({tp}, default {defaults[name]!r}): {docs.get(name, '')}")
    return lines
