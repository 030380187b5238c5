"""Dataset statistics: the one schema of ``statistics.json``, shared by ``data`` and ``model``.

The data builders compute the statistics of a training split (``read_vla.data.dataset_statistics``)
and write them beside the data; the model normalises its targets and ego state with them and
saves them beside every checkpoint. Both read and write the file through this module, which
imports nothing of the project but ``read_vla.conventions``. For ``K`` poses it holds:

| key | shape | meaning |
| --- | --- | --- |
| ``residual_scale`` | ``[K]`` | 90th-percentile distance of the expert from ``v * t_k`` (m), Eq. (7)'s ``s_t`` |
| ``trajectory_mean``, ``trajectory_std`` | ``[K][3]`` | per-pose mean and spread of ``(x, y, heading)`` |
| ``velocity_mean``, ``velocity_std`` | ``[2]`` | ego velocity ``(vx, vy)``, m/s |
| ``acceleration_mean``, ``acceleration_std`` | ``[2]`` | ego acceleration ``(ax, ay)``, m/s^2 |
| ``residual_mean``, ``residual_std`` | ``[K][2]`` | offset of the expert from the constant-velocity rollout |

and, from the builders, ``schema_version``, ``num_scenes``, ``command_counts``,
``split_sizes`` and ``residual_quantile``. A model keeps the keys it does not use and writes
them back untouched. Spreads and scales are positive, every value is finite.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from read_vla.conventions import COMMANDS, NUM_POSES

STATISTICS_FILE = "statistics.json"
RESIDUAL_QUANTILE = 0.9  # the paper's 90th percentile


def statistics_shapes(num_poses: int = NUM_POSES) -> dict[str, tuple[int, ...]]:
    """The array keys every statistics file holds, and their shapes for ``num_poses`` poses."""
    K = num_poses
    return {
        "residual_scale": (K,),
        "trajectory_mean": (K, 3),
        "trajectory_std": (K, 3),
        "velocity_mean": (2,),
        "velocity_std": (2,),
        "acceleration_mean": (2,),
        "acceleration_std": (2,),
        "residual_mean": (K, 2),
        "residual_std": (K, 2),
    }


def default_statistics(num_poses: int = NUM_POSES) -> dict[str, torch.Tensor]:
    """Identity statistics (means 0, spreads and scales 1) for a model built without data."""
    out = {}
    for key, shape in statistics_shapes(num_poses).items():
        fill = 0.0 if key.endswith("_mean") else 1.0
        out[key] = torch.full(shape, fill, dtype=torch.float32)
    return out


def _checked(statistics: Mapping, num_poses: int, source: str) -> dict[str, torch.Tensor]:
    """The array entries of ``statistics`` as float64 tensors, each checked (see ``check_statistics``)."""
    if not isinstance(statistics, Mapping):
        raise ValueError(f"{source}: statistics must be a dict, got {type(statistics).__name__}")
    shapes = statistics_shapes(num_poses)
    out = {}
    for key, shape in shapes.items():
        if key not in statistics:
            raise ValueError(
                f"{source}: missing key {key!r}; statistics need {', '.join(shapes)} "
                "(build them with the data builders)"
            )
        try:
            value = torch.as_tensor(statistics[key], dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as error:
            raise ValueError(f"{source}: {key!r} is not numeric ({error})") from None
        if tuple(value.shape) != shape:
            raise ValueError(f"{source}: {key!r} must have shape {list(shape)}, got {list(value.shape)}")
        if not torch.isfinite(value).all():
            raise ValueError(f"{source}: {key!r} contains NaN or Inf")
        if not key.endswith("_mean") and (value <= 0).any():
            raise ValueError(
                f"{source}: {key!r} must be positive everywhere, got min {float(value.min()):.6g}"
            )
        out[key] = value
    return out


def check_statistics(
    statistics: Mapping, num_poses: int, source: str = "statistics"
) -> dict[str, torch.Tensor]:
    """Validate a statistics mapping and return its array entries as float32 tensors.

    Args:
        statistics: the mapping (lists or tensors as values).
        num_poses: ``K``.
        source: where the mapping came from, for error messages (e.g. a file path).

    Raises:
        ValueError: naming ``source`` and the key on a missing key, a wrong shape, a non-finite
            value, or a spread/scale that is not positive.
    """
    return {key: value.to(torch.float32) for key, value in _checked(statistics, num_poses, source).items()}


# ---------------------------------------------------------------------------- the file
def statistics_path(path) -> Path:
    """``path`` itself, or ``path / statistics.json`` when ``path`` is a folder."""
    path = Path(path)
    return path / STATISTICS_FILE if path.is_dir() else path


def read_statistics_file(path) -> dict:
    """The raw mapping of a statistics file (or of ``statistics.json`` inside a folder)."""
    path = statistics_path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: statistics file does not exist") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: statistics must be a JSON object, got {type(raw).__name__}")
    return raw


def read_statistics(path, num_poses: int = NUM_POSES) -> tuple[dict[str, torch.Tensor], dict]:
    """Read a statistics file: ``(array entries as float32 tensors, the other keys)``."""
    raw = read_statistics_file(path)
    arrays = check_statistics(raw, num_poses, source=str(statistics_path(path)))
    return arrays, {k: v for k, v in raw.items() if k not in arrays}


def write_statistics(path, statistics: Mapping, extra: Mapping | None = None) -> Path:
    """Write a statistics file (``path``, or ``statistics.json`` inside a folder); returns its path.

    Tensors are written as float32 (exactly: a float32 becomes a Python float, and JSON prints
    the shortest repr that round-trips, so a read gives the same bits); lists pass through.
    Keys are sorted, NaN and Inf refused.
    """
    payload = dict(extra or {})
    for key, value in statistics.items():
        payload[key] = value.to(torch.float32).tolist() if isinstance(value, torch.Tensor) else value
    path = statistics_path(path)
    path.write_text(json.dumps(payload, indent=2, sort_keys=True, allow_nan=False) + "\n")
    return path


# ---------------------------------------------------------------------------- the builders' record
_OPTIONAL = ("command_counts", "split_sizes", "residual_quantile")


@dataclass
class DatasetStatistics:
    """Statistics of a scene dataset's training split, as the builders write them."""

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
        arrays = _checked(
            {name: getattr(self, name) for name in statistics_shapes()}, NUM_POSES, "DatasetStatistics"
        )
        for name, value in arrays.items():
            setattr(self, name, value.tolist())  # float64 lists
        if not isinstance(self.num_scenes, int) or self.num_scenes < 1:
            raise ValueError(
                f"DatasetStatistics.num_scenes must be a positive integer, got {self.num_scenes!r}"
            )
        unknown = sorted(set(self.command_counts) - set(COMMANDS))
        if unknown:
            raise ValueError(f"DatasetStatistics.command_counts has unknown command(s) {unknown}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping, source: str = "dataset statistics") -> DatasetStatistics:
        known = set(cls.__dataclass_fields__)
        missing = sorted(known - set(_OPTIONAL) - set(statistics_shapes()) - set(data))
        if missing:
            raise ValueError(f"{source}: missing key {missing[0]!r}")
        _checked(data, NUM_POSES, source)
        return cls(**{k: v for k, v in data.items() if k in known})

    def to_json(self, path) -> Path:
        """Write to ``path`` (a file, or a folder for ``statistics.json``); returns the file."""
        return write_statistics(path, self.to_dict())

    @classmethod
    def from_json(cls, path) -> DatasetStatistics:
        """Read from a JSON file, or from ``statistics.json`` inside a folder."""
        return cls.from_dict(read_statistics_file(path), source=str(statistics_path(path)))

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every array statistic as a float32 tensor, keyed by name."""
        return {name: torch.tensor(getattr(self, name), dtype=torch.float32) for name in statistics_shapes()}
