"""A base install (no torch, no librosa, no onnx): the CLI's start-up, its hints, its privacy.

Torch and friends are hidden from a child process by an import blocker, so these tests say the
same in a full dev venv as in ``.venv-base`` (where they are really absent).
"""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from anytalk_rt.cli import COMMANDS
from anytalk_rt.extras import OPTIONAL_PACKAGES

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "anytalk_rt" / "data" / "example.wav"

#: Run ``anytalk_rt.cli.main(argv)`` with torch, librosa and onnx unimportable.
_BLOCKED_CLI = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "librosa", "onnx"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, _Block())
from anytalk_rt.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _blocked(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("ANYTALK_DEBUG", None)
    return subprocess.run([sys.executable, "-c", _BLOCKED_CLI, *args], check=False,
                          capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


@pytest.mark.parametrize("argv, label", [
    (["export", "run", "-o", "m.onnx"], "'anytalk-rt export' needs onnx"),
    (["train", "--data", "set", "--out", "run"], "'torch' package"),
    (["bench", "student"], "'anytalk-rt bench student' needs torch"),
])
def test_training_commands_name_the_extra_without_torch(tmp_path, argv, label):
    for d in ("run", "set"):
        (tmp_path / d).mkdir()
    r = _blocked(*argv, cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr  # one line, no traceback
    assert lines[0].startswith("error: ") and label in lines[0], lines[0]
    assert "pip install 'anytalk-rt[train]'" in lines[0] and "bash scripts/install.sh dev" in lines[0]
    assert "ModuleNotFoundError" not in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "set"]  # nothing written


def test_runtime_commands_still_work_without_torch(tmp_path):
    r = _blocked("wav2csv", str(EXAMPLE), "-o", str(tmp_path / "x.csv"), "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "x.csv").read_text().startswith("Timecode")
    r = _blocked("--help", cwd=tmp_path)
    assert r.returncode == 0 and all(name in r.stdout for name, _, _ in COMMANDS), r.stdout


def _loaded_after(argv: list[str]) -> list[str]:
    """Modules of the command table (and heavy packages) imported by ``main(argv)``."""
    watch = [m for _, m, _ in COMMANDS] + ["numpy", "scipy", "onnxruntime", "torch"]
    code = ("import sys\nfrom anytalk_rt.cli import main\n"
            f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
            f"print('LOADED', [m for m in {watch!r} if m in sys.modules])\n")
    r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith("LOADED"))
    return ast.literal_eval(line[len("LOADED"):])


def test_help_imports_no_subcommand_module():
    assert _loaded_after(["--help"]) == []


def test_a_subcommand_imports_only_its_own_module():
    loaded = _loaded_after(["wav2csv", "--help"])
    commands = [m for m in loaded if m.startswith("anytalk_rt.")]
    assert commands == ["anytalk_rt.runtime.cli_wav2csv"], loaded
    assert "torch" not in loaded and "onnxruntime" not in loaded


def test_extras_table_matches_pyproject():
    tomllib = pytest.importorskip("tomllib")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]

    def dists(extra: str) -> set[str]:
        out = set()
        for req in extras[extra]:
            name = req.split(";")[0].split("[")[0].strip()
            name = name.split(">")[0].split("=")[0].split("<")[0].strip()
            out |= dists(req.split("[")[1].split("]")[0]) if name == "anytalk-rt" else {name}
        return out

    for module, (dist, extra) in OPTIONAL_PACKAGES.items():
        assert dist in dists(extra), f"{module}: {dist} is not in pyproject's [{extra}] extra"


# -------------------------------------------------------------------- privacy (README "Privacy")

#: Variables onnxruntime reads as "CI or tests: no telemetry"; cleared so the check is real.
_SUPPRESSORS = ("CI", "GITHUB_ACTIONS", "GITLAB_CI", "JENKINS_URL", "TF_BUILD", "ORT_DISABLE_TELEMETRY")


def _files_under(home: Path) -> list[str]:
    return sorted(str(p.relative_to(home)) for p in home.rglob("*") if p.is_file())


def test_wav2csv_leaves_no_onnxruntime_telemetry_files(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in _SUPPRESSORS and not k.startswith("XDG_")}
    env.update(HOME=str(home), OMP_NUM_THREADS="1")
    # The control: a plain import of this onnxruntime writes its device id and event queue.
    r = subprocess.run([sys.executable, "-c", "import onnxruntime"], check=False, env=env,
                       capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    written = _files_under(home)
    assert any(f.endswith("deviceid") for f in written), written  # else the check below is moot
    shutil.rmtree(home)
    home.mkdir()

    out = tmp_path / "x.csv"
    r = subprocess.run([sys.executable, "-m", "anytalk_rt", "wav2csv", str(EXAMPLE), "-o", str(out),
                        "--no-progress"], check=False, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert out.is_file()
    assert _files_under(home) == [] and list(home.iterdir()) == []  # not even the folder


def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    start = readme.index("## Quick start")
    quick = readme[start:readme.index("\n## ", start + 1)]
    commands = [line.strip() for line in quick.splitlines() if line.startswith("    bash scripts/install.sh")]
    assert len(commands) == 2, commands  # one for the main job, one for the tests
    assert commands[0].startswith("bash scripts/install.sh && .venv/bin/anytalk-rt wav2csv "), commands
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line and not line.startswith(("#", "set ", "cd "))]
    assert ci == [commands[1]], (ci, commands[1])


def test_install_script_never_pip_installs_into_the_interpreter_it_was_given():
    """PEP 668 (issue 25.1): a stock Debian/Ubuntu python3 refuses `pip install`, so every pip
    call of scripts/install.sh must run a project venv's own python (``.venv``, ``.venv-base``
    or the ``$dir`` of its venv helpers), never ``$PY`` / ``python3`` directly. The whole script
    was also run whole, by hand, from a clean copy with Debian's externally managed /usr/bin/python3."""
    import re

    script = (ROOT / "scripts" / "install.sh").read_text()
    lines = [ln for ln in script.splitlines() if not ln.lstrip().startswith("#")]
    pip_calls = [ln for ln in lines if re.search(r"-m pip (install|download)", ln)]
    assert pip_calls, "install.sh installs something"
    for ln in pip_calls:
        m = re.search(r'("?[^"\s]*"?)\s+-m pip (install|download)', ln)
        assert m and re.fullmatch(r'"?(\$dir|\.venv(-base)?)/bin/python"?', m.group(1)), ln
    # the venv is made from the given interpreter, and the README's commands use what it installed
    assert re.search(r'"\$PY" -m venv "\$dir"', script)
