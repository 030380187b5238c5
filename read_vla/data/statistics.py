"""Dataset statistics, computed once from the training split and saved beside the data.

``statistics.json`` holds what the model and the training recipe need to normalise targets
and to scale the kinematic-residual constraint (Sec. 3.2 of the paper):

- ``residual_scale`` ``[K]``: ``s_t``, the 90th percentile over the training set of
  ``r_t = ||v * t_k - p_gt(t_k)||`` per pose (``read_vla.field.targets.residual_scales``);
- ``trajectory_mean``/``trajectory_std`` ``[K][3]``, ``velocity_*``/``acceleration_*`` ``[2]``;
- ``residual_mean``/``residual_std`` ``[K][2]``: of ``trajectory[..., :2] - v * t_k``, the
  offset from the constant-velocity rollout (what a head predicting offsets regresses);
- ``command_counts`` and ``split_sizes``.

Standard deviations are floored at ``MIN_STD`` so normalising never divides by zero.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from read_vla.conventions import COMMANDS, NUM_POSES, POSE_DT
from read_vla.data.schema import SCHEMA_VERSION
from read_vla.field.targets import residual_scales

STATISTICS_FILE = "statistics.json"
MIN_STD = 1e-2  # metres, radians, m/s or m/s^2: floor of every stored standard deviation
RESIDUAL_QUANTILE = 0.9  # the paper's 90th percentile

# Array fields and their shapes (K = NUM_POSES).
_SHAPES = {
    "residual_scale": (NUM_POSES,),
    "trajectory_mean": (NUM_POSES, 3),
    "trajectory_std": (NUM_POSES, 3),
    "velocity_mean": (2,),
    "velocity_std": (2,),
    "acceleration_mean": (2,),
    "acceleration_std": (2,),
    "residual_mean": (NUM_POSES, 2),
    "residual_std": (NUM_POSES, 2),
}


@dataclass
class DatasetStatistics:
    """Statistics of a scene dataset's training split (see the module docstring)."""

    schema_version: str  # schema the data was built with
    num_scenes: int  # scenes the statistics were computed from (the train split)
    residual_scale: list[float]  # [K] s_t in metres
    trajectory_mean: list[list[float]]  # [K][3]
    trajectory_std: list[list[float]]  # [K][3]
    velocity_mean: list[float]  # [2] m/s
    velocity_std: list[float]  # [2]
    acceleration_mean: list[float]  # [2] m/s^2
    acceleration_std: list[float]  # [2]
    residual_mean: list[list[float]]  # [K][2] of trajectory[..., :2] - v * t_k
    residual_std: list[list[float]]  # [K][2]
    command_counts: dict[str, int] = field(default_factory=dict)  # train scenes per command
    split_sizes: dict[str, int] = field(default_factory=dict)  # scenes per split
    residual_quantile: float = RESIDUAL_QUANTILE  # q of residual_scale

    def __post_init__(self) -> None:
        for name, shape in _SHAPES.items():
            try:
                array = np.asarray(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"DatasetStatistics.{name} must be numbers of shape {shape}") from None
            if array.shape != shape:
                raise ValueError(f"DatasetStatistics.{name} must have shape {shape}, got {array.shape}")
            if not np.isfinite(array).all():
                raise ValueError(f"DatasetStatistics.{name} contains NaN or Inf")
            if name.endswith(("_std", "_scale")) and (array <= 0).any():
                raise ValueError(f"DatasetStatistics.{name} must be positive")
            setattr(self, name, array.tolist())
        if not isinstance(self.num_scenes, int) or self.num_scenes < 1:
            raise ValueError(
                f"DatasetStatistics.num_scenes must be a positive integer, got {self.num_scenes!r}"
            )
        unknown = sorted(set(self.command_counts) - set(COMMANDS))
        if unknown:
            raise ValueError(f"DatasetStatistics.command_counts has unknown command(s) {unknown}")

    # ------------------------------------------------------------------ io
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> DatasetStatistics:
        known = set(cls.__dataclass_fields__)
        required = {n for n in known if n not in ("command_counts", "split_sizes", "residual_quantile")}
        missing = sorted(required - set(data))
        if missing:
            raise ValueError(f"dataset statistics lack {', '.join(missing)}")
        return cls(**{k: v for k, v in data.items() if k in known})

    def to_json(self, path) -> None:
        """Write the statistics as JSON to ``path`` (a file, or a directory for ``statistics.json``)."""
        path = Path(path)
        if path.is_dir():
            path = path / STATISTICS_FILE
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_json(cls, path) -> DatasetStatistics:
        """Read statistics from a JSON file, or from ``statistics.json`` inside a directory."""
        path = Path(path)
        if path.is_dir():
            path = path / STATISTICS_FILE
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path} does not exist") from None
        except json.JSONDecodeError as error:
            raise ValueError(f"{path} is not valid JSON: {error}") from None
        try:
            return cls.from_dict(data)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: {error}") from None

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every array statistic as a float32 tensor, keyed by name."""
        return {name: torch.tensor(getattr(self, name), dtype=torch.float32) for name in _SHAPES}


# ---------------------------------------------------------------------------- computing
def pose_times(num_poses: int = NUM_POSES) -> np.ndarray:
    """``(K,)`` pose times ``t_k = 0.5 * (k + 1)`` in seconds."""
    return POSE_DT * (np.arange(num_poses, dtype=np.float64) + 1.0)


def _std(values: np.ndarray) -> list:
    return np.maximum(values.std(axis=0), MIN_STD).tolist()


def compute_statistics(
    trajectories,
    velocities,
    accelerations,
    commands: Iterable[str],
    split_sizes: Mapping[str, int] | None = None,
    q: float = RESIDUAL_QUANTILE,
) -> DatasetStatistics:
    """Statistics of a training split.

    Args:
        trajectories: ``(N, K, 3)`` expert poses.
        velocities: ``(N, 2)`` ego velocities.
        accelerations: ``(N, 2)`` ego accelerations.
        commands: the ``N`` canonical command strings.
        split_sizes: scenes per split, stored for reference.
        q: quantile of ``residual_scale`` (the paper uses 0.9).

    Returns:
        The ``DatasetStatistics`` (population standard deviations, floored at ``MIN_STD``).
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    vel = np.asarray(velocities, dtype=np.float64)
    acc = np.asarray(accelerations, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[1:] != (NUM_POSES, 3) or len(traj) == 0:
        raise ValueError(f"trajectories must have shape (N >= 1, {NUM_POSES}, 3), got {traj.shape}")
    if vel.shape != (len(traj), 2) or acc.shape != (len(traj), 2):
        raise ValueError(
            f"velocities and accelerations must have shape ({len(traj)}, 2), got {vel.shape} and {acc.shape}"
        )
    offsets = traj[..., :2] - vel[:, None, :] * pose_times()[None, :, None]  # (N, K, 2)
    counts = {command: 0 for command in COMMANDS}
    for command in commands:
        counts[command] += 1
    return DatasetStatistics(
        schema_version=SCHEMA_VERSION,
        num_scenes=len(traj),
        residual_scale=residual_scales(traj, vel, q=q).tolist(),
        trajectory_mean=traj.mean(axis=0).tolist(),
        trajectory_std=_std(traj),
        velocity_mean=vel.mean(axis=0).tolist(),
        velocity_std=_std(vel),
        acceleration_mean=acc.mean(axis=0).tolist(),
        acceleration_std=_std(acc),
        residual_mean=offsets.mean(axis=0).tolist(),
        residual_std=_std(offsets),
        command_counts=counts,
        split_sizes=dict(split_sizes or {}),
        residual_quantile=float(q),
    )


class StatisticsAccumulator:
    """Collects the per-scene values statistics need while a builder streams rows."""

    def __init__(self) -> None:
        self.trajectories: list[np.ndarray] = []
        self.velocities: list[np.ndarray] = []
        self.accelerations: list[np.ndarray] = []
        self.commands: list[str] = []

    def add(self, row: Mapping) -> None:
        self.trajectories.append(np.asarray(row["trajectory"], dtype=np.float64))
        self.velocities.append(np.asarray(row["ego_velocity"], dtype=np.float64))
        self.accelerations.append(np.asarray(row["ego_acceleration"], dtype=np.float64))
        self.commands.append(row["command"])

    def __len__(self) -> int:
        return len(self.commands)

    def compute(self, split_sizes: Mapping[str, int] | None = None) -> DatasetStatistics:
        if not self.commands:
            raise ValueError("no training scenes to compute statistics from; the train split is empty")
        return compute_statistics(
            np.stack(self.trajectories),
            np.stack(self.velocities),
            np.stack(self.accelerations),
            self.commands,
            split_sizes=split_sizes,
        )
