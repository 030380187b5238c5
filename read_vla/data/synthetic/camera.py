"""The front camera: a pinhole looking forward from the ego, slightly pitched down.

Image coordinates are continuous ``(u, v)`` with u to the right and v down; pixel
``(column, row)`` covers ``[column, column + 1) x [row, row + 1)``, so the optical axis lands
on ``(width / 2, height / 2)``. For a camera at ``(x_c, 0, z_c)`` in the ego frame, pitched
down by ``theta``, a point ``(x, y, z)`` has (with ``dx = x - x_c``, ``dz = z - z_c``)

    depth = dx cos(theta) - dz sin(theta)
    u = width / 2 - f * y / depth
    v = height / 2 - f * (dx sin(theta) + dz cos(theta)) / depth

where ``f = (width / 2) / tan(horizontal_fov / 2)`` (square pixels).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraConfig:
    """Intrinsics and mounting of the front camera."""

    width: int = 256  # image width in pixels (8 x 4 = 32 image tokens at 32 px per Qwen3-VL token)
    height: int = 128  # image height in pixels
    horizontal_fov_deg: float = 90.0  # horizontal field of view
    mount_x: float = 1.8  # metres ahead of the rear axle
    mount_height: float = 1.5  # metres above the ground
    pitch_deg: float = 3.0  # downward tilt of the optical axis
    near: float = 0.3  # near clipping distance in metres

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 16 <= value <= 4096:
                raise ValueError(
                    f"CameraConfig.{name} must be an integer in [16, 4096] pixels, got {value!r}"
                )
        if not 10.0 <= self.horizontal_fov_deg <= 170.0:
            raise ValueError(
                f"CameraConfig.horizontal_fov_deg must lie in [10, 170], got {self.horizontal_fov_deg}"
            )
        if not 0.3 <= self.mount_height <= 5.0:
            raise ValueError(f"CameraConfig.mount_height must lie in [0.3, 5] m, got {self.mount_height}")
        if not -30.0 <= self.pitch_deg <= 30.0:
            raise ValueError(f"CameraConfig.pitch_deg must lie in [-30, 30], got {self.pitch_deg}")
        if not 0.01 <= self.near <= 5.0:
            raise ValueError(f"CameraConfig.near must lie in [0.01, 5] m, got {self.near}")
        if not -2.0 <= self.mount_x <= 5.0:
            raise ValueError(f"CameraConfig.mount_x must lie in [-2, 5] m, got {self.mount_x}")

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return 0.5 * self.width / math.tan(math.radians(self.horizontal_fov_deg) / 2)


class PinholeCamera:
    """Projection of ego-frame points, with near-plane clipping of polygons."""

    def __init__(self, config: CameraConfig) -> None:
        self.config = config
        self.focal = config.focal
        self.cx, self.cy = config.width / 2, config.height / 2
        pitch = math.radians(config.pitch_deg)
        self.cos, self.sin = math.cos(pitch), math.sin(pitch)
        self.position = np.array([config.mount_x, 0.0, config.mount_height])

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Distance along the optical axis of ``(..., 3)`` ego-frame points."""
        return (points[..., 0] - self.position[0]) * self.cos - (points[..., 2] - self.position[2]) * self.sin

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates ``(..., 2)`` and depth ``(...)`` of ``(..., 3)`` ego-frame points.

        Points at or behind the camera get meaningless coordinates; check ``depth > 0``.
        """
        dx = points[..., 0] - self.position[0]
        dz = points[..., 2] - self.position[2]
        depth = dx * self.cos - dz * self.sin
        safe = np.where(depth > 1e-9, depth, 1e-9)
        u = self.cx - self.focal * points[..., 1] / safe
        v = self.cy - self.focal * (dx * self.sin + dz * self.cos) / safe
        return np.stack([u, v], axis=-1), depth

    def horizon_row(self) -> float:
        """Image row ``v`` of the horizon (points infinitely far on the ground)."""
        return self.cy - self.focal * self.sin / self.cos

    def clip_project(self, polygon: np.ndarray) -> np.ndarray | None:
        """Project a ``(V, 3)`` planar polygon, clipped to ``depth >= near``; ``None`` when nothing is left."""
        depth = self.depth(polygon)
        near = self.config.near
        front = depth >= near
        if front.all():
            return self.project(polygon)[0]
        if not front.any():
            return None
        # Sutherland-Hodgman against the near plane: keep front vertices, add the crossing
        # point of every edge that changes side.
        nxt = np.roll(polygon, -1, axis=0)
        nxt_depth = np.roll(depth, -1)
        nxt_front = np.roll(front, -1)
        crosses = front != nxt_front
        t = (near - depth) / np.where(crosses, nxt_depth - depth, 1.0)
        crossing = polygon + t[:, None] * (nxt - polygon)
        candidates = np.stack([polygon, crossing], axis=1).reshape(-1, 3)
        keep = np.stack([front, crosses], axis=1).reshape(-1)
        clipped = candidates[keep]
        if len(clipped) < 3:
            return None
        return self.project(clipped)[0]
