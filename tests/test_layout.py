"""The house rules of the code, checked on every run: no import cycle (lazy imports
included), imports point one way (export -> student -> teacher -> runtime -> core), no
module over 500 lines, no relative import that leaves its folder."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Folder on disk -> installed package name (pyproject's package-dir).
FOLDERS = {"anytalk_rt": "anytalk_rt", "runtime": "anytalk_rt.runtime", "export": "anytalk_rt.export",
           "train_distill": "anytalk_rt.train_distill", "bench": "anytalk_rt.bench"}
#: Layers from the bottom: a module may import its own layer and the ones below.
LAYERS = ["anytalk_rt", "anytalk_rt.runtime", "anytalk_rt.train_distill.teacher",
          "anytalk_rt.train_distill.student", "anytalk_rt.export", "anytalk_rt.bench"]
MAX_LINES = 500


def modules() -> dict[str, Path]:
    """Every project module by its installed dotted name."""
    out: dict[str, Path] = {}
    for folder, pkg in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([pkg, *parts])] = path
    return out


def layer(module: str) -> int:
    """Index in :data:`LAYERS` of the deepest layer that holds ``module``."""
    best = 0
    for i, name in enumerate(LAYERS):
        if module == name or module.startswith(name + "."):
            best = i if len(name) >= len(LAYERS[best]) else best
    return best


def imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> project modules it imports anywhere (top level, functions, TYPE_CHECKING)."""
    graph: dict[str, set[str]] = {}
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    parts = parts[: len(parts) - node.level + 1]
                    base = ".".join(parts + ([node.module] if node.module else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            for n in names:
                while n and n not in mods:
                    n = n.rpartition(".")[0]
                if n and n != mod and not mod.startswith(n + "."):
                    found.add(n)
        graph[mod] = found
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_cycle():
    assert cycles(imports(modules())) == []


def test_the_checker_sees_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_imports_point_one_way():
    bad = [f"{m} -> {t}" for m, ts in imports(modules()).items() for t in sorted(ts)
           if layer(t) > layer(m) and m != "anytalk_rt.cli"]
    assert bad == []


def test_layers():
    assert layer("anytalk_rt.solver") == 0
    assert layer("anytalk_rt.runtime.sinks.vmc") == 1
    assert layer("anytalk_rt.train_distill.teacher.video.render") == 2
    assert layer("anytalk_rt.train_distill.student.train") == 3
    assert layer("anytalk_rt.export.retarget") == 4


def test_no_module_too_big():
    big = {str(p.relative_to(ROOT)): n for p in modules().values()
           if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert big == {}


def test_no_relative_import_across_folders():
    bad = []
    for path in modules().values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level > 1:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert bad == []
