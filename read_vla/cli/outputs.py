"""Where the ``read-vla`` subcommands write: checked before any work, so a bad path costs nothing."""

from __future__ import annotations

import os
from pathlib import Path

from read_vla.errors import CLIError

PICTURE_SUFFIXES = (".png", ".pdf", ".svg")


def _check_parent(path: Path, flag: str) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise CLIError(f"{flag} {path}: the folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CLIError(f"{flag} {path}: the folder {parent} is not writable")


def check_output_file(path, flag: str, overwrite: bool, suffixes: tuple[str, ...] = PICTURE_SUFFIXES) -> Path:
    """``path`` as a file this command may write: a known suffix, in an existing writable folder,
    new unless ``overwrite``."""
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise CLIError(f"{flag} {path}: use a {', '.join(suffixes)} file name")
    if path.is_dir():
        raise CLIError(f"{flag} {path} is a folder; give a file name")
    if path.exists() and not overwrite:
        raise CLIError(f"{flag} {path} exists; pass --overwrite to replace it")
    _check_parent(path, flag)
    return path


def check_output_folder(path, flag: str, overwrite: bool) -> Path:
    """``path`` as a folder this command may write (whole, at the end): new unless ``overwrite``,
    in an existing writable folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise CLIError(f"{flag} {path} is a file; give a folder")
    if path.exists() and not overwrite:
        raise CLIError(f"{flag} {path} exists; pass --overwrite to replace it")
    _check_parent(path, flag)
    return path
