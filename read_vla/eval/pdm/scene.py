"""What the PDM score needs from one scene row: the map as shapely geometry and agents at 0.1 s.

A row of our schema (``read_vla.data.schema``; ego frame, agents at 0.5 s slices) becomes
- a ``PDMMap``: drivable polygons (NAVSIM counts roadblocks, intersections and car parks),
  lane polygons with their on-route flag, intersections and the route centreline as a
  ``CenterlinePath`` (navsim .../pdm_planner/utils/pdm_path.py);
- ``Observation``s: agents' boxes and red-light stop zones at 0.1 s, either replayed from the
  log the way NAVSIM's metric cache does (navsim/planning/metric_caching/
  metric_cache_processor.py: agents interpolated between the logged slices,
  ``_interpolate_gt_observation`` with metric_caching_utils.py ``StateInterpolator``; each
  slice's light states held for the 0.1 s steps up to the next slice,
  ``_interpolate_traffic_light_status``), or as PDM-Closed sees them: agents forecast at
  constant velocity from t = 0 and the lights of t = 0 for the whole horizon
  (.../observation/pdm_observation.py ``update``, pdm_object_manager.py; the metric cache
  gives PDM-Closed only ``get_traffic_light_status_at_iteration(0)``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import shapely

from read_vla.data.schema import NUM_AGENT_SLICES, red_light_states
from read_vla.geometry import as_polygon, box_corners, boxes_overlap, wrap_angle

from . import config
from .simulation import interpolate_poses


# ---------------------------------------------------------------------------- centreline
class CenterlinePath:
    """A polyline with headings, interpolated by arc length (NAVSIM's ``PDMPath``).

    Args:
        points: ``(P, 2)`` vertices in driving order, ``P >= 2``.
        headings: ``(P,)``; by default the direction to the next vertex (the last repeats).
    """

    def __init__(self, points: np.ndarray, headings: np.ndarray | None = None) -> None:
        points = np.asarray(points, dtype=np.float64)
        keep = np.concatenate([[True], np.hypot(*np.diff(points, axis=0).T) > 1e-6])
        points = points[keep]
        if len(points) < 2:
            raise ValueError("a centreline needs at least 2 distinct vertices")
        if headings is None:
            d = np.diff(points, axis=0)
            headings = np.arctan2(d[:, 1], d[:, 0])
            headings = np.concatenate([headings, headings[-1:]])
        else:
            headings = np.asarray(headings, dtype=np.float64)[keep]
        self.points = points
        self.headings = np.unwrap(headings)
        self.progress = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
        self.linestring = shapely.LineString(points)
        shapely.prepare(self.linestring)

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Arc length of the nearest centreline point to each of ``(..., 2)`` points."""
        points = np.asarray(points, dtype=np.float64)
        return shapely.line_locate_point(self.linestring, shapely.points(points))

    def interpolate(self, distances: np.ndarray) -> np.ndarray:
        """``(..., 3)`` poses at arc lengths ``distances`` (clipped to [1e-5, length], as NAVSIM)."""
        d = np.clip(np.asarray(distances, dtype=np.float64), 1e-5, self.length)
        out = np.stack(
            [
                np.interp(d, self.progress, self.points[:, 0]),
                np.interp(d, self.progress, self.points[:, 1]),
                np.interp(d, self.progress, self.headings),
            ],
            axis=-1,
        )
        out[..., 2] = wrap_angle(out[..., 2])
        return out

    def offset(self, distance: float) -> CenterlinePath:
        """The parallel path ``distance`` metres to the left (nuplan ``parallel_discrete_path``)."""
        normal = np.stack([-np.sin(self.headings), np.cos(self.headings)], axis=1)
        return CenterlinePath(self.points + distance * normal, self.headings)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of ``(..., 2)`` points to the polyline."""
        return shapely.distance(self.linestring, shapely.points(np.asarray(points, dtype=np.float64)))


# ---------------------------------------------------------------------------- map
@dataclass
class PDMMap:
    """Map layers of one scene (ego frame) as shapely geometry."""

    drivable: list  # polygons that count as drivable (roads, intersections, car parks)
    lanes: list  # lane and lane-connector polygons
    on_route: np.ndarray  # (L,) bool
    intersections: list
    centerline: CenterlinePath
    speed_limits: np.ndarray  # (L,) m/s, 0 = unknown
    lane_centerlines: list = field(default_factory=list)  # (P, 2) arrays

    @staticmethod
    def _contains(polygons: list, points: np.ndarray) -> np.ndarray:
        """``(G, ...)`` bool: strict containment of ``(..., 2)`` points in each polygon (shapely)."""
        points = np.asarray(points, dtype=np.float64)
        out = np.zeros((len(polygons),) + points.shape[:-1], dtype=bool)
        for index, polygon in enumerate(polygons):
            out[index] = shapely.contains_xy(polygon, points[..., 0], points[..., 1])
        return out

    def in_drivable(self, points: np.ndarray) -> np.ndarray:
        return self._contains(self.drivable, points).any(axis=0)

    def in_lanes(self, points: np.ndarray) -> np.ndarray:
        return self._contains(self.lanes, points)

    def in_intersection(self, points: np.ndarray) -> np.ndarray:
        return self._contains(self.intersections, points).any(axis=0)


def _polygons(rings) -> list:
    out = []
    for ring in rings:
        polygon = as_polygon(np.asarray(ring, dtype=np.float64))
        shapely.prepare(polygon)
        out.append(polygon)
    return out


def fallback_centerline(trajectory: np.ndarray, extend: float = 100.0) -> np.ndarray:
    """A route for scenes without one: the origin, the expert's poses, then straight on."""
    trajectory = np.asarray(trajectory, dtype=np.float64)
    last = trajectory[-1]
    ahead = last[:2] + extend * np.array([np.cos(last[2]), np.sin(last[2])])
    return np.concatenate([[[0.0, 0.0]], trajectory[:, :2], ahead[None]])


def build_map(row: Mapping) -> PDMMap | None:
    """The scene's ``PDMMap``, or ``None`` when the row has no drivable-area polygons."""
    drivable = [p for p in row.get("drivable_area", []) if len(p) >= 3]
    if not drivable:
        return None
    lanes = list(row.get("lanes", []))
    route = np.asarray(row.get("route", np.zeros((0, 2))), dtype=np.float64).reshape(-1, 2)
    if len(route) < 2:
        route = fallback_centerline(row["trajectory"])
    return PDMMap(
        drivable=_polygons(drivable),
        lanes=_polygons([lane["polygon"] for lane in lanes]),
        on_route=np.array([bool(lane["on_route"]) for lane in lanes], dtype=bool),
        intersections=_polygons(row.get("intersections", [])),
        centerline=CenterlinePath(route),
        speed_limits=np.array([float(lane["speed_limit"]) for lane in lanes]),
        lane_centerlines=[np.asarray(lane["centerline"], dtype=np.float64) for lane in lanes],
    )


# ---------------------------------------------------------------------------- red lights
@dataclass
class RedLights:
    """Red-light stop zones at 0.1 s steps (NAVSIM keeps them in its observation's occupancy maps)."""

    zones: list  # (Z,) shapely polygons: the lane connectors of the route's red lights
    red: np.ndarray  # (Z, T) bool: the zone is a stop zone at step t
    ignored: np.ndarray  # (Z,) bool: the ego lies within it at t = 0 (PDM-Closed does not stop for it)

    @staticmethod
    def none(num_steps: int) -> RedLights:
        return RedLights([], np.zeros((0, num_steps + 1), dtype=bool), np.zeros(0, dtype=bool))


def slice_of_step(num_steps: int) -> np.ndarray:
    """``(num_steps + 1,)`` the logged slice whose light states hold at each 0.1 s step.

    metric_cache_processor.py ``_interpolate_traffic_light_status``: each frame's states
    repeat for the steps up to the next frame (steps 0-4 slice 0, .., step 40 slice 8);
    steps past 4 s keep the last slice.
    """
    per_slice = int(round(config.PLAN_DT / config.INTERVAL))
    return np.minimum(np.arange(num_steps + 1) // per_slice, NUM_AGENT_SLICES - 1)


def logged_red_lights(row: Mapping, num_steps: int = config.NUM_STEPS) -> RedLights:
    """The row's red lights at every 0.1 s step as the log has them (``red_light_states``)."""
    zones = _polygons(row.get("red_lights", []))
    if not zones:
        return RedLights.none(num_steps)
    states = red_light_states(row)  # (Z, 9)
    return RedLights(zones, states[:, slice_of_step(num_steps)], np.zeros(len(zones), dtype=bool))


def current_red_lights(row: Mapping, num_steps: int = config.NUM_STEPS) -> RedLights:
    """The lights red at t = 0, red for the whole horizon: PDM-Closed's view (pdm_observation.py
    ``update``); a zone the ego already lies within is a collided token it never stops for."""
    zones = [z for z, red in zip(_polygons(row.get("red_lights", [])), red_light_states(row)[:, 0]) if red]
    if not zones:
        return RedLights.none(num_steps)
    footprint = as_polygon(box_corners(ego_box(np.zeros(3))))
    ignored = np.array([bool(shapely.within(footprint, zone)) for zone in zones])
    return RedLights(zones, np.ones((len(zones), num_steps + 1), dtype=bool), ignored)


# ---------------------------------------------------------------------------- agents
@dataclass
class Observation:
    """Agents and red lights at 0.1 s steps: what the scorer checks the ego against."""

    boxes: np.ndarray  # (A, T, 5) (x, y, heading, length, width); NaN where absent
    present: np.ndarray  # (A, T) bool
    dynamic: np.ndarray  # (A,) bool: vehicle, pedestrian or bicycle (nuplan AGENT_TYPES)
    stopped: np.ndarray  # (A,) bool: static object or speed <= 5e-3 m/s when first seen
    velocity: np.ndarray  # (A, 2) velocity when first seen (ego frame)
    ignored: np.ndarray  # (A,) bool: tracks already collided with at t = 0 (never checked)
    red_lights: RedLights | None = None  # None: no red lights

    @property
    def num_steps(self) -> int:
        return self.boxes.shape[1]

    def subset(self, keep: np.ndarray) -> Observation:
        return Observation(
            self.boxes[keep],
            self.present[keep],
            self.dynamic[keep],
            self.stopped[keep],
            self.velocity[keep],
            self.ignored[keep],
            self.red_lights,
        )

    @property
    def lights(self) -> RedLights:
        return self.red_lights if self.red_lights is not None else RedLights.none(self.num_steps - 1)


def _agent_arrays(row: Mapping) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    agents = row["agents"]
    boxes = np.asarray(agents["boxes"], dtype=np.float64).reshape(-1, 9, 5)
    valid = np.asarray(agents["valid"], dtype=bool).reshape(-1, 9)
    kinds = [str(k) for k in agents["type"]]
    velocity = np.asarray(agents["velocity"], dtype=np.float64).reshape(-1, 2)
    return boxes, valid, kinds, velocity


def ego_box(state: np.ndarray, vehicle: config.Vehicle = config.PACIFICA) -> np.ndarray:
    """``(..., 5)`` ego footprint of ``(..., >= 3)`` rear-axle states."""
    state = np.asarray(state, dtype=np.float64)
    h = state[..., 2]
    cx = state[..., 0] + vehicle.rear_axle_to_center * np.cos(h)
    cy = state[..., 1] + vehicle.rear_axle_to_center * np.sin(h)
    return np.stack([cx, cy, h, np.full_like(h, vehicle.length), np.full_like(h, vehicle.width)], axis=-1)


def logged_observation(
    row: Mapping, num_steps: int = config.NUM_STEPS, remove_colliding: bool = True
) -> Observation:
    """Logged agents interpolated to ``num_steps + 1`` states at 0.1 s (NAVSIM's metric cache).

    A track exists between its first and last observed slice (gaps are interpolated); a
    track seen once stays where it was seen for the whole horizon. Beyond 4 s (needed only
    for v1's TTC) a track present at 4 s moves on at its last slice-to-slice velocity.
    With ``remove_colliding`` (NAVSIM v2's ``LogReplayTrafficAgents``) tracks whose box
    overlaps the ego's at t = 0 are dropped.
    """
    boxes, valid, kinds, velocity0 = _agent_arrays(row)
    A = len(boxes)
    T = num_steps + 1
    times = config.INTERVAL * np.arange(T)
    slice_times = config.PLAN_DT * np.arange(9)
    out = np.full((A, T, 5), np.nan)
    present = np.zeros((A, T), dtype=bool)
    velocity = np.zeros((A, 2))
    for a in range(A):
        seen = np.flatnonzero(valid[a])
        if len(seen) == 0:
            continue
        if len(seen) == 1:
            out[a] = boxes[a, seen[0]]
            present[a] = True
        else:
            ts = slice_times[seen]
            poses = interpolate_poses(boxes[a, seen, :3][None], ts, np.clip(times, ts[0], ts[-1]))[0]
            out[a, :, :3] = poses
            out[a, :, 3:] = boxes[a, seen[0], 3:]
            present[a] = (times >= ts[0] - 1e-9) & (times <= ts[-1] + 1e-9)
            last_v = (boxes[a, seen[-1], :2] - boxes[a, seen[-2], :2]) / (ts[-1] - ts[-2])
            beyond = times > slice_times[-1] + 1e-9
            if seen[-1] == 8 and beyond.any():
                out[a, beyond, :2] = boxes[a, 8, :2] + (times[beyond] - slice_times[-1])[:, None] * last_v
                present[a, beyond] = True
        if seen[0] == 0:
            velocity[a] = velocity0[a]
        elif len(seen) > 1:
            velocity[a] = (boxes[a, seen[1], :2] - boxes[a, seen[0], :2]) / (
                slice_times[seen[1]] - slice_times[seen[0]]
            )
    out[~present] = np.nan
    dynamic = np.array([k in config.VEHICLE_TYPES for k in kinds], dtype=bool)
    stopped = ~dynamic | (np.hypot(velocity[:, 0], velocity[:, 1]) <= config.SCORER.track_stopped_speed)
    lights = logged_red_lights(row, num_steps)
    observation = Observation(out, present, dynamic, stopped, velocity, np.zeros(A, dtype=bool), lights)
    if remove_colliding and A:
        ego0 = ego_box(np.zeros(3))
        colliding = present[:, 0] & boxes_overlap(np.nan_to_num(out[:, 0]), ego0[None])
        observation = observation.subset(~colliding)
    return observation


def forecast_observation(
    row: Mapping, num_steps: int = config.NUM_STEPS + 10, map_radius: float = config.IDM.map_radius
) -> Observation:
    """Agents seen at t = 0, moved at constant velocity: what PDM-Closed plans against.

    pdm_object_manager.py: a dynamic track moves along its heading (or against it when its
    velocity points backwards) at its speed; static objects stay. Tracks farther than
    ``map_radius`` from the ego centre are left out; tracks overlapping the ego at t = 0 are
    kept but ignored (``collided_track_ids``).
    """
    boxes, valid, kinds, velocity = _agent_arrays(row)
    at0 = valid[:, 0]
    centre = ego_box(np.zeros(3))[:2]
    near = at0 & (np.hypot(boxes[:, 0, 0] - centre[0], boxes[:, 0, 1] - centre[1]) <= map_radius)
    boxes, velocity = boxes[near, 0], velocity[near]
    kinds = [k for k, n in zip(kinds, near) if n]
    A = len(boxes)
    dynamic = np.array([k in config.VEHICLE_TYPES for k in kinds], dtype=bool)
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    forward = np.abs(wrap_angle(boxes[:, 2] - np.arctan2(velocity[:, 1], velocity[:, 0]))) < np.pi / 2
    direction = np.where(forward, boxes[:, 2], boxes[:, 2] + np.pi)
    dxy = np.where(
        dynamic[:, None], speed[:, None] * np.stack([np.cos(direction), np.sin(direction)], -1), 0.0
    )
    times = config.INTERVAL * np.arange(num_steps + 1)
    out = np.repeat(boxes[:, None], num_steps + 1, axis=1)
    out[..., :2] += times[None, :, None] * dxy[:, None]
    stopped = ~dynamic | (speed <= config.SCORER.track_stopped_speed)
    ignored = boxes_overlap(boxes, ego_box(np.zeros(3))[None]) if A else np.zeros(0, dtype=bool)
    present = np.ones((A, num_steps + 1), dtype=bool)
    lights = current_red_lights(row, num_steps)
    return Observation(out, present, dynamic, stopped, velocity, ignored, lights)


def agent_corners(observation: Observation) -> np.ndarray:
    """``(A, T, 4, 2)`` corners of the observation's boxes (NaN where absent)."""
    return box_corners(observation.boxes)
