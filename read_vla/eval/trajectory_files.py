"""Trajectory files of any planner, keyed by scene token: our JSON and NAVSIM's submission pickle.

JSON (``.json``)::

    {"<scene token>": [[x, y, heading], ... 8 poses at 0.5 s ...], ...}

in the ego frame of the scene (NAVSIM's: rear axle, x forward, y left, heading in radians).
NAVSIM's submission pickle (``.pkl``) is read and written by
``read_vla.eval.submission`` (safely: nothing in the file is executed). Both are
written back in the layout they were read in, so a refined file drops in where the
original went.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from read_vla.conventions import NUM_POSES
from read_vla.files import write_text_atomic

from .submission import SUBMISSION_SUFFIXES, SubmissionError, read_submission, write_submission

JSON_SUFFIXES = (".json",)


class TrajectoryFileError(ValueError):
    """A trajectory file that cannot be read (the message names the file, the token and the fix)."""


@dataclass
class TrajectoryFile:
    """Trajectories read from a file, and how to write them back in the same layout.

    Attributes:
        path: the file read.
        format: ``json`` or ``navsim``.
        trajectories: ``{token: (K, 3) float64}`` in file order.
        submission: the NAVSIM submission (layout and metadata) for ``format == "navsim"``.
    """

    path: Path
    format: str
    trajectories: dict[str, np.ndarray]
    submission: object = None


def file_format(path) -> str:
    """``json`` or ``navsim`` from the suffix of ``path``."""
    suffix = Path(path).suffix.lower()
    if suffix in JSON_SUFFIXES:
        return "json"
    if suffix in SUBMISSION_SUFFIXES:
        return "navsim"
    raise TrajectoryFileError(
        f"{path}: unknown trajectory file type {suffix or '(no suffix)'!r}; use .json (token -> poses) "
        "or .pkl (a NAVSIM submission)"
    )


def _check_entry(token: str, poses, path: Path) -> np.ndarray:
    where = f"{path}: token {token!r}"
    try:
        array = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError):
        raise TrajectoryFileError(
            f"{where}: poses must be {NUM_POSES} lists [x, y, heading] of numbers"
        ) from None
    if array.shape != (NUM_POSES, 3):
        raise TrajectoryFileError(
            f"{where}: expected {NUM_POSES} poses [x, y, heading] (shape ({NUM_POSES}, 3)), got shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise TrajectoryFileError(f"{where}: poses contain NaN or Inf")
    return array


def read_trajectory_file(path) -> TrajectoryFile:
    """Read a ``.json`` or NAVSIM ``.pkl`` trajectory file (see the module docstring)."""
    path = Path(path)
    kind = file_format(path)
    if not path.is_file():
        raise TrajectoryFileError(f"{path}: file not found")
    if kind == "navsim":
        try:
            submission = read_submission(path)
            trajectories = submission.trajectories()
        except SubmissionError as error:
            raise TrajectoryFileError(str(error)) from None
        trajectories = {t: np.asarray(p, dtype=np.float64) for t, p in trajectories.items()}
        if not trajectories:
            raise TrajectoryFileError(f"{path}: the submission holds no trajectories")
        return TrajectoryFile(path, kind, trajectories, submission)
    try:
        data = json.loads(path.read_text())
    except UnicodeDecodeError:
        raise TrajectoryFileError(f"{path}: not a UTF-8 JSON file") from None
    except json.JSONDecodeError as error:
        raise TrajectoryFileError(f"{path}: not valid JSON (line {error.lineno}: {error.msg})") from None
    if not isinstance(data, dict):
        raise TrajectoryFileError(
            f"{path}: expected a JSON object {{token: [[x, y, heading], ...]}}, got a {type(data).__name__}"
        )
    if not data:
        raise TrajectoryFileError(f"{path}: the file holds no trajectories")
    trajectories = {str(token): _check_entry(str(token), poses, path) for token, poses in data.items()}
    return TrajectoryFile(path, kind, trajectories)


def write_trajectory_file(
    path, trajectories: Mapping[str, np.ndarray], like: TrajectoryFile | None = None, overwrite: bool = False
) -> Path:
    """Write ``{token: (K, 3)}`` as ``.json`` or NAVSIM ``.pkl`` (by suffix), atomically.

    Args:
        path: the file to write.
        trajectories: poses per token.
        like: the file they were read from: a NAVSIM submission keeps its layout and metadata.
        overwrite: replace an existing ``path``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    kind = file_format(path)
    if kind == "navsim":
        source = like.submission if like is not None and like.submission is not None else None
        content = source.replaced(trajectories) if source is not None else trajectories
        return write_submission(path, content, overwrite=overwrite)
    data = {}
    for token, poses in trajectories.items():
        array = np.asarray(poses, dtype=np.float64)
        if not np.isfinite(array).all():
            raise ValueError(f"token {token!r}: poses contain NaN or Inf")
        data[str(token)] = array.tolist()
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(path, json.dumps(data) + "\n")
