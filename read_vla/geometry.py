"""Plane geometry shared by the scorers and the data side: angles, boxes, polygons, rasters.

A leaf module (numpy and shapely 2 only, nothing of the project) so that ``eval``, ``data``
and the PDM scorer use one definition of each geometric test.

Conventions: a box is ``(x, y, heading, length, width)`` with the length along the heading;
its corners come counter-clockwise from the front-left (front-left, rear-left, rear-right,
front-right), NAVSIM's ``BBCoordsIndex`` order. Angles are radians wrapped to (-pi, pi].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import shapely

# Rounding slack for "touching counts" in the separating-axis test.
OVERLAP_EPS = 1e-9


def wrap_angle(angle):
    """Wrap radians to (-pi, pi]: numpy arrays and floats, or torch tensors (differentiable:
    the identity almost everywhere; a tensor keeps its dtype and device)."""
    if hasattr(angle, "remainder"):  # a torch tensor, without importing torch here
        return math.pi - (math.pi - angle).remainder(2.0 * math.pi)
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=np.float64), 2.0 * np.pi)


# ---------------------------------------------------------------------------- frames
def to_frame(points: np.ndarray, pose) -> np.ndarray:
    """``(..., 2)`` points in the frame of ``pose = (x, y, heading)`` (given in the points' frame)."""
    points = np.asarray(points, dtype=np.float64)
    x, y, h = (float(v) for v in pose[:3])
    c, s = math.cos(h), math.sin(h)
    dx, dy = points[..., 0] - x, points[..., 1] - y
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def from_frame(points: np.ndarray, pose) -> np.ndarray:
    """The inverse of ``to_frame``: ``(..., 2)`` points of ``pose``'s frame in the outer frame."""
    points = np.asarray(points, dtype=np.float64)
    x, y, h = (float(v) for v in pose[:3])
    c, s = math.cos(h), math.sin(h)
    px, py = points[..., 0], points[..., 1]
    return np.stack([x + c * px - s * py, y + s * px + c * py], axis=-1)


def poses_to_frame(poses: np.ndarray, pose) -> np.ndarray:
    """``(..., 3)`` poses ``(x, y, heading)`` in the frame of ``pose``, headings wrapped."""
    poses = np.asarray(poses, dtype=np.float64)
    xy = to_frame(poses[..., :2], pose)
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] - float(pose[2]))], axis=-1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """``(..., 4, 2)`` corners of ``(..., 5)`` boxes: front-left, rear-left, rear-right, front-right."""
    boxes = np.asarray(boxes, dtype=np.float64)
    x, y, h, length, width = (boxes[..., i] for i in range(5))
    c, s = np.cos(h), np.sin(h)
    along = np.array([0.5, -0.5, -0.5, 0.5])
    across = np.array([0.5, 0.5, -0.5, -0.5])
    dl = length[..., None] * along
    dw = width[..., None] * across
    cx = x[..., None] + dl * c[..., None] - dw * s[..., None]
    cy = y[..., None] + dl * s[..., None] + dw * c[..., None]
    return np.stack([cx, cy], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Whether rotated boxes overlap (touching counts), by the separating-axis theorem.

    Args:
        a: ``(..., 5)`` boxes.
        b: ``(..., 5)`` boxes, broadcastable against ``a``.
        margin: inflate every box by this many metres on each side first.

    Returns:
        ``(...)`` bool; a box with a NaN coordinate (padding) overlaps nothing.
    """
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    shape = a.shape[:-1]
    a, b = a.reshape(-1, 5), b.reshape(-1, 5)
    finite = np.isfinite(a).all(axis=-1) & np.isfinite(b).all(axis=-1)
    # Boxes whose circumscribed circles are apart cannot overlap: test only the rest.
    with np.errstate(invalid="ignore"):
        reach = 0.5 * np.hypot(a[:, 3], a[:, 4]) + 0.5 * np.hypot(b[:, 3], b[:, 4]) + 2 * margin
        near = finite & (np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) <= reach + OVERLAP_EPS)
    out = np.zeros(len(a), dtype=bool)
    if near.any():
        out[near] = _separating_axes_overlap(a[near], b[near], margin)
    return out.reshape(shape)


def _separating_axes_overlap(a: np.ndarray, b: np.ndarray, margin: float) -> np.ndarray:
    a, b = a.copy(), b.copy()
    a[:, 3:5] += 2 * margin
    b[:, 3:5] += 2 * margin
    ca, cb = box_corners(a), box_corners(b)  # (M, 4, 2)
    separated = np.zeros(len(a), dtype=bool)
    # Two rectangles are disjoint iff their projections separate on one of the four edge normals.
    for heading in (a[:, 2], a[:, 2] + np.pi / 2, b[:, 2], b[:, 2] + np.pi / 2):
        axis = np.stack([np.cos(heading), np.sin(heading)], axis=-1)[:, None, :]  # (M, 1, 2)
        pa = np.sum(ca * axis, axis=-1)
        pb = np.sum(cb * axis, axis=-1)
        separated |= (pa.max(-1) < pb.min(-1) - OVERLAP_EPS) | (pb.max(-1) < pa.min(-1) - OVERLAP_EPS)
    return ~separated


def points_in_boxes(points, boxes, eps: float = 1e-5):
    """Whether each point lies inside each rotated box (boundary included).

    The one box test of the project: numpy arrays (computed in float64) or torch tensors (in
    their own dtype and on their own device, e.g. ``read_vla.field.targets.rasterize_boxes``).

    Args:
        points: ``(P, 2)`` of ``(x, y)``.
        boxes: ``(N, 5)`` of ``(x, y, heading, length, width)``; length runs along the heading.
        eps: slack in metres that keeps points exactly on an edge inside despite rounding.

    Returns:
        ``(N, P)`` bool, of the inputs' kind.
    """
    if not hasattr(points, "remainder"):  # numpy (a torch tensor stays one, without importing torch here)
        points = np.asarray(points, dtype=np.float64)
        boxes = np.asarray(boxes, dtype=np.float64)
    return coordinates_in_boxes(points[None, :, 0], points[None, :, 1], boxes, eps)


def coordinates_in_boxes(x, y, boxes, eps: float = 1e-5):
    """``(N, P)`` bool: point ``(x[n, p], y[n, p])`` inside box ``n`` of ``boxes (N, 5)``.

    ``x`` and ``y`` are ``(N or 1, P)``, numpy or torch alike (``points_in_boxes`` for a shared
    ``(P, 2)`` set); each box may test its own points.
    """
    dx = x - boxes[:, None, 0]  # (N, P)
    dy = y - boxes[:, None, 1]
    heading = boxes[:, None, 2]
    cos, sin = (
        (heading.cos(), heading.sin())
        if hasattr(heading, "remainder")
        else (np.cos(heading), np.sin(heading))
    )
    along = dx * cos + dy * sin
    across = -dx * sin + dy * cos
    return (abs(along) <= boxes[:, None, 3] * 0.5 + eps) & (abs(across) <= boxes[:, None, 4] * 0.5 + eps)


def points_in_polygon(points: np.ndarray, polygon: np.ndarray, boundary: bool = True) -> np.ndarray:
    """Even-odd test of ``(P, 2)`` points against one ``(V, 2)`` polygon (open or closed ring).

    Args:
        boundary: whether points on an edge (within 1e-6 m) count as inside.

    Returns:
        ``(P,)`` bool.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a = np.asarray(polygon, dtype=np.float64)
    b = np.roll(a, -1, axis=0)
    px, py = points[:, None, 0], points[:, None, 1]
    ax, ay, bx, by = a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1]
    straddle = (ay > py) != (by > py)
    denom = np.where(by == ay, 1.0, by - ay)
    x_cross = ax + (py - ay) * (bx - ax) / denom
    inside = (np.sum(straddle & (px < x_cross), axis=1) % 2) == 1
    if not boundary:
        return inside
    ex, ey = bx - ax, by - ay
    seg_len2 = np.maximum(ex * ex + ey * ey, 1e-18)
    t = np.clip(((px - ax) * ex + (py - ay) * ey) / seg_len2, 0.0, 1.0)
    dist2 = (ax + t * ex - px) ** 2 + (ay + t * ey - py) ** 2
    return inside | (dist2 <= 1e-12).any(axis=1)


def points_in_any(points: np.ndarray, polygons: Sequence[np.ndarray], boundary: bool = True) -> np.ndarray:
    """``(P,)`` bool: whether each point lies inside at least one of ``polygons``."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    inside = np.zeros(len(points), dtype=bool)
    for polygon in polygons:
        polygon = np.asarray(polygon, dtype=np.float64)
        lo, hi = polygon.min(axis=0), polygon.max(axis=0)
        near = np.all((points >= lo - 1e-9) & (points <= hi + 1e-9), axis=1) & ~inside
        if near.any():
            inside[near] = points_in_polygon(points[near], polygon, boundary)
    return inside


def cell_centres_in_polygons(polygons: Sequence[np.ndarray], centres: np.ndarray) -> np.ndarray:
    """The rasterisation rule: a cell counts when its centre lies in a polygon, boundary included.

    Args:
        polygons: ``(V, 2)`` vertex arrays.
        centres: ``(..., 2)`` cell centres.

    Returns:
        ``(...)`` bool, the union over ``polygons``.
    """
    centres = np.asarray(centres, dtype=np.float64)
    return points_in_any(centres.reshape(-1, 2), polygons, boundary=True).reshape(centres.shape[:-1])


# ---------------------------------------------------------------------------- shapely
def polygons_from_corners(corners: np.ndarray) -> np.ndarray:
    """Shapely polygons (object array ``(...)``) from ``(..., 4, 2)`` box corners."""
    corners = np.asarray(corners, dtype=np.float64)
    return shapely.polygons(np.concatenate([corners, corners[..., :1, :]], axis=-2))


def as_polygon(vertices: np.ndarray) -> shapely.Polygon:
    """A valid shapely polygon from ``(V, 2)`` vertices (self-touching rings are repaired)."""
    polygon = shapely.Polygon(np.asarray(vertices, dtype=np.float64))
    if not polygon.is_valid:
        polygon = shapely.make_valid(polygon)
        if not isinstance(polygon, (shapely.Polygon, shapely.MultiPolygon)):
            polygons = [g for g in getattr(polygon, "geoms", []) if isinstance(g, shapely.Polygon)]
            polygon = shapely.MultiPolygon(polygons) if polygons else shapely.Polygon()
    return polygon


def contains_points(polygon, points: np.ndarray) -> np.ndarray:
    """``(...)`` bool: ``points`` ``(..., 2)`` strictly inside ``polygon`` (shapely's ``contains``)."""
    points = np.asarray(points, dtype=np.float64)
    return shapely.contains_xy(polygon, points[..., 0], points[..., 1])
