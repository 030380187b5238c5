"""Computing dataset statistics from a training split (the schema and the file: ``read_vla.statistics``).

- ``residual_scale`` ``[K]``: ``s_t``, the 90th percentile over the training set of
  ``r_t = ||v * t_k - p_gt(t_k)||`` per pose (``read_vla.field.targets.residual_scales``);
- ``trajectory_mean``/``trajectory_std`` ``[K][3]``, ``velocity_*``/``acceleration_*`` ``[2]``;
- ``residual_mean``/``residual_std`` ``[K][2]``: of ``trajectory[..., :2] - v * t_k``, the
  offset from the constant-velocity rollout (what a head predicting offsets regresses);
- ``command_counts`` and ``split_sizes``.

Standard deviations are floored at ``MIN_STD`` so normalising never divides by zero.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import torch

from read_vla.conventions import COMMANDS, NUM_POSES
from read_vla.data.schema import SCHEMA_VERSION
from read_vla.field.grid import FieldGrid
from read_vla.field.targets import constant_velocity_rollout, residual_scales
from read_vla.statistics import RESIDUAL_QUANTILE, STATISTICS_FILE, DatasetStatistics

__all__ = [
    "MIN_STD",
    "RESIDUAL_QUANTILE",
    "STATISTICS_FILE",
    "DatasetStatistics",
    "StatisticsAccumulator",
    "compute_statistics",
]

MIN_STD = 1e-2  # metres, radians, m/s or m/s^2: floor of every stored standard deviation


# ---------------------------------------------------------------------------- computing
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
    rollout = constant_velocity_rollout(torch.from_numpy(vel), FieldGrid().slice_times(dtype=torch.float64))
    offsets = traj[..., :2] - rollout.numpy()  # (N, K, 2)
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
