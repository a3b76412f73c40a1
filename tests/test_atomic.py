"""Atomic writes: whole files only, and the permissions a plain ``open()`` would give."""
from __future__ import annotations

import os
import stat

import pytest

from anytalk_rt.atomic import atomic_target, atomic_write_bytes, atomic_write_text


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_new_files_get_the_umask_mode_not_mkstemps_0600(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.csv", "x\n")
        assert _mode(tmp_path / "a.csv") == 0o644  # readable by an engine running as another user
        os.umask(0o027)
        atomic_write_bytes(tmp_path / "b.onnx", b"\0")
        assert _mode(tmp_path / "b.onnx") == 0o640
    finally:
        os.umask(old)


def test_replaced_files_keep_their_mode_and_an_explicit_mode_wins(tmp_path):
    p = tmp_path / "take.csv"
    p.write_text("old")
    os.chmod(p, 0o600)
    atomic_write_text(p, "new")
    assert p.read_text() == "new" and _mode(p) == 0o600
    atomic_write_bytes(tmp_path / "job.sh", b"#!/bin/sh\n", mode=0o755)
    assert _mode(tmp_path / "job.sh") == 0o755


def test_a_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    p = tmp_path / "out.csv"
    p.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_target(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert p.read_text() == "old" and sorted(x.name for x in tmp_path.iterdir()) == ["out.csv"]
