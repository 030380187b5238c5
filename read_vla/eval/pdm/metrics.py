"""The PDM sub-scores on simulated states, one function per metric, NAVSIM's rules and names.

Each follows navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py (v2.2 line;
v1's comfort and TTC horizon from the v1.1 tag), pdm_scorer_utils.py (collision types) and
pdm_comfort_metrics.py (comfort, history comfort, two-frame extended comfort). Inputs are
``(N, T, 11)`` states (``simulation.simulate``), an ``Observation`` and a ``PDMMap``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import shapely
from scipy.signal import savgol_filter

from read_vla.geometry import box_corners, boxes_overlap, polygons_from_corners

from . import config
from .scene import Observation, PDMMap, ego_box


@dataclass
class EgoGeometry:
    """Ego footprints of all proposals over time and the areas they lie in."""

    boxes: np.ndarray  # (N, T, 5)
    corners: np.ndarray  # (N, T, 4, 2) FL, RL, RR, FR
    centres: np.ndarray  # (N, T, 2)
    multiple_lanes: np.ndarray  # (N, T) bool
    non_drivable: np.ndarray  # (N, T) bool
    oncoming: np.ndarray  # (N, T) bool
    centre_in_intersection: np.ndarray  # (N, T) bool
    rear_axle_in_intersection: np.ndarray  # (N, T) bool


def ego_geometry(
    states: np.ndarray, pdm_map: PDMMap, vehicle: config.Vehicle = config.PACIFICA
) -> EgoGeometry:
    """pdm_scorer.py ``_calculate_ego_area``: multiple lanes, off the drivable area, oncoming."""
    boxes = ego_box(states[..., :3], vehicle)
    corners = box_corners(boxes)
    centres = boxes[..., :2]
    corners_in_lanes = pdm_map.in_lanes(corners)  # (L, N, T, 4)
    lanes_touched = corners_in_lanes.any(axis=-1).sum(axis=0)  # (N, T)
    full_lane = corners_in_lanes.all(axis=-1).any(axis=0)
    # More than one lane holds a corner and no lane holds all four.
    multiple_lanes = (lanes_touched > 1) & ~full_lane
    non_drivable = ~pdm_map.in_drivable(corners).all(axis=-1)
    if len(pdm_map.lanes):
        centre_in_route = pdm_map.in_lanes(centres)[pdm_map.on_route].any(axis=0)
    else:
        centre_in_route = np.zeros(centres.shape[:-1], dtype=bool)
    return EgoGeometry(
        boxes=boxes,
        corners=corners,
        centres=centres,
        multiple_lanes=multiple_lanes,
        non_drivable=non_drivable,
        oncoming=~centre_in_route,
        centre_in_intersection=pdm_map.in_intersection(centres),
        rear_axle_in_intersection=pdm_map.in_intersection(states[..., :2]),
    )


# ---------------------------------------------------------------------------- helpers
def _relative_angle(ego_pose: np.ndarray, point: np.ndarray) -> float:
    """nuplan idm/utils.py ``get_agent_relative_angle``: angle between ego heading and the agent."""
    v = point - ego_pose[:2]
    norm = np.hypot(v[0], v[1])
    if norm == 0:
        return float("nan")
    dot = np.clip((np.cos(ego_pose[2]) * v[0] + np.sin(ego_pose[2]) * v[1]) / norm, -1.0, 1.0)
    return float(np.arccos(dot))


def _is_ahead(ego_pose, point, cfg: config.ScorerConfig) -> bool:
    return _relative_angle(ego_pose, point) < np.deg2rad(cfg.agent_ahead_angle_deg)


def _is_behind(ego_pose, point, cfg: config.ScorerConfig) -> bool:
    return _relative_angle(ego_pose, point) > np.deg2rad(cfg.agent_behind_angle_deg)


def _hits(ego_boxes: np.ndarray, observation: Observation, steps: np.ndarray) -> list[tuple[int, int, int]]:
    """Sorted ``(step, proposal, agent)`` where the ego box at ``steps`` overlaps a present agent."""
    A = len(observation.boxes)
    if A == 0:
        return []
    agents = observation.boxes[:, steps]  # (A, S, 5)
    overlap = boxes_overlap(ego_boxes[:, None], agents[None])  # (N, A, S)
    overlap &= observation.present[None, :, steps] & ~observation.ignored[None, :, None]
    p, a, s = np.nonzero(overlap)
    order = np.lexsort((a, p, s))
    return [(int(s[i]), int(p[i]), int(a[i])) for i in order]


# ---------------------------------------------------------------------------- multiplicative
def no_at_fault_collisions(
    states: np.ndarray,
    geometry: EgoGeometry,
    observation: Observation,
    cfg: config.ScorerConfig = config.SCORER,
) -> np.ndarray:
    """NC ``(N,)``: 0 for an at-fault collision with an agent, 0.5 with a static object, else 1.

    pdm_scorer.py ``_calculate_no_at_fault_collision`` with pdm_scorer_utils.py
    ``get_collision_type``: ego stopped -> not at fault; stopped track -> at fault; track
    behind -> not at fault; front bumper touching -> at fault; lateral -> at fault only when
    the ego is in several lanes or off the drivable area. A track found not at fault is
    ignored for that proposal afterwards.
    """
    N, T = states.shape[:2]
    scores = np.ones(N)
    cleared: list[set[int]] = [set() for _ in range(N)]
    for t, p, a in _hits(geometry.boxes, observation, np.arange(T)):
        if a in cleared[p]:
            continue
        state = states[p, t]
        agent_box = observation.boxes[a, t]
        ego_speed = np.hypot(state[config.VX], state[config.VY])
        if ego_speed <= cfg.collision_ego_stopped_speed:
            at_fault = False
        elif observation.stopped[a]:
            at_fault = True
        elif _is_behind(state[:3], agent_box[:2], cfg):
            at_fault = False
        else:
            front = shapely.LineString(geometry.corners[p, t, [0, 3]])
            agent = polygons_from_corners(box_corners(agent_box))
            if shapely.intersects(front, agent):
                at_fault = True
            else:
                at_fault = bool(geometry.multiple_lanes[p, t] or geometry.non_drivable[p, t])
        if at_fault:
            value = 0.0 if observation.dynamic[a] else cfg.static_object_collision_score
            scores[p] = min(scores[p], value)
        else:
            cleared[p].add(a)
    return scores


def drivable_area_compliance(geometry: EgoGeometry) -> np.ndarray:
    """DAC ``(N,)``: 0 when a corner of the ego box leaves the drivable area at any step."""
    return np.where(geometry.non_drivable.any(axis=-1), 0.0, 1.0)


def driving_direction_compliance(
    geometry: EgoGeometry, cfg: config.ScorerConfig = config.SCORER
) -> np.ndarray:
    """DDC ``(N,)``: distance driven against traffic (centre in no on-route lane, outside
    intersections) summed over 1 s windows; its maximum < 2 m -> 1, < 6 m -> 0.5, else 0."""
    centres = geometry.centres
    step = np.zeros(centres.shape[:2])
    step[:, 1:] = np.hypot(*(centres[:, 1:] - centres[:, :-1]).transpose(2, 0, 1))
    step[~geometry.oncoming | geometry.centre_in_intersection] = 0.0
    horizon = int(cfg.driving_direction_horizon / config.INTERVAL)
    cumulative = np.concatenate([np.zeros((len(step), 1)), np.cumsum(step, axis=1)], axis=1)
    T = step.shape[1]
    ends = np.arange(T) + 1
    starts = np.maximum(0, np.arange(T) - horizon)
    windowed = cumulative[:, ends] - cumulative[:, starts]  # sum over [t - horizon, t]
    worst = windowed.max(axis=1)
    return np.where(
        worst < cfg.driving_direction_compliance_threshold,
        1.0,
        np.where(worst < cfg.driving_direction_violation_threshold, 0.5, 0.0),
    )


def traffic_light_compliance(geometry: EgoGeometry, observation: Observation) -> np.ndarray:
    """TLC ``(N,)``: 0 when the ego box touches a red light's zone at a step where it is red.

    pdm_scorer.py ``_calculate_traffic_light_compliance``: the occupancy map of each step
    holds the zones red then (the logged states for the scored plans, t = 0's for
    PDM-Closed's own proposals).
    """
    N, T = geometry.boxes.shape[:2]
    lights = observation.lights
    if not lights.zones:
        return np.ones(N)
    polygons = polygons_from_corners(geometry.corners)  # (N, T)
    touched = np.zeros(N, dtype=bool)
    for zone, red in zip(lights.zones, lights.red[:, :T]):
        if red.any():
            touched |= (shapely.intersects(zone, polygons) & red[None]).any(axis=-1)
    return np.where(touched, 0.0, 1.0)


# ---------------------------------------------------------------------------- weighted
def raw_progress(geometry: EgoGeometry, pdm_map: PDMMap) -> np.ndarray:
    """``(N,)`` metres along the centreline from the first to the last centre, clipped at 0."""
    s = pdm_map.centerline.project(geometry.centres[:, [0, -1]])
    return np.clip(s[:, 1] - s[:, 0], 0.0, None)


def time_to_collision_within_bound(
    states: np.ndarray,
    geometry: EgoGeometry,
    observation: Observation,
    version: str,
    cfg: config.ScorerConfig = config.SCORER,
) -> np.ndarray:
    """TTC ``(N,)``: 0 when the ego box, moved ahead 0 / 0.3 / 0.6 / 0.9 s at its current speed,
    meets an agent ahead (or one not behind while the ego is in several lanes, off-road or in
    an intersection). v2 checks steps up to 3.1 s, v1 all 41 (its observation reaches 4.9 s)."""
    N, T = states.shape[:2]
    shifts = np.arange(0, int(cfg.future_collision_horizon_window * 10), cfg.ttc_shift_stride)
    last = (T - 1) - shifts.max() if version == "v2" else T - 1
    steps = np.arange(last + 1)
    speed = np.hypot(states[..., config.VX], states[..., config.VY])
    heading = states[..., config.HEADING]
    scores = np.ones(N)
    cleared: list[set[int]] = [set() for _ in range(N)]
    A = len(observation.boxes)
    if A == 0:
        return scores
    # Candidate (step, shift, proposal, agent) with a box overlap.
    candidates = []
    for j, shift in enumerate(shifts):
        moved = geometry.boxes[:, steps].copy()
        dt = shift * config.INTERVAL
        moved[..., 0] += np.cos(heading[:, steps]) * speed[:, steps] * dt
        moved[..., 1] += np.sin(heading[:, steps]) * speed[:, steps] * dt
        target = np.minimum(steps + shift, observation.num_steps - 1)
        agents = observation.boxes[:, target]  # (A, S, 5)
        overlap = boxes_overlap(moved[:, None], agents[None])
        overlap &= observation.present[None, :, target] & ~observation.ignored[None, :, None]
        for p, a, s in zip(*np.nonzero(overlap)):
            candidates.append((int(s), j, int(p), int(a)))
    for s, j, p, a in sorted(candidates):
        t = int(steps[s])
        if scores[p] == 0.0 or a in cleared[p] or speed[p, t] < cfg.stopped_speed_threshold:
            continue
        pose = states[p, t, :3]
        centroid = observation.boxes[a, min(t + shifts[j], observation.num_steps - 1), :2]
        risky_area = (
            geometry.multiple_lanes[p, t]
            or geometry.non_drivable[p, t]
            or geometry.rear_axle_in_intersection[p, t]
        )
        if _is_ahead(pose, centroid, cfg) or (risky_area and not _is_behind(pose, centroid, cfg)):
            scores[p] = 0.0
        else:
            cleared[p].add(a)
    return scores


def lane_keeping(
    geometry: EgoGeometry, pdm_map: PDMMap, cfg: config.ScorerConfig = config.SCORER
) -> np.ndarray:
    """LK ``(N,)``: 0 when the centre stays > 0.5 m from the centreline for 2 s running
    (steps in intersections are skipped without resetting the count)."""
    deviation = pdm_map.centerline.distance(geometry.centres) > cfg.lane_keeping_deviation_limit  # (N, T)
    required = int(np.ceil(cfg.lane_keeping_horizon_window / config.INTERVAL))
    scores = np.ones(len(deviation))
    for p in range(len(deviation)):
        count = 0
        for t in range(deviation.shape[1]):
            if geometry.centre_in_intersection[p, t]:
                continue
            count = count + 1 if deviation[p, t] else 0
            if count >= required:
                scores[p] = 0.0
                break
    return scores


# ---------------------------------------------------------------------------- comfort
def _center_acceleration(states: np.ndarray, vehicle: config.Vehicle) -> np.ndarray:
    """``(N, T, 2)`` acceleration at the box centre (pdm_geometry_utils.py ``get_acceleration_shifted``)."""
    d = vehicle.rear_axle_to_center
    w, alpha = states[..., config.YAW_RATE], states[..., config.YAW_ACCEL]
    return np.stack([states[..., config.AX] + d * w**2 + d * alpha, states[..., config.AY]], axis=-1)


@lru_cache(maxsize=64)
def _savgol_matrix(length: int, window: int, poly_order: int, deriv: int) -> np.ndarray:
    """``(T, T)`` operator of scipy's ``savgol_filter`` (mode ``interp``) along a length-T axis.

    The filter is linear, so filtering the identity once gives it exactly; applying it is then
    a matrix product instead of a least-squares fit per call.
    """
    eye = np.eye(length)
    return savgol_filter(
        eye, polyorder=poly_order, window_length=window, deriv=deriv, delta=config.INTERVAL, axis=0
    )


def _savgol(values: np.ndarray, window: int, poly_order: int, deriv: int) -> np.ndarray:
    T = values.shape[-1]
    return values @ _savgol_matrix(T, min(window, T), poly_order, deriv).T


def _smoothed(values: np.ndarray, window: int) -> np.ndarray:
    return np.round(_savgol(values, window, 2, 0), 8)


def _derivative(values: np.ndarray, window: int, poly_order: int, deriv: int) -> np.ndarray:
    return _savgol(values, window, poly_order, deriv)


def _unwrap(headings: np.ndarray) -> np.ndarray:
    adjust = np.zeros_like(headings)
    adjust[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / (2 * np.pi)), axis=-1)
    return headings - 2 * np.pi * adjust


def comfort_features(
    states: np.ndarray, vehicle: config.Vehicle = config.PACIFICA, rule: str = "v2"
) -> dict[str, np.ndarray]:
    """Savitzky-Golay estimates ``(N, T)`` as pdm_comfort_metrics.py computes them.

    ``rule="v2"`` (v2.2 line, also history and extended comfort): accelerations at the box
    centre smoothed over 8 states, jerks over 15. ``rule="v1"`` (v1.1 tag): rear-axle
    accelerations smoothed over the whole horizon, jerks differentiated over it.
    """
    T = states.shape[-2]
    magnitude = np.hypot(states[..., config.AX], states[..., config.AY])
    mag = _smoothed(magnitude, 8)
    if rule == "v1":
        lon_raw, lat_raw = states[..., config.AX], states[..., config.AY]
        lon, lat = _smoothed(lon_raw, T), _smoothed(lat_raw, T)
        lon_for_jerk, jerk_window = _smoothed(lon_raw, 8), T
    else:
        centre = _center_acceleration(states, vehicle)
        lon, lat = _smoothed(centre[..., 0], 8), _smoothed(centre[..., 1], 8)
        lon_for_jerk, jerk_window = lon, 15
    headings = _unwrap(states[..., config.HEADING])
    return {
        "lon_acceleration": lon,
        "lat_acceleration": lat,
        "acceleration": mag,
        "jerk": np.round(_derivative(mag, jerk_window, 2, 1), 8),
        "lon_jerk": np.round(_derivative(lon_for_jerk, jerk_window, 2, 1), 8),
        # _extract_ego_yaw_rate passes no window: the derivative's default of 5 applies.
        "yaw_rate": np.round(_derivative(headings, 5, 2, 1), 8),
        "yaw_accel": np.round(_derivative(headings, 5, 3, 2), 8),
        "yaw_accel_ec": np.round(_derivative(headings, 5, 2, 2), 8),
    }


def _within(values: np.ndarray, low: float | None, high: float | None) -> np.ndarray:
    low = -np.inf if not low else low
    high = np.inf if not high else high
    return ((values > low) & (values < high)).all(axis=-1)


def is_comfortable(
    states: np.ndarray, vehicle: config.Vehicle = config.PACIFICA, rule: str = "v2"
) -> np.ndarray:
    """``(N,)`` float: 1 when every comfort bound holds at every step (``ego_is_comfortable``)."""
    f = comfort_features(states, vehicle, rule)
    ok = (
        _within(f["lon_acceleration"], config.MIN_LON_ACCEL, config.MAX_LON_ACCEL)
        & _within(f["lat_acceleration"], -config.MAX_ABS_LAT_ACCEL, config.MAX_ABS_LAT_ACCEL)
        & _within(f["jerk"], -config.MAX_ABS_MAG_JERK, config.MAX_ABS_MAG_JERK)
        & _within(f["lon_jerk"], -config.MAX_ABS_LON_JERK, config.MAX_ABS_LON_JERK)
        & _within(f["yaw_accel"], -config.MAX_ABS_YAW_ACCEL, config.MAX_ABS_YAW_ACCEL)
        & _within(f["yaw_rate"], -config.MAX_ABS_YAW_RATE, config.MAX_ABS_YAW_RATE)
    )
    return ok.astype(np.float64)


def history_comfort(states: np.ndarray, history: np.ndarray | None) -> np.ndarray:
    """HC ``(N,)``: comfort of the logged history states ``(H, 11)`` followed by the simulation.

    As pdm_scorer.py ``_calculate_history_comfort`` the two are joined as if 0.1 s apart;
    without history every proposal is comfortable.
    """
    if history is None or len(history) == 0:
        return np.ones(len(states))
    padded = np.concatenate([np.broadcast_to(history, (len(states),) + history.shape), states], axis=1)
    return is_comfortable(padded)


def two_frame_extended_comfort(current: np.ndarray, previous: np.ndarray, overlap_start: int = 5) -> float:
    """EC: RMS differences between this frame's and the previous frame's simulated states.

    scene_aggregator.py ``_compute_two_frame_comfort``: the current ``(T, 11)`` states minus
    their last ``overlap_start`` against the previous states minus their first; acceleration
    magnitude, jerk, yaw rate and yaw acceleration must differ by RMS <= 0.7, 0.5, 0.1, 0.1.
    """
    a = comfort_features(current[None, :-overlap_start])
    b = comfort_features(previous[None, overlap_start:])

    def rms(key: str) -> float:
        return float(np.sqrt(np.mean((a[key] - b[key]) ** 2)))

    ok = (
        rms("acceleration") <= config.EC_ACCELERATION
        and rms("jerk") <= config.EC_JERK
        and rms("yaw_rate") <= config.EC_YAW_RATE
        and rms("yaw_accel_ec") <= config.EC_YAW_ACCEL
    )
    return 1.0 if ok else 0.0
