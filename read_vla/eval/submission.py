"""NAVSIM's submission file: read safely, written without NAVSIM installed.

The submission file (``navsim/planning/script/run_create_submission_pickle.py`` of
autonomousvision/navsim) is a pickle of a dict: ``team_name``, ``authors``, ``email``,
``institution``, ``"country / region"`` and ``predictions`` (NAVSIM v1: a one-element list
of ``{token: Trajectory}``) or ``first_stage_predictions`` / ``second_stage_predictions``
(the two-stage v2 layout). ``write_submission`` writes that layout without NAVSIM
installed: the file names NAVSIM's and nuPlan's classes, which NAVSIM's evaluator loads as
its own. ``read_submission`` reads such a file **without running code from it**: its
unpickler accepts only plain containers, numbers and strings, numpy arrays and dtypes of
numbers, and NAVSIM's ``Trajectory`` and nuPlan's ``TrajectorySampling`` (rebuilt as plain
records); any other class in the file is refused before it is loaded.

The agent that plans for NAVSIM's own evaluator is ``read_vla.integrations.navsim``.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from read_vla.conventions import NUM_POSES, POSE_DT
from read_vla.files import atomic_file
from read_vla.restricted_pickle import RefusedGlobal, numpy_core, restricted_loads

TRAJECTORY_CLASS = ("navsim.common.dataclasses", "Trajectory")
SAMPLING_CLASS = ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling")
METADATA_KEYS = ("team_name", "authors", "email", "institution", "country / region")
# v1 layout: one list of {token: Trajectory}; v2 two-stage layout: two such lists.
PREDICTION_KEYS = ("predictions", "first_stage_predictions", "second_stage_predictions")
SUBMISSION_SUFFIXES = (".pkl", ".pickle")


class SubmissionError(ValueError):
    """A NAVSIM submission file that cannot be read or written (the message names file and entry)."""


# ---------------------------------------------------------------------------- poses
def check_poses(poses, where: str = "trajectory") -> np.ndarray:
    """``poses`` as a finite float32 ``(8, 3)`` array of ``(x, y, heading)`` (NAVSIM's 4 s at 0.5 s)."""
    try:
        array = np.asarray(poses, dtype=np.float32)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected {NUM_POSES} poses (x, y, heading) of numbers") from None
    if array.shape != (NUM_POSES, 3):
        raise ValueError(
            f"{where}: expected {NUM_POSES} poses (x, y, heading) at {POSE_DT} s steps, shape "
            f"({NUM_POSES}, 3), got shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"{where}: poses contain NaN or Inf")
    return array


@dataclass
class TrajectoryRecord:
    """NAVSIM's ``Trajectory`` as read from a submission without NAVSIM: its poses and sampling."""

    poses: np.ndarray  # (num_poses, 3) float32, ego frame (rear axle, x forward, y left)
    trajectory_sampling: SamplingRecord | None = None


@dataclass
class SamplingRecord:
    """nuPlan's ``TrajectorySampling`` as a plain record."""

    num_poses: int | None = NUM_POSES
    time_horizon: float | None = NUM_POSES * POSE_DT
    interval_length: float | None = POSE_DT


@dataclass
class Submission:
    """A NAVSIM submission: metadata and one or more ``{token: (8, 3) poses}`` dicts.

    Attributes:
        predictions: key (``predictions``, ``first_stage_predictions`` or
            ``second_stage_predictions``) -> list of ``{token: poses (8, 3) float32}``, one
            dict per seed as in the file.
        metadata: the other top-level entries (team name, authors, ...), as read.
    """

    predictions: dict[str, list[dict[str, np.ndarray]]]
    metadata: dict = field(default_factory=dict)

    def trajectories(self) -> dict[str, np.ndarray]:
        """Every token's poses across all prediction dicts (one token, one trajectory)."""
        merged: dict[str, np.ndarray] = {}
        for key, dicts in self.predictions.items():
            for index, entries in enumerate(dicts):
                for token, poses in entries.items():
                    if token in merged and not np.array_equal(merged[token], poses):
                        raise SubmissionError(
                            f"token {token!r} appears with two different trajectories ({key}[{index}])"
                        )
                    merged[token] = poses
        return merged

    def replaced(self, trajectories: Mapping[str, np.ndarray]) -> Submission:
        """The same layout with every token's poses taken from ``trajectories``."""
        predictions = {
            key: [{token: check_poses(trajectories[token], token) for token in entries} for entries in dicts]
            for key, dicts in self.predictions.items()
        }
        return Submission(predictions, dict(self.metadata))


# ---------------------------------------------------------------------------- reading
def _records(value, where: str) -> TrajectoryRecord:
    if isinstance(value, TrajectoryRecord):
        return value
    if isinstance(value, np.ndarray):  # a bare array of poses, as some tools write
        return TrajectoryRecord(value)
    raise SubmissionError(f"{where}: expected a NAVSIM Trajectory, got {type(value).__name__}")


def read_submission(path) -> Submission:
    """Read a NAVSIM submission pickle without executing code from it (see the module docstring).

    Raises:
        SubmissionError: the file is not a NAVSIM submission, or an entry is not an 8 x 0.5 s
            trajectory; the message names the file and the entry.
    """
    path = Path(path)
    try:
        data = restricted_loads(
            path.read_bytes(), extra={TRAJECTORY_CLASS: TrajectoryRecord, SAMPLING_CLASS: SamplingRecord}
        )
    except RefusedGlobal as error:
        raise SubmissionError(
            f"{path}: not a NAVSIM submission pickle (it references {error.name}; only NAVSIM trajectories, "
            "their sampling and numpy arrays are read from submissions, nothing in the file is executed)"
        ) from None
    except FileNotFoundError:
        raise SubmissionError(f"{path}: file not found") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as error:
        raise SubmissionError(f"{path}: not a NAVSIM submission pickle ({error})") from None
    if not isinstance(data, dict):
        raise SubmissionError(f"{path}: a NAVSIM submission is a dict, got {type(data).__name__}")
    keys = [key for key in PREDICTION_KEYS if key in data]
    if not keys:
        raise SubmissionError(
            f"{path}: no {' or '.join(repr(k) for k in PREDICTION_KEYS)} entry; found {', '.join(map(repr, data))}"
        )
    predictions: dict[str, list[dict[str, np.ndarray]]] = {}
    for key in keys:
        dicts = data[key]
        if isinstance(dicts, dict):
            dicts = [dicts]
        if not isinstance(dicts, list) or not all(isinstance(d, dict) for d in dicts):
            raise SubmissionError(f"{path}: {key!r} must be a list of {{token: Trajectory}} dicts")
        predictions[key] = []
        for index, entries in enumerate(dicts):
            parsed = {}
            for token, value in entries.items():
                where = f"{path}: {key}[{index}][{token!r}]"
                record = _records(value, where)
                sampling = record.trajectory_sampling
                if sampling is not None and (
                    sampling.num_poses != NUM_POSES
                    or not np.isclose(float(sampling.interval_length or 0.0), POSE_DT)
                ):
                    raise SubmissionError(
                        f"{where}: sampled {sampling.num_poses} poses at {sampling.interval_length} s; "
                        f"read_vla plans {NUM_POSES} poses at {POSE_DT} s (NAVSIM's default)"
                    )
                try:
                    parsed[str(token)] = check_poses(record.poses, where)
                except ValueError as error:
                    raise SubmissionError(str(error)) from None
            predictions[key].append(parsed)
    metadata = {key: value for key, value in data.items() if key not in PREDICTION_KEYS}
    return Submission(predictions, metadata)


# ---------------------------------------------------------------------------- writing
class _SubmissionPickler(pickle._Pickler):
    """Pickles our records under NAVSIM's and nuPlan's class names, and numpy's portable name.

    The pure-Python pickler lets the class references be written without the classes being
    importable here; arrays use ``numpy.core.multiarray._reconstruct``, the name both numpy 1
    (NAVSIM's) and numpy 2 load.
    """

    def save_global(self, obj, name=None):
        multiarray = numpy_core("multiarray")
        reconstruct, scalar = multiarray._reconstruct, multiarray.scalar
        names = {
            TrajectoryRecord: TRAJECTORY_CLASS,
            SamplingRecord: SAMPLING_CLASS,
            reconstruct: ("numpy.core.multiarray", "_reconstruct"),
            scalar: ("numpy.core.multiarray", "scalar"),
        }
        try:
            target = names.get(obj)
        except TypeError:  # unhashable
            target = None
        if target is None:
            return super().save_global(obj, name)
        module, qualname = target
        self.save(module)
        self.save(qualname)
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)


def write_submission(
    path,
    trajectories: Mapping[str, np.ndarray] | Submission,
    *,
    team_name: str = "",
    authors: str | list = "",
    email: str = "",
    institution: str = "",
    country: str = "",
    two_stage: bool = False,
    overwrite: bool = False,
) -> Path:
    """Write a NAVSIM submission pickle (atomically; never over an existing file unless asked).

    Args:
        path: the ``.pkl`` file to write.
        trajectories: ``{token: (8, 3) poses}``, or a ``Submission`` whose layout and metadata
            are kept (e.g. one read with ``read_submission`` and refined).
        team_name, authors, email, institution, country: the metadata NAVSIM's leaderboard asks for.
        two_stage: write NAVSIM v2's ``first_stage_predictions`` (and an empty second stage)
            instead of v1's ``predictions``.
        overwrite: replace an existing ``path``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    if isinstance(trajectories, Submission):
        submission = trajectories
    else:
        entries = {
            str(token): check_poses(poses, f"token {token!r}") for token, poses in trajectories.items()
        }
        metadata = {
            "team_name": team_name,
            "authors": authors,
            "email": email,
            "institution": institution,
            "country / region": country,
        }
        layout = (
            {"first_stage_predictions": [entries], "second_stage_predictions": [{}]}
            if two_stage
            else {"predictions": [entries]}
        )
        submission = Submission(layout, metadata)
    data = dict(submission.metadata)
    for key, dicts in submission.predictions.items():
        data[key] = [
            {
                token: TrajectoryRecord(check_poses(poses, token), SamplingRecord())
                for token, poses in d.items()
            }
            for d in dicts
        ]
    buffer = io.BytesIO()
    _SubmissionPickler(buffer, protocol=4).dump(data)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        tmp.write_bytes(buffer.getvalue())
    return path
