"""Targets for the field constraints: rasterised masks, the kinematic rollout, residual scales.

Rasterisation rule: a cell counts when its **centre** lies inside the shape, boundary
included. For agent boxes the cell holding the box's own centre counts too (when it lies on
the grid): on a 1 m grid about half of all 0.7 x 0.7 m pedestrians cover no cell centre, and
the most vulnerable road users would otherwise get no agent constraint. A 1 m raster is
meant for the field losses; exact geometry (scoring, drivable-area checks) uses the polygons
themselves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from read_vla import geometry

from .grid import FieldGrid

# The box test has one owner, numpy and torch alike; the field's masks import it from here too.
points_in_boxes = geometry.points_in_boxes


def _as_tensor(value, name: str, dtype=torch.float32) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        tensor = value.to(dtype)
    else:
        tensor = torch.as_tensor(np.asarray(value, dtype=np.float64), dtype=dtype)
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} contains NaN or Inf")
    return tensor


def rasterize_boxes(boxes, grid: FieldGrid, valid=None, include_center_cell: bool = True) -> torch.Tensor:
    """Occupancy masks of rotated boxes, one mask per slice.

    Args:
        boxes: ``(T, N, 5)`` boxes ``(x, y, heading, length, width)`` per slice (a ``(N, 5)``
            input is treated as a single slice). ``N`` may be 0. Invalid boxes may hold NaN.
        grid: the field grid.
        valid: optional ``(T, N)`` bool; invalid boxes are ignored.
        include_center_cell: also mark the cell containing each valid box's centre, so no
            small agent vanishes from the raster (module docstring).

    Returns:
        ``(T, H, W)`` bool, True where a cell centre lies inside any valid box of that slice.
    """
    if isinstance(boxes, torch.Tensor):
        boxes = boxes.to(torch.float32)
    else:
        boxes = torch.as_tensor(np.asarray(boxes, dtype=np.float64), dtype=torch.float32)
    if boxes.dim() == 2:
        boxes = boxes[None]
    if boxes.dim() != 3 or boxes.shape[-1] != 5:
        raise ValueError(
            f"boxes must have shape (T, N, 5) of (x, y, heading, length, width), got {tuple(boxes.shape)}"
        )
    T, N, _ = boxes.shape
    if valid is None:
        valid_t = torch.ones(T, N, dtype=torch.bool)
    else:
        valid_t = torch.as_tensor(np.asarray(valid), dtype=torch.bool)
        if valid_t.numel() != T * N:
            raise ValueError(f"valid must have shape ({T}, {N}) like boxes, got {tuple(valid_t.shape)}")
        valid_t = valid_t.reshape(T, N)
    used = boxes[valid_t]
    if not torch.isfinite(used).all():
        raise ValueError("boxes contain NaN or Inf in valid entries")
    if (used[:, 3:] < 0).any():
        raise ValueError("boxes have a negative length or width (columns 3 and 4)")
    H, W = grid.height, grid.width
    out = torch.zeros(T * H * W, dtype=torch.bool)
    slices, index = valid_t.nonzero(as_tuple=True)
    if slices.numel() == 0:
        return out.reshape(T, H, W)
    b = boxes[slices, index]  # (M, 5): every valid box, of slice `slices`
    centers = grid.cell_centers().reshape(-1, 2)  # (HW, 2)
    # Only the cells around each box can hold its centre points: a centre inside the box lies
    # within half the box's diagonal of the box's centre, so within `reach` cells of the cell
    # nearest to it (rounding adds half a cell; one more keeps float error out).
    reach = math.ceil(float((0.5 * torch.hypot(b[:, 3], b[:, 4])).max()) / grid.resolution + 1.0)
    if (2 * reach + 1) ** 2 < H * W:
        offsets = torch.arange(-reach, reach + 1)
        nearest = torch.round(grid.world_to_continuous(b[:, :2])).long()  # (M, 2), may lie off the grid
        rows = nearest[:, 0, None] + offsets  # (M, D)
        cols = nearest[:, 1, None] + offsets
        on_grid = (((rows >= 0) & (rows < H))[:, :, None] & ((cols >= 0) & (cols < W))[:, None, :]).flatten(1)
        cells = rows.clamp(0, H - 1)[:, :, None] * W + cols.clamp(0, W - 1)[:, None, :]
        cells = cells.flatten(1)  # (M, D*D) flat cell indices
    else:  # boxes as large as the grid: test every cell
        cells = torch.arange(H * W).expand(b.shape[0], -1)
        on_grid = torch.ones_like(cells, dtype=torch.bool)
    points = centers[cells]  # (M, K, 2)
    hit = geometry.coordinates_in_boxes(points[..., 0], points[..., 1], b) & on_grid
    out[(slices[:, None] * (H * W) + cells)[hit]] = True
    if include_center_cell:
        on = grid.contains(b[:, :2])
        own = grid.world_to_cell(b[on, :2])
        out[slices[on] * (H * W) + own[:, 0] * W + own[:, 1]] = True
    return out.reshape(T, H, W)


def points_in_polygon(points: torch.Tensor, polygon: torch.Tensor) -> torch.Tensor:
    """Even-odd point-in-polygon test; points on an edge count as inside (``read_vla.geometry``'s).

    Args:
        points: ``(P, 2)``.
        polygon: ``(V, 2)`` vertices, open or closed (the last vertex may repeat the first).

    Returns:
        ``(P,)`` bool, on the points' device.
    """
    inside = geometry.points_in_polygon(
        points.detach().to("cpu", torch.float64).numpy(), polygon.detach().to("cpu", torch.float64).numpy()
    )
    return torch.from_numpy(inside).to(points.device)


def rasterize_polygons(polygons: Sequence, grid: FieldGrid) -> torch.Tensor:
    """Union of filled polygons as a ``(H, W)`` bool mask (cell centre inside any polygon).

    Args:
        polygons: a sequence of ``(V, 2)`` vertex arrays in the ego frame (V >= 3). An empty
            sequence gives an all-False mask.
        grid: the field grid.
    """
    H, W = grid.height, grid.width
    centers = grid.cell_centers().reshape(-1, 2)
    mask = torch.zeros(H * W, dtype=torch.bool)
    for index, polygon in enumerate(polygons):
        poly = _as_tensor(polygon, f"polygons[{index}]", dtype=torch.float64)
        if poly.dim() != 2 or poly.shape[-1] != 2 or poly.shape[0] < 3:
            raise ValueError(f"polygons[{index}] must have shape (V >= 3, 2), got {tuple(poly.shape)}")
        lo, hi = poly.min(dim=0).values, poly.max(dim=0).values
        near = (
            (centers[:, 0] >= lo[0])
            & (centers[:, 0] <= hi[0])
            & (centers[:, 1] >= lo[1])
            & (centers[:, 1] <= hi[1])
        )
        if not near.any():
            continue
        idx = near.nonzero().squeeze(1)
        mask[idx] |= points_in_polygon(centers[idx], poly)
    return mask.reshape(H, W)


def constant_velocity_rollout(velocity: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """Constant-velocity positions ``p_kin(t) = v * t`` (Sec. 3.2, kinematic residual).

    Args:
        velocity: ``(B, 2)`` ego velocity ``(vx, vy)`` in m/s, ego frame.
        times: ``(K,)`` query times in seconds.

    Returns:
        ``(B, K, 2)`` positions in metres.
    """
    if velocity.dim() != 2 or velocity.shape[-1] != 2:
        raise ValueError(f"velocity must have shape (B, 2), got {tuple(velocity.shape)}")
    if times.dim() != 1:
        raise ValueError(f"times must have shape (K,), got {tuple(times.shape)}")
    times = times.to(device=velocity.device, dtype=velocity.dtype)
    return velocity[:, None, :] * times[None, :, None]


def kinematic_residuals(
    trajectories: torch.Tensor, velocities: torch.Tensor, times: torch.Tensor
) -> torch.Tensor:
    """``r_t = ||p_kin(t) - p_gt(t)||``: ``(N, K)`` from trajectories ``(N, K, >=2)`` and velocities ``(N, 2)``."""
    p_kin = constant_velocity_rollout(velocities, times)
    return torch.linalg.vector_norm(p_kin - trajectories[..., :2], dim=-1)


def residual_scales(
    trajectories,
    velocities,
    q: float = 0.9,
    times=None,
    min_scale: float = 0.1,
) -> torch.Tensor:
    """Per-slice scale ``s_t`` of the kinematic residual: its ``q``-quantile over a training set.

    Args:
        trajectories: ``(N, K, 3)`` (or ``(N, K, 2)``) expert poses.
        velocities: ``(N, 2)`` ego velocities.
        q: quantile in (0, 1]; the paper uses the 90th percentile.
        times: ``(K,)`` pose times; default the slice times of a ``FieldGrid`` with ``K`` slices.
        min_scale: floor in metres so a set with no deviation at some slice (e.g. all
            stationary at t=0.5 s) does not divide by zero.

    Returns:
        ``(K,)`` float32 scales in metres.
    """
    traj = _as_tensor(trajectories, "trajectories", dtype=torch.float64)
    vel = _as_tensor(velocities, "velocities", dtype=torch.float64)
    if traj.dim() != 3 or traj.shape[-1] < 2:
        raise ValueError(f"trajectories must have shape (N, K, 3), got {tuple(traj.shape)}")
    if vel.shape != (traj.shape[0], 2):
        raise ValueError(f"velocities must have shape ({traj.shape[0]}, 2), got {tuple(vel.shape)}")
    if traj.shape[0] == 0:
        raise ValueError("residual_scales needs at least one trajectory")
    if not 0.0 < q <= 1.0:
        raise ValueError(f"q must lie in (0, 1], got {q}")
    if times is None:
        times = FieldGrid(num_slices=traj.shape[1]).slice_times(dtype=torch.float64)
    else:
        times = _as_tensor(times, "times", dtype=torch.float64)
    residual = kinematic_residuals(traj, vel, times)  # (N, K)
    scale = torch.quantile(residual, q, dim=0)
    return scale.clamp_min(min_scale).to(torch.float32)
