"""Plane geometry of the synthetic world: paths with headings, rigid transforms, boxes, rasters.

Everything here is plain numpy on small arrays (a scene has a few dozen shapes), written to
keep the per-scene cost in the tens of microseconds per call.
"""

from __future__ import annotations

import math

import numpy as np

from read_vla.field.grid import FieldGrid
from read_vla.geometry import (  # noqa: F401 (re-exported for the world's modules)
    box_corners,
    boxes_overlap,
    points_in_any,
    poses_to_frame,
    to_frame,
    wrap_angle,
)

# Arcs are sampled at this angular step: the chord of a 25 m radius arc then deviates from
# the arc by under 4 mm, far below any tolerance a scorer or raster cares about.
ARC_STEP = math.radians(2.0)


class Path:
    """A piecewise-linear curve with a tangent heading at every vertex, parametrised by arc length.

    Args:
        points: ``(N, 2)`` vertices, ``N >= 2``.
        headings: ``(N,)`` tangent headings in radians; unwrapped here so they interpolate.
        unwrap: pass False for headings already free of 2 pi jumps (paths derived from paths).
    """

    __slots__ = ("points", "headings", "s")

    def __init__(self, points: np.ndarray, headings: np.ndarray, unwrap: bool = True) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        headings = np.asarray(headings, dtype=np.float64)
        self.headings = np.unwrap(headings) if unwrap else headings
        diff = self.points[1:] - self.points[:-1]
        self.s = np.concatenate([[0.0], np.cumsum(np.sqrt(diff[:, 0] ** 2 + diff[:, 1] ** 2))])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @classmethod
    def build(cls, start: tuple[float, float, float], pieces: list[tuple[float, float]]) -> Path:
        """A path of straight and circular pieces from ``start = (x, y, heading)``.

        Args:
            pieces: ``(length, curvature)`` each; curvature 0 is a straight line, positive
                turns left (counter-clockwise), ``1 / curvature`` is the radius.
        """
        x, y, h = start
        points, headings = [(x, y)], [h]
        for length, curvature in pieces:
            if length <= 0:
                continue
            if curvature == 0.0:
                x, y = x + length * math.cos(h), y + length * math.sin(h)
                points.append((x, y))
                headings.append(h)
                continue
            angle = length * curvature
            steps = max(1, math.ceil(abs(angle) / ARC_STEP))
            radius = 1.0 / curvature
            cx, cy = x - radius * math.sin(h), y + radius * math.cos(h)
            dh = angle * np.arange(1, steps + 1) / steps
            hs = h + dh
            points.extend(zip(cx + radius * np.sin(hs), cy - radius * np.cos(hs)))
            headings.extend(hs)
            x, y, h = points[-1][0], points[-1][1], float(hs[-1])
        return cls(np.array(points), np.array(headings), unwrap=False)

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(M, 2)`` and headings ``(M,)`` at arc lengths ``s`` ``(M,)``.

        Beyond either end the path continues straight along its end heading.
        """
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        h = np.interp(s, self.s, self.headings)
        before, after = s < 0.0, s > self.s[-1]
        if before.any():
            d = s[before]
            x[before] = self.points[0, 0] + d * math.cos(self.headings[0])
            y[before] = self.points[0, 1] + d * math.sin(self.headings[0])
        if after.any():
            d = s[after] - self.s[-1]
            x[after] = self.points[-1, 0] + d * math.cos(self.headings[-1])
            y[after] = self.points[-1, 1] + d * math.sin(self.headings[-1])
        return np.stack([x, y], axis=1), h

    def offset(self, distance: float) -> Path:
        """The parallel path ``distance`` metres to the left (negative: to the right)."""
        normal = np.stack([-np.sin(self.headings), np.cos(self.headings)], axis=1)
        return Path(self.points + distance * normal, self.headings, unwrap=False)

    def reversed(self) -> Path:
        """The same curve travelled the other way."""
        return Path(self.points[::-1], self.headings[::-1] + math.pi, unwrap=False)

    def section(self, start: float, end: float) -> Path:
        """The part between arc lengths ``start < end`` (clamped to the path)."""
        start, end = max(0.0, start), min(self.length, end)
        inner = (self.s > start) & (self.s < end)
        ends, end_headings = self.at(np.array([start, end]))
        points = np.concatenate([ends[:1], self.points[inner], ends[1:]])
        headings = np.concatenate([end_headings[:1], self.headings[inner], end_headings[1:]])
        return Path(points, headings, unwrap=False)

    def curvature(self, s: np.ndarray) -> np.ndarray:
        """Signed curvature ``dheading / ds`` at ``s``, piecewise constant between vertices."""
        dh = np.diff(self.headings)
        ds = np.maximum(np.diff(self.s), 1e-9)
        index = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(dh) - 1)
        return dh[index] / ds[index]

    def project(self, point: np.ndarray) -> float:
        """Arc length of the path point nearest to ``point`` ``(2,)``."""
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        t = np.clip(
            np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1
        )
        nearest = a + t[:, None] * ab
        index = int(np.argmin(np.sum((nearest - point) ** 2, axis=1)))
        return float(self.s[index] + t[index] * (self.s[index + 1] - self.s[index]))


def concat_paths(paths: list[Path]) -> Path:
    """Join paths that meet end to start into one (duplicate joint vertices are dropped)."""
    points, headings = [paths[0].points], [paths[0].headings]
    for path in paths[1:]:
        skip = 1 if np.allclose(path.points[0], points[-1][-1], atol=1e-6) else 0
        points.append(path.points[skip:])
        # Keep headings continuous across the joint for interpolation.
        shift = np.round((headings[-1][-1] - path.headings[0]) / (2 * math.pi)) * 2 * math.pi
        headings.append(path.headings[skip:] + shift)
    return Path(np.concatenate(points), np.concatenate(headings), unwrap=False)


def strip_polygon(path: Path, left: float, right: float) -> np.ndarray:
    """``(2N, 2)`` polygon between the offsets ``right < left`` of ``path`` (counter-clockwise)."""
    normal = np.stack([-np.sin(path.headings), np.cos(path.headings)], axis=1)
    right_edge = path.points + right * normal
    left_edge = path.points + left * normal
    return np.concatenate([right_edge, left_edge[::-1]])


# ---------------------------------------------------------------------------- rasters
# Boxes, frames, point-in-polygon tests and angle wrapping live in read_vla.geometry (imported above).
def rasterize_polygons_fast(polygons: list[np.ndarray], grid: FieldGrid) -> np.ndarray:
    """``(H, W)`` bool union of filled polygons by the cell-centre rule of ``rasterize_polygons``.

    An even-odd scanline fill: for each grid row (a line of constant x through the cell
    centres) the crossings with every polygon edge are counted to the left of each cell
    centre. Identical to ``read_vla.field.targets.rasterize_polygons`` except for centres
    lying exactly on an edge, which that function counts as inside.
    """
    H, W = grid.height, grid.width
    xs = grid.x_min + (np.arange(H) + 0.5) * grid.resolution  # (H,)
    ys = grid.y_min + (np.arange(W) + 0.5) * grid.resolution  # (W,)
    mask = np.zeros((H, W), dtype=bool)
    for polygon in polygons:
        a = np.asarray(polygon, dtype=np.float64)
        b = np.roll(a, -1, axis=0)
        lo, hi = np.minimum(a[:, 0], b[:, 0]), np.maximum(a[:, 0], b[:, 0])
        if hi.max() < xs[0] or lo.min() > xs[-1] or max(a[:, 1].max(), b[:, 1].max()) < ys[0]:
            continue
        # Edge e crosses row line x_i when exactly one endpoint lies at x > x_i (half-open rule).
        straddle = (a[None, :, 0] > xs[:, None]) != (b[None, :, 0] > xs[:, None])  # (H, E)
        rows, edges = np.nonzero(straddle)
        if rows.size == 0:
            continue
        ax, ay, bx, by = a[edges, 0], a[edges, 1], b[edges, 0], b[edges, 1]
        y_cross = ay + (xs[rows] - ax) * (by - ay) / (bx - ax)
        # Crossings strictly left (smaller y) of each column centre flip its parity.
        column = np.searchsorted(ys, y_cross, side="right")  # first centre with y > y_cross
        counts = np.zeros((H, W + 1), dtype=np.int32)
        np.add.at(counts, (rows, column), 1)
        mask |= (np.cumsum(counts, axis=1)[:, :W] % 2) == 1
    return mask
