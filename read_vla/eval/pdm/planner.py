"""PDM-Closed, the reference planner whose progress normalises EP.

navsim .../pdm_planner/abstract_pdm_closed_planner.py, abstract_pdm_planner.py,
proposal/pdm_generator.py and proposal/batch_idm_policy.py, with the parameters of
navsim/planning/metric_caching/metric_cache_processor.py: IDM policies at 0.2 .. 1.0 of the
lane's speed limit on the centreline and on copies of it shifted 1 m left and right; leading
agents searched every 2 steps in the path's corridor among the agents forecast at constant
velocity; every proposal simulated by the LQR tracker and bicycle and scored; the best kept.
Its output is the proposal's own reference poses (41 states, t = 0 on the path), which the
scorer then simulates again beside the plan.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import shapely
from shapely.ops import substring

from read_vla.geometry import box_corners, polygons_from_corners, wrap_angle

from . import config
from .scene import CenterlinePath, Observation, PDMMap, ego_box


def starting_speed_limit(pdm_map: PDMMap, vehicle: config.Vehicle = config.PACIFICA) -> float | None:
    """The speed limit of PDM-Closed's starting lane (abstract_pdm_planner.py ``_get_starting_lane``).

    The on-route lane under the rear axle with the smallest heading error; else the on-route
    lane holding the ego centre or the nearest one to the ego box. ``None`` when unknown.
    """
    if not len(pdm_map.lanes):
        return None
    route = np.flatnonzero(pdm_map.on_route)
    if len(route) == 0:
        return None
    origin = shapely.Point(0.0, 0.0)
    best, best_error = None, np.inf
    for index in route:
        if shapely.intersects(pdm_map.lanes[index], origin):
            line = pdm_map.lane_centerlines[index]
            nearest = int(np.argmin(np.hypot(line[:, 0], line[:, 1])))
            # The heading at a vertex is the direction to the next one (the schema's rule).
            seg = line[nearest + 1] - line[nearest] if nearest < len(line) - 1 else line[-1] - line[-2]
            heading = np.arctan2(seg[1], seg[0])
            error = abs(wrap_angle(heading))
            if error < best_error:
                best, best_error = index, error
    if best is None:
        centre = shapely.Point(vehicle.rear_axle_to_center, 0.0)
        footprint = polygons_from_corners(box_corners(ego_box(np.zeros(3), vehicle)))
        distances = []
        for index in route:
            if shapely.contains(pdm_map.lanes[index], centre):
                best = index
                break
            distances.append((shapely.distance(pdm_map.lanes[index], footprint), index))
        if best is None:
            best = min(distances)[1]
    limit = float(pdm_map.speed_limits[best])
    return limit if limit > 0 else None


def _corridor(path: CenterlinePath, start: float, length: float, width: float):
    """The path ahead of ``start`` buffered by half the ego width (square caps)."""
    start = float(np.clip(start, 0.0, path.length))
    end = float(np.clip(start + length, 0.0, path.length))
    inside = (path.progress >= start) & (path.progress <= end)
    points = path.points[inside]
    line = shapely.LineString(points) if len(points) > 1 else substring(path.linestring, start, end)
    return shapely.buffer(line, width / 2, cap_style="square")


def idm_proposals(
    start: np.ndarray,
    pdm_map: PDMMap,
    observation: Observation,
    idm: config.IDMConfig = config.IDM,
    vehicle: config.Vehicle = config.PACIFICA,
    num_steps: int = config.NUM_STEPS,
) -> np.ndarray:
    """``(P, num_steps + 1, 3)`` reference poses of every (path, policy) proposal.

    Proposals are ordered path-major (centreline, then each lateral offset), policy-minor,
    as NAVSIM's ``PDMProposalManager``.
    """
    paths = [pdm_map.centerline] + [pdm_map.centerline.offset(d) for d in idm.lateral_offsets]
    limit = starting_speed_limit(pdm_map, vehicle)
    fractions = np.asarray(idm.speed_limit_fractions)
    target = np.maximum(fractions * (limit if limit is not None else idm.fallback_target_velocity), 1e-6)
    F = len(fractions)
    dt = config.INTERVAL
    all_poses = []
    A = len(observation.boxes)
    steps = np.arange(num_steps + 1)
    step_of = np.minimum(steps, observation.num_steps - 1)
    if A:
        polygons = polygons_from_corners(box_corners(observation.boxes[:, step_of]))  # (A, T)
        usable = observation.present[:, step_of] & ~observation.ignored[:, None]
        centres = observation.boxes[:, step_of, :2]
    agent_speed = np.hypot(observation.velocity[:, 0], observation.velocity[:, 1])
    for path in paths:
        progress = np.full(F, float(path.project(np.zeros(2))))
        speed = np.full(F, float(start[config.VX]))
        travelled = np.zeros((F, num_steps + 1))  # IDM progress per step; poses follow at the end
        travelled[:, 0] = progress
        corridor = _corridor(path, progress[0], abs(target.max()) * idm.trajectory_steps * dt, vehicle.width)
        shapely.prepare(corridor)
        # Objects in the corridor at every step, with their progress along the path.
        if A:
            in_corridor = shapely.intersects(corridor, polygons) & usable  # (A, T)
            agent_progress = np.where(in_corridor, path.project(np.nan_to_num(centres)), np.nan)
        # Red lights are objects of the observation like agents (pdm_observation.py ``update``):
        # the zone's centroid gives its progress, a zone the ego lies within at t = 0 is skipped.
        lights = observation.lights
        light_index = [
            z
            for z, zone in enumerate(lights.zones)
            if not lights.ignored[z] and shapely.intersects(corridor, zone)
        ]
        zone_progress = np.array(
            [float(path.project(np.asarray(lights.zones[z].centroid.coords[0]))) for z in light_index]
        )
        # Leading agents are searched on even steps and held on odd ones; at step 1 NAVSIM holds
        # the zero-initialised entry of step 0 (a lead at progress 0), which brakes the first step.
        lead = np.zeros((F, 3))  # progress, velocity, rear length
        for t in range(1, num_steps + 1):
            if t % idm.leading_agent_update_rate == 0:
                lead = np.zeros((F, 3))
                lead[:, 0] = path.length
                lead[:, 2] = vehicle.length / 2
                index = np.flatnonzero(in_corridor[:, t]) if A else np.zeros(0, dtype=int)
                red = [j for j, z in enumerate(light_index) if lights.red[z, min(t, lights.red.shape[1] - 1)]]
                objects = (list(polygons[index, t]) if A else []) + [
                    lights.zones[light_index[j]] for j in red
                ]
                object_progress = np.concatenate(
                    [agent_progress[index, t] if A else [], zone_progress[red] if red else []]
                )
                if objects:
                    previous = path.interpolate(travelled[:, t - 1])  # (F, 3)
                    footprints = polygons_from_corners(box_corners(ego_box(previous, vehicle)))  # (F,)
                    distance = shapely.distance(footprints[:, None], np.array(objects, dtype=object)[None])
                    distance = np.where(object_progress[None] > progress[:, None], distance, np.inf)
                    nearest = np.argmin(distance, axis=1)
                    for f in np.flatnonzero(np.isfinite(distance.min(axis=1))):
                        j = nearest[f]
                        lead[f] = (progress[f] + distance[f, j], 0.0, 0.0)
                        if j < len(index) and observation.dynamic[index[j]]:
                            a = index[j]
                            relative = wrap_angle(observation.boxes[a, 0, 2] - previous[f, 2])
                            lead[f, 1] = agent_speed[a] * np.cos(relative)
            # batch_idm_policy.py ``propagate``.
            s_star = (
                idm.min_gap_to_lead_agent
                + speed * idm.headway_time
                + speed * (speed - lead[:, 1]) / (2 * np.sqrt(idm.accel_max * idm.decel_max))
            )
            s_alpha = np.maximum(lead[:, 0] - progress - lead[:, 2], idm.min_gap_to_lead_agent)
            accel = idm.accel_max * (1 - (speed / target) ** 10 - (s_star / s_alpha) ** 2)
            accel = np.clip(accel, -idm.decel_max, idm.accel_max)
            progress = progress + dt * speed
            speed = speed + dt * accel
            travelled[:, t] = progress
        all_poses.append(path.interpolate(travelled))
    return np.concatenate(all_poses, axis=0)


def pdm_closed(
    start: np.ndarray,
    pdm_map: PDMMap,
    observation: Observation,
    score: Callable[[np.ndarray], np.ndarray],
    idm: config.IDMConfig = config.IDM,
) -> tuple[np.ndarray, np.ndarray]:
    """PDM-Closed's chosen reference poses ``(41, 3)`` and all its proposals ``(P, 41, 3)``.

    Args:
        start: the ego's initial state ``(11,)``.
        score: maps reference poses ``(P, 41, 3)`` to their PDM scores ``(P,)`` (simulated and
            scored against ``observation``); the first best is kept (``np.argmax``).
    """
    proposals = idm_proposals(start, pdm_map, observation, idm)
    return proposals[int(np.argmax(score(proposals)))], proposals
