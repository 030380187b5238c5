"""The BEV grid every field, mask and loss lives on.

Conventions (``read_vla/conventions.py``): NAVSIM's ego frame, x forward, y left. The grid covers
``x in [x_min, x_max)`` and ``y in [y_min, y_max)`` with square cells of ``resolution``
metres. Rows ``i`` run along x (``height`` of them), columns ``j`` along y (``width``).
Cell ``(i, j)`` has centre ``(x_min + (i + 0.5) * res, y_min + (j + 0.5) * res)``.
Slice ``k`` of a field is the time ``slice_dt * (k + 1)``: ``slice_times`` is the project's one
definition of the planning horizon (the pose times of every trajectory are the slice times of
the default grid, ``conventions.NUM_POSES`` slices every ``conventions.POSE_DT`` seconds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from read_vla.conventions import NUM_POSES, POSE_DT


def _is_multiple(span: float, step: float) -> bool:
    ratio = span / step
    return abs(ratio - round(ratio)) < 1e-6 * max(1.0, abs(ratio))


@dataclass(frozen=True)
class FieldGrid:
    """Extents and resolution of the risk-field grid (default: NAVSIM's 80 x 64 m)."""

    x_min: float = 0.0  # rear edge of the grid along x (metres, ego frame)
    x_max: float = 80.0  # front edge along x, exclusive
    y_min: float = -32.0  # right edge along y, inclusive
    y_max: float = 32.0  # left edge along y, exclusive
    resolution: float = 1.0  # side of one square cell in metres
    num_slices: int = NUM_POSES  # number of future time slices T (the trajectory's K poses)
    slice_dt: float = POSE_DT  # seconds between slices; slice k is at slice_dt * (k + 1)

    def __post_init__(self) -> None:
        for name in ("x_min", "x_max", "y_min", "y_max", "resolution", "slice_dt"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"FieldGrid.{name} must be a finite number, got {value!r}")
        if self.resolution <= 0:
            raise ValueError(f"FieldGrid.resolution must be positive, got {self.resolution}")
        if self.slice_dt <= 0:
            raise ValueError(f"FieldGrid.slice_dt must be positive, got {self.slice_dt}")
        if not isinstance(self.num_slices, int) or self.num_slices < 1:
            raise ValueError(f"FieldGrid.num_slices must be a positive integer, got {self.num_slices!r}")
        if self.x_max <= self.x_min:
            raise ValueError(f"FieldGrid needs x_max > x_min, got x_min={self.x_min}, x_max={self.x_max}")
        if self.y_max <= self.y_min:
            raise ValueError(f"FieldGrid needs y_max > y_min, got y_min={self.y_min}, y_max={self.y_max}")
        for axis, lo, hi in (("x", self.x_min, self.x_max), ("y", self.y_min, self.y_max)):
            if not _is_multiple(hi - lo, self.resolution):
                raise ValueError(
                    f"FieldGrid {axis} extent {hi - lo} m ({axis}_min={lo}, {axis}_max={hi}) is not a "
                    f"multiple of resolution={self.resolution} m; choose extents divisible by it"
                )

    # ------------------------------------------------------------------ sizes
    @property
    def height(self) -> int:
        """Number of rows H, along x."""
        return int(round((self.x_max - self.x_min) / self.resolution))

    @property
    def width(self) -> int:
        """Number of columns W, along y."""
        return int(round((self.y_max - self.y_min) / self.resolution))

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(T, H, W)`` of one sample's field slices."""
        return (self.num_slices, self.height, self.width)

    # ------------------------------------------------------------------ coordinates
    def x_centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``(H,)`` x coordinate of each row's centre."""
        i = torch.arange(self.height, device=device, dtype=torch.float64)
        return (self.x_min + (i + 0.5) * self.resolution).to(dtype)

    def y_centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``(W,)`` y coordinate of each column's centre."""
        j = torch.arange(self.width, device=device, dtype=torch.float64)
        return (self.y_min + (j + 0.5) * self.resolution).to(dtype)

    def cell_centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``(H, W, 2)`` of ``(x, y)`` cell centres."""
        xs = self.x_centers(device, dtype)
        ys = self.y_centers(device, dtype)
        gx, gy = torch.meshgrid(xs, ys, indexing="ij")
        return torch.stack([gx, gy], dim=-1)

    def slice_times(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``(T,)`` time of each slice in seconds, ``slice_dt * (k + 1)``."""
        k = torch.arange(self.num_slices, device=device, dtype=torch.float64)
        return (self.slice_dt * (k + 1)).to(dtype)

    # ------------------------------------------------------------------ world <-> cell
    def world_to_continuous(self, points: torch.Tensor) -> torch.Tensor:
        """Continuous cell coordinates ``(..., 2)`` of ``(row, col)``; cell centres are integers."""
        u = (points[..., 0] - self.x_min) / self.resolution - 0.5
        v = (points[..., 1] - self.y_min) / self.resolution - 0.5
        return torch.stack([u, v], dim=-1)

    def world_to_cell(self, points: torch.Tensor) -> torch.Tensor:
        """Index ``(..., 2)`` long of the cell containing each point (may lie outside the grid)."""
        i = torch.floor((points[..., 0] - self.x_min) / self.resolution)
        j = torch.floor((points[..., 1] - self.y_min) / self.resolution)
        return torch.stack([i, j], dim=-1).long()

    def cell_to_world(self, index: torch.Tensor) -> torch.Tensor:
        """Centre ``(..., 2)`` of cells given as ``(..., 2)`` ``(row, col)`` indices."""
        index = index.to(torch.float64)
        x = self.x_min + (index[..., 0] + 0.5) * self.resolution
        y = self.y_min + (index[..., 1] + 0.5) * self.resolution
        return torch.stack([x, y], dim=-1).to(torch.get_default_dtype())

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """``(...)`` bool: whether each point ``(..., 2)`` lies inside the grid's extent."""
        x, y = points[..., 0], points[..., 1]
        return (x >= self.x_min) & (x < self.x_max) & (y >= self.y_min) & (y < self.y_max)

    def time_to_slice(self, times: torch.Tensor) -> torch.Tensor:
        """Continuous slice coordinate of ``times`` (seconds): slice k sits at k."""
        return times / self.slice_dt - 1.0

    def to_dict(self) -> dict:
        return {
            "x_min": self.x_min,
            "x_max": self.x_max,
            "y_min": self.y_min,
            "y_max": self.y_max,
            "resolution": self.resolution,
            "num_slices": self.num_slices,
            "slice_dt": self.slice_dt,
        }
