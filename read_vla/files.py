"""File modes of what the project writes: outputs honour the user's umask.

Every file the project writes goes through ``atomic_file`` (or ``write_text_atomic``), every
folder through ``atomic_dir``: the result appears complete under its name or not at all, and
a failure part-way leaves neither a half-written output nor a stray staging entry.

Temporary files and folders (``tempfile.mkstemp``, ``tempfile.mkdtemp``) and safetensors'
own writer create mode 0600 / 0700 entries, which stay private after an atomic rename
into place. ``temporary_dir`` and ``temporary_path`` give staging names whose final mode
follows the umask, and ``honour_umask`` fixes the mode of a written file or tree (0666 or
0777 minus the umask, as ``open`` and ``mkdir`` would have made them).

This module imports nothing of the project, so any package may use it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask (read without changing it where ``/proc`` tells it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _LOCK:  # os.umask can only be read by setting it
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def honour_umask(path, recursive: bool = True) -> None:
    """Give ``path`` (and, for a folder, everything under it) the modes the umask asks for.

    Files get ``0o666 & ~umask`` (their executable bits kept, masked too), folders
    ``0o777 & ~umask``. Symbolic links are left alone.
    """
    mask = current_umask()
    path = Path(path)

    def fix(entry: Path) -> None:
        if entry.is_symlink():
            return
        if entry.is_dir():
            os.chmod(entry, 0o777 & ~mask)
        else:
            executable = entry.stat().st_mode & 0o111
            os.chmod(entry, (0o666 | executable) & ~mask)

    fix(path)
    if recursive and path.is_dir() and not path.is_symlink():
        for root, dirs, files in os.walk(path):
            for name in dirs + files:
                fix(Path(root) / name)


def temporary_dir(prefix: str, dir) -> Path:
    """``tempfile.mkdtemp`` whose folder has the umask's mode (0777 minus the umask), not 0700."""
    folder = Path(tempfile.mkdtemp(prefix=prefix, dir=dir))
    honour_umask(folder, recursive=False)
    return folder


def temporary_path(prefix: str, dir, suffix: str = ".tmp") -> Path:
    """A fresh unused name in ``dir`` for a file the caller creates (so the umask applies)."""
    return Path(dir) / f"{prefix}{os.getpid()}-{uuid.uuid4().hex}{suffix}"


@contextmanager
def atomic_file(path, *, fsync: bool = False) -> Iterator[Path]:
    """Stage a file beside ``path`` and move it into place when the block succeeds.

    Yields the staging path for the caller to create (so the umask sets its mode). When the
    block returns, the staged file replaces ``path`` in one ``os.replace`` (after an
    ``fsync`` where asked); when it raises, the staged file is removed and ``path`` is left
    as it was. Checking whether ``path`` may be replaced is the caller's part.
    """
    path = Path(path)
    tmp = temporary_path(f".{path.name}.", path.parent)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb") as handle:
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path, text: str, *, fsync: bool = False) -> Path:
    """Write ``text`` to ``path`` through ``atomic_file``; returns ``path``."""
    path = Path(path)
    with atomic_file(path, fsync=fsync) as tmp:
        tmp.write_text(text)
    return path


@contextmanager
def atomic_dir(path) -> Iterator[Path]:
    """Stage a folder beside ``path`` and put it in ``path``'s place when the block succeeds.

    Yields an empty staging folder (mode from the umask). On success the files written into
    it get the umask's modes, a previous ``path`` is removed and the staging folder is
    renamed to ``path``; on failure the staging folder is removed and ``path`` is untouched.
    """
    path = Path(path)
    tmp = temporary_dir(f".{path.name}.", path.parent)
    try:
        yield tmp
        honour_umask(tmp)  # safetensors and mkstemp write 0600 files
        if path.exists():
            shutil.rmtree(path)
        tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
