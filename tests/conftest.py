"""Shared pytest set-up.

Fixtures shared between test files live in ``tests/fixtures_<area>.py`` (one owner per
area); every such module is imported here so its fixtures are visible everywhere.
"""
from __future__ import annotations

import importlib
import os
import pathlib
import sys

# Deterministic and polite on 2-core CI machines.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

_here = pathlib.Path(__file__).parent
sys.path.insert(0, str(_here))
for _p in sorted(_here.glob("fixtures_*.py")):
    _mod = importlib.import_module(_p.stem)
    globals().update({k: v for k, v in vars(_mod).items() if not k.startswith("_")})
