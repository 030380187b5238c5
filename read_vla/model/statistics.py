"""Dataset statistics the planner normalises its targets and ego state with.

A statistics dict (written by the data builders as ``statistics.json`` and saved beside
every checkpoint) holds, for ``K`` poses:

| key | shape | meaning |
| --- | --- | --- |
| ``residual_scale`` | ``[K]`` | 90th-percentile distance of the expert from ``v * t_k`` (m), Eq. (7)'s ``s_t`` |
| ``trajectory_mean``, ``trajectory_std`` | ``[K][3]`` | per-pose mean and spread of ``(x, y, heading)`` |
| ``velocity_mean``, ``velocity_std`` | ``[2]`` | ego velocity ``(vx, vy)``, m/s |
| ``acceleration_mean``, ``acceleration_std`` | ``[2]`` | ego acceleration ``(ax, ay)``, m/s^2 |
| ``residual_mean``, ``residual_std`` | ``[K][2]`` | offset of the expert from the constant-velocity rollout |

Other keys (counts, provenance) are kept and written back untouched.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

STATISTICS_FILE = "statistics.json"


def statistics_shapes(num_poses: int) -> dict[str, tuple[int, ...]]:
    """The required keys and their shapes for ``num_poses`` poses."""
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


def default_statistics(num_poses: int) -> dict[str, torch.Tensor]:
    """Identity statistics (means 0, spreads and scales 1) for a model built without data."""
    out = {}
    for key, shape in statistics_shapes(num_poses).items():
        fill = 0.0 if key.endswith("_mean") else 1.0
        out[key] = torch.full(shape, fill, dtype=torch.float32)
    return out


def check_statistics(statistics: dict, num_poses: int, source: str = "statistics") -> dict[str, torch.Tensor]:
    """Validate a statistics dict and return its required entries as float32 tensors.

    Args:
        statistics: the dict (lists or tensors as values).
        num_poses: ``K``.
        source: where the dict came from, for error messages (e.g. a file path).

    Raises:
        ValueError: naming ``source`` and the key on a missing key, a wrong shape, a non-finite
            value, or a spread/scale that is not positive.
    """
    if not isinstance(statistics, dict):
        raise ValueError(f"{source}: statistics must be a dict, got {type(statistics).__name__}")
    out = {}
    for key, shape in statistics_shapes(num_poses).items():
        if key not in statistics:
            raise ValueError(
                f"{source}: missing key {key!r}; statistics need {', '.join(statistics_shapes(num_poses))} "
                "(build them with the data builders)"
            )
        try:
            value = torch.as_tensor(statistics[key], dtype=torch.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{source}: {key!r} is not numeric ({error})") from error
        if tuple(value.shape) != shape:
            raise ValueError(f"{source}: {key!r} must have shape {list(shape)}, got {list(value.shape)}")
        if not torch.isfinite(value).all():
            raise ValueError(f"{source}: {key!r} contains NaN or Inf")
        if not key.endswith("_mean") and (value <= 0).any():
            raise ValueError(
                f"{source}: {key!r} must be positive everywhere, got min {float(value.min()):.6g}"
            )
        out[key] = value.to(torch.float32)
    return out


def statistics_to_json(statistics: dict) -> dict:
    """A JSON-ready copy: tensors become nested lists of floats, other values pass through."""
    out = {}
    for key, value in statistics.items():
        out[key] = value.tolist() if isinstance(value, torch.Tensor) else value
    return out


def read_statistics(path, num_poses: int) -> tuple[dict[str, torch.Tensor], dict]:
    """Read ``statistics.json``: ``(required entries as tensors, the other keys)``."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: statistics file not found") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from error
    required = check_statistics(raw, num_poses, source=str(path))
    extra = {k: v for k, v in raw.items() if k not in required}
    return required, extra


def write_statistics(path, statistics: dict[str, torch.Tensor], extra: dict | None = None) -> None:
    """Write ``statistics.json`` (float32 values printed exactly, so a read gives the same bits)."""
    payload = dict(extra or {})
    for key, value in statistics.items():
        # float32 -> Python float is exact and json prints the shortest repr that round-trips.
        payload[key] = value.to(torch.float32).tolist()
    text = json.dumps(payload, indent=2, sort_keys=True, allow_nan=False)
    Path(path).write_text(text + "\n")
