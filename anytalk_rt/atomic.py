"""Atomic file writes: a temp file in the destination folder, then ``os.replace``.

A reader (or a resumed job) therefore sees either the old file or the complete new one,
never a half-written file; on any error the temp file is removed.
"""
from __future__ import annotations

import os
import stat
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


_UMASK_LOCK = threading.Lock()


def new_file_mode(path: Path) -> int:
    """Permission bits the finished file should get: those of the file it replaces, else
    what ``open()`` would give a new file (0666 less the umask). ``mkstemp`` makes 0600
    files, which other users (an engine's process, a shared machine) could not read."""
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except OSError:
        pass
    return 0o666 & ~_umask()


def _umask() -> int:
    """The process umask: from /proc on Linux (no side effect), else by setting it briefly."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:  # os.umask can only be read by setting it; files made meanwhile get 022
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


@contextmanager
def atomic_target(path: str | os.PathLike, fsync: bool = False) -> Iterator[Path]:
    """Yield a temp path next to ``path``; on a clean exit it replaces ``path`` atomically.

    The caller writes the temp path (``torch.save``, ``np.savez``, ...). The destination
    folder must exist. With ``fsync`` the data reaches the disk before the rename.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or Path("."))
    os.close(fd)
    try:
        os.chmod(tmp, new_file_mode(path))  # before the caller writes: its own chmod wins
        yield Path(tmp)
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, mode: int | None = None,
                       fsync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically (``mode``: permission bits to set, if any)."""
    with atomic_target(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
        if mode is not None:
            os.chmod(tmp, mode)


def atomic_write_text(path: str | os.PathLike, text: str, fsync: bool = False) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically, newlines as given."""
    with atomic_target(path, fsync=fsync) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="")
