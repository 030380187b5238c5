"""Cheap planners that any learned planner must beat, from the ego state alone.

Each baseline maps the ego velocity and acceleration (ego frame) to ``(N, K, 3)`` rear-axle
poses at ``t_k = 0.5 (k + 1)`` s, the project's trajectory convention. They see no image,
no map and no command, which is what makes them baselines: a model that does not beat
them has not learned to look.
"""

from __future__ import annotations

import torch

from read_vla.field.grid import FieldGrid
from read_vla.field.targets import constant_velocity_rollout

# Below this speed (m/s) the direction of travel is unknown and the heading stays 0.
_MIN_SPEED = 0.1


def _direction(velocity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Speed ``(N,)``, unit direction ``(N, 2)`` and heading ``(N,)`` of travel."""
    speed = torch.linalg.vector_norm(velocity, dim=-1)
    moving = speed > _MIN_SPEED
    unit_x = torch.tensor([1.0, 0.0], dtype=velocity.dtype).expand_as(velocity)
    direction = torch.where(moving[:, None], velocity / speed.clamp_min(1e-12)[:, None], unit_x)
    heading = torch.where(moving, torch.atan2(velocity[:, 1], velocity[:, 0]), torch.zeros_like(speed))
    return speed, direction, heading


def _check_state(name: str, value: torch.Tensor) -> torch.Tensor:
    value = torch.as_tensor(value, dtype=torch.float64)
    if value.dim() != 2 or value.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {tuple(value.shape)}")
    return value


def constant_velocity(velocity: torch.Tensor, acceleration: torch.Tensor | None = None) -> torch.Tensor:
    """Keep the current velocity: ``p(t) = v t`` with the heading of ``v``.

    Args:
        velocity: ``(N, 2)`` m/s.
        acceleration: ignored (accepted so every baseline has the same signature).

    Returns:
        ``(N, K, 3)`` float64 poses.
    """
    velocity = _check_state("velocity", velocity)
    times = FieldGrid().slice_times(dtype=torch.float64)  # (K,) the pose times
    _, _, heading = _direction(velocity)
    xy = constant_velocity_rollout(velocity, times)  # (N, K, 2)
    return torch.cat([xy, heading[:, None, None].expand(-1, len(times), 1)], dim=-1)


def constant_acceleration(velocity: torch.Tensor, acceleration: torch.Tensor) -> torch.Tensor:
    """Keep the current longitudinal acceleration along the direction of travel, never reversing.

    Distance ``d(t) = s t + a t^2 / 2`` with ``s = |v|`` and ``a`` the acceleration's
    component along ``v``; a braking ego stops at ``t = -s / a`` and stays there.

    Args:
        velocity: ``(N, 2)`` m/s.
        acceleration: ``(N, 2)`` m/s^2.

    Returns:
        ``(N, K, 3)`` float64 poses.
    """
    velocity = _check_state("velocity", velocity)
    acceleration = _check_state("acceleration", acceleration)
    times = FieldGrid().slice_times(dtype=torch.float64)[None, :]  # (1, K) the pose times
    speed, direction, heading = _direction(velocity)
    along = (acceleration * direction).sum(dim=-1)  # (N,)
    # A stopped ego that brakes stays put; one that starts (a > 0) moves along x.
    stop_time = torch.where(
        along < 0, speed / (-along).clamp_min(1e-12), torch.full_like(speed, float("inf"))
    )
    t = torch.minimum(times, stop_time[:, None])  # (N, K)
    distance = speed[:, None] * t + 0.5 * along[:, None] * t**2
    xy = distance[..., None] * direction[:, None, :]
    return torch.cat([xy, heading[:, None, None].expand(-1, times.shape[1], 1)], dim=-1)


# name -> planner(velocity (N, 2), acceleration (N, 2)) -> (N, K, 3)
BASELINES = {
    "constant_velocity": constant_velocity,
    "constant_acceleration": constant_acceleration,
}
