"""The route's centreline: the ego's on-route lane followed through the route's lane graph.

A NAVSIM frame's ``roadblock_ids`` lists the roadblocks (lane groups) and roadblock
connectors of the route in driving order. The centreline starts at the on-route lane (or
lane connector) under the ego, or the nearest one heading the ego's way, goes back through
on-route predecessors and forward through on-route successors (choosing, at a fork, the
branch that stays on the route longest and moves forward along its order), and is clipped
to ``behind`` metres behind and ``ahead`` metres ahead of the ego along its arc length.
"""

from __future__ import annotations

import numpy as np

from .maps import _SEAM, NuPlanMap

START_SEARCH_RADIUS = 20.0  # metres around the ego searched for the starting lane
_LOOKAHEAD_STEPS = 8  # lane-graph steps a fork is judged over


def _project(polyline: np.ndarray, point: np.ndarray) -> tuple[float, float, float]:
    """``(distance, arc length, heading)`` of the point of ``polyline`` nearest ``point``."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    lengths = np.linalg.norm(ab, axis=1)
    t = np.clip(((point - a) * ab).sum(axis=1) / np.maximum(lengths**2, 1e-12), 0.0, 1.0)
    nearest = a + t[:, None] * ab
    distances = np.linalg.norm(nearest - point, axis=1)
    k = int(np.argmin(distances))
    arc = float(lengths[:k].sum() + t[k] * lengths[k])
    return float(distances[k]), arc, float(np.arctan2(ab[k, 1], ab[k, 0]))


def _angle_between(a: float, b: float) -> float:
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def _contains(polygon: np.ndarray, point: np.ndarray) -> bool:
    import shapely

    return len(polygon) >= 3 and bool(shapely.intersects_xy(shapely.Polygon(polygon), point[0], point[1]))


def _reach(
    map_: NuPlanMap, index: int, on_route: dict[str, int], steps: int, forward: bool
) -> tuple[int, int]:
    """``(on-route steps, furthest route position)`` reachable from ``index`` within ``steps``."""
    if steps == 0:
        return 0, on_route[map_.elements[index].roadblock]
    element = map_.elements[index]
    nexts = element.successors if forward else element.predecessors
    best = (0, on_route[element.roadblock])
    for n in nexts:
        if map_.elements[n].roadblock in on_route:
            depth, position = _reach(map_, n, on_route, steps - 1, forward)
            best = max(best, (depth + 1, position if forward else -position))
    return best


def route_centerline(
    map_: NuPlanMap, pose: np.ndarray, roadblock_ids, behind: float = 50.0, ahead: float = 150.0
) -> np.ndarray:
    """``(P, 2)`` global route centreline in driving order (``P = 0`` when no lane is on the route).

    Args:
        map_: the location's map.
        pose: ``(x, y, heading)`` global ego pose.
        roadblock_ids: the frame's route (``roadblock_ids``).
        behind, ahead: metres of centreline kept behind and ahead of the ego.
    """
    on_route = {str(r): i for i, r in enumerate(roadblock_ids or ())}
    point = np.asarray(pose[:2], dtype=np.float64)
    candidates = []
    for index in map_.near_elements(point[0], point[1], START_SEARCH_RADIUS):
        element = map_.elements[index]
        if element.roadblock not in on_route or len(element.centerline) < 2:
            continue
        distance, _, heading = _project(element.centerline, point)
        turn = _angle_between(heading, pose[2])
        if turn >= np.pi / 2:
            continue  # on-route roadblocks never run against the route; this lane is the other way
        inside = _contains(element.polygon, point)
        candidates.append((not inside, distance + 2.0 * turn, index))
    if not candidates:
        return np.zeros((0, 2))
    start = min(candidates)[2]

    def walk(forward: bool, limit: float) -> list[int]:
        chain, seen, length = [], {start}, 0.0
        current = start
        while length < limit:
            element = map_.elements[current]
            nexts = [
                n
                for n in (element.successors if forward else element.predecessors)
                if map_.elements[n].roadblock in on_route and n not in seen
            ]
            if not nexts:
                break
            current = max(nexts, key=lambda n: (*_reach(map_, n, on_route, _LOOKAHEAD_STEPS, forward), -n))
            seen.add(current)
            chain.append(current)
            line = map_.elements[current].centerline
            length += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        return chain

    order = walk(False, behind)[::-1] + [start] + walk(True, ahead + _route_remaining(map_, start, point))
    pieces = [map_.elements[i].centerline for i in order]
    line = pieces[0]
    for piece in pieces[1:]:
        line = np.concatenate([line, piece[1:] if np.linalg.norm(piece[0] - line[-1]) < _SEAM else piece])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9])
    line = line[keep]
    if len(line) < 2:
        return np.zeros((0, 2))
    _, arc, _ = _project(line, point)
    return _clip(line, arc - behind, arc + ahead)


def _route_remaining(map_: NuPlanMap, index: int, point: np.ndarray) -> float:
    """Metres of the start element's centreline behind the ego (walked lengths count from its end)."""
    line = map_.elements[index].centerline
    _, arc, _ = _project(line, point)
    return arc - float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def _clip(line: np.ndarray, start: float, end: float) -> np.ndarray:
    """The part of ``line`` between arc lengths ``start`` and ``end`` (interpolated ends)."""
    arcs = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    start, end = max(start, 0.0), min(end, float(arcs[-1]))
    inner = line[(arcs > start) & (arcs < end)]
    ends = [np.array([np.interp(s, arcs, line[:, 0]), np.interp(s, arcs, line[:, 1])]) for s in (start, end)]
    return np.concatenate([ends[0][None], inner, ends[1][None]])
