"""Sampling one synthetic world: layout, traffic situation, background traffic and the expert.

The situation decides what the expert must react to (a lead vehicle, a blocked lane, a
pedestrian crossing, a red light, oncoming traffic to yield to on a left turn); background
traffic (oncoming cars, other lanes, parked cars, cyclists, cones, pedestrians on the
sidewalk, cross traffic) fills the scene without constraining the expert. Every agent that
would overlap the expert or another agent within the horizon is dropped, so the expert
never collides and agents never interpenetrate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from read_vla.conventions import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH

from .agents import Agent, sample_cyclist, sample_pedestrian, sample_static, sample_vehicle
from .config import SyntheticConfig
from .expert import (
    EGO_FRONT,
    Driver,
    Obstacle,
    curve_speed_cap,
    drive,
    idm_accel,
    sim_times,
    stop_speed,
)
from .paths import Path, box_corners, boxes_overlap, concat_paths, points_in_any
from .roads import Road, RoadMap, route_segment, sample_road_map

COMFORT_STOP = 3.0  # m/s^2: the expert only faces stops it can make at this deceleration
PEDESTRIAN_CLEARANCE = EGO_WIDTH / 2 + 1.2  # lateral distance under which the expert yields
KEEP_RADIUS = 110.0  # metres; agents farther from the ego at t = 0 are not kept


@dataclass
class Crosswalk:
    """A painted zebra crossing: centre, heading of the crossing line, its length and width."""

    center: np.ndarray
    heading: float
    length: float
    width: float = 3.0


@dataclass
class World:
    """Everything sampled for one scene, in the map frame."""

    road_map: RoadMap
    driver: Driver
    agents: list[Agent]
    s: np.ndarray  # (N + 1,) expert arc length along the route at the simulation steps
    v: np.ndarray  # (N + 1,) speed
    a: np.ndarray  # (N + 1,) acceleration; a[0] is the ego's at t = 0
    red_light: bool | None  # None when the scene has no signal
    crosswalks: list[Crosswalk] = field(default_factory=list)
    hazard: list[int] = field(default_factory=list)  # agents with hazard lights on (broken down)
    # Counterfactual branches: the same scene with another route branch and its own expert
    # (road map, s, v, a); a[0] is the scene's measured acceleration, shared by every branch.
    branches: list[tuple[RoadMap, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)


# ---------------------------------------------------------------------------- helpers
def _ego_boxes(route: Path, s: np.ndarray) -> np.ndarray:
    """``(M, 5)`` ego boxes from rear-axle arc lengths along the route."""
    xy, heading = route.at(s)
    center = xy + EGO_REAR_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    size = np.broadcast_to([EGO_LENGTH, EGO_WIDTH], (len(s), 2))
    return np.concatenate([center, heading[:, None], size], axis=1)


def _route_obstacle(agent: Agent, times: np.ndarray) -> Obstacle:
    """An agent following the ego's route, as the expert sees it."""
    return Obstacle(rear=agent.s0 + agent.displacement(times) - agent.length / 2, speed=agent.speeds(times))


def _stop(s_stop: float, times: np.ndarray) -> Obstacle:
    return Obstacle(rear=np.full(len(times), s_stop), speed=np.zeros(len(times)))


def _spaced(rng, low: float, high: float, count: int, spacing: float) -> list[float]:
    """Up to ``count`` positions in ``[low, high]`` at least ``spacing`` apart."""
    positions: list[float] = []
    for _ in range(count * 3):
        if len(positions) == count or high <= low:
            break
        candidate = float(rng.uniform(low, high))
        if all(abs(candidate - p) >= spacing for p in positions):
            positions.append(candidate)
    return sorted(positions)


def _arm_range(road_map: RoadMap, road: Road, margin: float) -> tuple[float, float]:
    """Arc lengths along ``road.reference`` away from the junction's mouth by ``margin``."""
    if road_map.junction is None:
        return 0.0, road.reference.length
    if road is road_map.junction.arms["W"]:
        return 0.0, road.reference.length - margin
    return margin, road.reference.length


# ---------------------------------------------------------------------------- sampling
def _signal(rng, config, road_map, v0: float, ego_front: float, stops: list, crosswalks: list):
    """The junction's light for the ego's lane (None: no junction) and its crosswalks.

    A red light the ego can still stop for adds a stop line to ``stops``; the junction's
    zebra crossings are appended to ``crosswalks``.
    """
    junction = road_map.junction
    if junction is None:
        return None
    red_light = bool(rng.random() < config.red_light_prob)
    if red_light and v0 > stop_speed(road_map.stop_s - 0.5 - ego_front, COMFORT_STOP):
        red_light = False  # too close to stop: the light turned red behind it
    if red_light:
        stops.append(road_map.stop_s - 0.5)
    if junction.crosswalks:
        for name, arm in junction.arms.items():
            at = arm.reference.length - 2.0 if name == "W" else 2.0
            xy, heading = arm.reference.at(np.array([at]))
            normal = np.array([-math.sin(heading[0]), math.cos(heading[0])])
            center = xy[0] + 0.5 * (arm.left_edge + arm.right_edge) * normal
            crosswalks.append(
                Crosswalk(center, float(heading[0]) + math.pi / 2, arm.left_edge - arm.right_edge)
            )
    return red_light


def sample_world(rng: np.random.Generator, config: SyntheticConfig) -> World:
    """Sample the layout, the traffic and the expert's drive for one scene."""
    road_map = sample_road_map(rng, config)
    route, ego_s = road_map.route, road_map.ego_s
    times = sim_times()
    driver = Driver(
        desired_speed=road_map.speed_limit * float(rng.uniform(0.85, 1.05)),
        max_accel=float(rng.uniform(1.0, 1.8)),
        comfort_decel=float(rng.uniform(2.0, 3.0)),
        headway=float(rng.uniform(1.0, 1.8)),
        min_gap=float(rng.uniform(1.5, 3.0)),
        lateral_accel=float(rng.uniform(1.5, 2.5)),
    )
    ego_front = ego_s + EGO_FRONT
    v0 = (
        0.0
        if rng.random() < config.stopped_ego_prob
        else driver.desired_speed * float(rng.uniform(0.45, 1.0))
    )
    # A driver near a curve or a turn is already at a speed from which it can take it (every
    # branch it might take, for a counterfactual group: they share the ego state).
    for candidate in [road_map, *road_map.alternatives.values()]:
        v0 = min(v0, float(curve_speed_cap(candidate.route, ego_s, driver)[1][0]))

    agents: list[Agent] = []
    obstacles: list[Obstacle] = []
    stops: list[float] = []  # route arc lengths the ego's front must stay behind
    crosswalks: list[Crosswalk] = []
    hazard: list[int] = []
    junction = road_map.junction

    # ------------------------------------------------------------ the signal
    red_light = _signal(rng, config, road_map, v0, ego_front, stops, crosswalks)

    # ------------------------------------------------------------ the situation
    situation = rng.random()
    p_lead, p_block, p_ped = config.lead_prob, config.blocker_prob, config.crossing_pedestrian_prob
    if junction is not None:
        p_block = 0.0
        if not junction.crosswalks:
            p_ped = 0.0
    if situation < p_lead:
        lead = _lead(rng, road_map, driver, red_light, times)
        agents.append(lead)
        obstacles.append(_route_obstacle(lead, times))
    elif situation < p_lead + p_block:
        gap = float(rng.uniform(12.0, 60.0))
        if rng.random() < 0.5:
            blocker = Agent(path=route, s0=0.0, **sample_vehicle(rng, allow_large=False))
            hazard.append(len(agents))  # a broken-down car, hazard lights on
        else:
            blocker = Agent(path=route, s0=0.0, **sample_static(rng, "barrier"))
            # A barrier stands across the lane: its long side spans the lane.
            blocker.length, blocker.width = blocker.width, blocker.length
            blocker.yaw = float(rng.normal(0.0, 0.05))
        blocker.s0 = ego_front + gap + blocker.length / 2
        blocker.lateral = float(rng.uniform(-0.5, 0.5))
        blocker.role = "blocker"
        agents.append(blocker)
        obstacles.append(_route_obstacle(blocker, times))
    elif situation < p_lead + p_block + p_ped:
        crossing = _crossing_pedestrian(rng, road_map, ego_front)
        if crossing is not None:
            pedestrian, s_cross, zebra = crossing
            agents.append(pedestrian)
            if zebra is not None:
                crosswalks.append(zebra)
            lateral = pedestrian.boxes(times[::5])  # does it enter the ego's corridor within the horizon?
            offsets = _lateral_offsets(route, s_cross, lateral[:, :2])
            if np.any(np.abs(offsets) < PEDESTRIAN_CLEARANCE) or np.any(np.diff(np.sign(offsets)) != 0):
                stops.append(s_cross - 2.5)

    # ------------------------------------------------------------ background traffic
    background, arrivals = _background(rng, config, road_map, driver, red_light, times)
    if junction is not None and road_map.maneuver == "left" and not red_light:
        # Yield to oncoming traffic reaching the junction soon, if the ego can still stop.
        soon = [agent for agent, arrival in arrivals if arrival < 7.0]
        if soon:
            if v0 <= stop_speed(road_map.stop_s - 0.5 - ego_front, COMFORT_STOP):
                stops.append(road_map.stop_s - 0.5)
            else:
                background = [agent for agent in background if all(agent is not other for other in soon)]
    agents.extend(background)

    # ------------------------------------------------------------ the expert
    obstacles.extend(_stop(s, times) for s in stops)
    nearest = min([s - ego_front for s in stops] + [math.inf])
    if v0 > stop_speed(nearest - 0.5, COMFORT_STOP):
        v0 = stop_speed(nearest - 0.5, COMFORT_STOP)
    for _ in range(12):  # start braking no harder than 3.5 m/s^2 behind what it follows
        a0 = min(
            [
                idm_accel(v0, driver.desired_speed, o.rear[0] - ego_front, o.speed[0], driver)
                for o in obstacles
            ]
            + [math.inf]
        )
        if a0 >= -3.5 or v0 == 0.0:
            break
        v0 = 0.0 if v0 < 0.5 else 0.8 * v0
    s, v, a = drive(route, ego_s, v0, driver, obstacles)

    # ------------------------------------------------------------ keep only consistent agents
    agents, hazard = _prune(agents, hazard, route, s, road_map)
    world = World(road_map, driver, agents, s, v, a, red_light, crosswalks, hazard)
    if road_map.alternatives:
        world.branches = _branches(world, stops, arrivals, times, config.counterfactual_separation)
    return world


def _final_position(route: Path, s: np.ndarray) -> np.ndarray:
    return route.at(s[-1:])[0][0]


def _branches(world: World, stops: list[float], arrivals, times: np.ndarray, separation: float):
    """The expert on every other branch reachable from the ego's lane, with the same agents.

    Everything the expert follows on the shared approach lane (a stop line, a crossing on the
    approach, a lead vehicle until it has left the approach) constrains every branch; a left
    branch also yields to oncoming traffic arriving soon. A branch whose expert would touch an
    agent, or would have to brake harder than the chosen branch, is left out: the agents and
    the image belong to the scene and cannot change per branch. So is a branch whose expert
    ends within ``separation`` metres of another member's: not taken within the horizon.
    """
    road_map, driver = world.road_map, world.driver
    s_in = road_map.junction_span[0]
    ego_s, v0 = float(world.s[0]), float(world.v[0])
    ego_front = ego_s + EGO_FRONT
    shared = [_stop(s, times) for s in stops if s < s_in]
    for agent in world.agents:
        if agent.role == "lead":
            obstacle = _route_obstacle(agent, times)
            # Once its rear is a few metres into the junction it is on its own branch.
            obstacle.rear = np.where(obstacle.rear > s_in + 5.0, math.inf, obstacle.rear)
            shared.append(obstacle)
    kept = []
    ends = [_final_position(road_map.route, world.s)]
    for choice, alternative in road_map.alternatives.items():
        obstacles = list(shared)
        if choice == "left" and not world.red_light and any(t < 7.0 for _, t in arrivals):
            if v0 > stop_speed(alternative.stop_s - 0.5 - ego_front, COMFORT_STOP):
                continue  # it could neither yield nor turn across the oncoming car
            obstacles.append(_stop(alternative.stop_s - 0.5, times))
        s, v, a = drive(alternative.route, ego_s, v0, driver, obstacles)
        if a.min() < min(-COMFORT_STOP, float(world.a.min())) - 1e-9:
            continue
        if world.agents:
            boxes = np.stack([agent.boxes(times) for agent in world.agents])
            if boxes_overlap(boxes, _ego_boxes(alternative.route, s)[None], margin=0.1).any():
                continue
        end = _final_position(alternative.route, s)
        if min(float(np.hypot(*(end - other))) for other in ends) < separation:
            continue
        ends.append(end)
        a = a.copy()
        a[0] = world.a[0]  # the measured acceleration is the scene's, whichever branch follows
        kept.append((alternative, s, v, a))
    return kept


def _lateral_offsets(route: Path, s: float, points: np.ndarray) -> np.ndarray:
    """Signed lateral offsets of ``points`` from the route at arc length ``s`` (left positive)."""
    xy, heading = route.at(np.array([s]))
    normal = np.array([-math.sin(heading[0]), math.cos(heading[0])])
    return (points - xy[0]) @ normal


def _lead(rng, road_map: RoadMap, driver: Driver, red_light, times) -> Agent:
    route = road_map.route
    lead = Agent(path=route, s0=0.0, role="lead", **sample_vehicle(rng))
    gap = float(rng.uniform(4.0, 45.0))
    lead.s0 = road_map.ego_s + EGO_FRONT + gap + lead.length / 2
    if rng.random() < 0.2:
        lead.speed = 0.0
    else:
        lead.speed = driver.desired_speed * float(rng.uniform(0.2, 1.0))
        if rng.random() < 0.3:
            lead.accel = -float(rng.uniform(1.0, 3.5))
        else:
            lead.accel = float(rng.uniform(-0.3, 0.5))
    if road_map.junction_span is not None:
        s_in, s_out = road_map.junction_span
        front = lead.s0 + lead.length / 2
        if road_map.maneuver != "straight" and lead.s0 < s_out:
            lead.speed, lead.accel = min(lead.speed, 6.0), min(lead.accel, 0.0)
        to_line = road_map.stop_s - 0.5 - front
        if red_light and to_line > 0.0 and lead.speed > 0.0:
            # It stops at the line; one sampled too fast for that was braking already.
            lead.speed = min(lead.speed, stop_speed(to_line, 4.0))
            lead.stop_distance = to_line
    return lead


def _crossing_pedestrian(rng, road_map: RoadMap, ego_front: float):
    """A pedestrian crossing the route ahead: ``(agent, route arc length, zebra or None)``."""
    route, junction = road_map.route, road_map.junction
    if junction is not None:  # on the crosswalk of the approach or of the exit
        s_in, s_out = road_map.junction_span
        s_cross = s_in - 2.0 if rng.random() < 0.5 else s_out + 2.0
    else:
        s_cross = ego_front + float(rng.uniform(10.0, 45.0))
    s0, s1, road, direction, offset = route_segment(road_map, s_cross)
    if road is None:
        return None
    d_right, d_left = offset - road.right_edge, road.left_edge - offset
    xy, heading = route.at(np.array([s_cross]))
    normal = np.array([-math.sin(heading[0]), math.cos(heading[0])])
    side = 1.0 if rng.random() < 0.5 else -1.0  # +1 walks from the right side to the left
    near, far = (d_right, d_left) if side > 0 else (d_left, d_right)
    start = xy[0] - side * (near + 4.0) * normal
    end = xy[0] + side * (far + 4.0) * normal
    line = Path(np.stack([start, end]), np.full(2, math.atan2(side * normal[1], side * normal[0])))
    pedestrian = Agent(path=line, s0=0.0, role="crossing", **sample_pedestrian(rng))
    # Start anywhere from the kerb's far side up to a metre past the ego's lane centre.
    pedestrian.s0 = float(rng.uniform(2.5, near + 4.0 + 1.0))
    pedestrian.speed = float(rng.uniform(0.8, 1.8))
    zebra = None
    if junction is None and rng.random() < 0.7:
        # A painted mid-block crossing, centred on the road rather than on the ego's lane.
        center = xy[0] + 0.5 * (d_left - d_right) * normal
        zebra = Crosswalk(center, float(heading[0]) + math.pi / 2, d_left + d_right)
    return pedestrian, s_cross, zebra


# ---------------------------------------------------------------------------- background traffic
def _moving(path: Path, s0: float, speed: float, role: str, **vehicle) -> Agent:
    return Agent(path=path, s0=s0, speed=speed, role=role, **vehicle)


def _queue(rng, path: Path, stop_at: float, count: int, role: str) -> list[Agent]:
    """``count`` vehicles standing in a queue behind ``stop_at`` along ``path``."""
    out, front = [], stop_at - float(rng.uniform(0.3, 1.5))
    for _ in range(count):
        vehicle = sample_vehicle(rng)
        agent = Agent(path=path, s0=front - vehicle["length"] / 2, role=role, **vehicle)
        out.append(agent)
        front = agent.s0 - agent.length / 2 - float(rng.uniform(1.5, 3.5))
    return out


def _through(incoming: Path, outgoing: Path | None) -> Path:
    """A lane that continues straight across the junction into ``outgoing``."""
    if outgoing is None:
        return incoming
    across = Path(np.stack([incoming.points[-1], outgoing.points[0]]), np.full(2, incoming.headings[-1]))
    return concat_paths([incoming, across, outgoing])


def _background(rng, config: SyntheticConfig, road_map: RoadMap, driver: Driver, red_light, times):
    """Traffic that does not constrain the expert, and the oncoming arrivals (agent, seconds) at a junction."""
    agents: list[Agent] = []
    arrivals: list[tuple[Agent, float]] = []
    ego_xy = road_map.route.at(np.array([road_map.ego_s]))[0][0]
    junction = road_map.junction
    if junction is None:
        road = road_map.roads[0]
        ego_lane = round(-road_map.route_roads[0][4] / road.lane_width - 0.5)
        for k in range(road.backward_lanes):
            if rng.random() < config.oncoming_prob:
                lane = road.lane(-1, k)
                se = lane.project(ego_xy)
                speed = road.speed_limit * float(rng.uniform(0.6, 1.0))
                for s0 in _spaced(rng, se - 90.0, se + 5.0, int(rng.integers(1, 3)), 30.0):
                    agents.append(_moving(lane, s0, speed, "oncoming", **sample_vehicle(rng)))
        for k in range(road.forward_lanes):
            if k != ego_lane and rng.random() < config.side_traffic_prob:
                lane = road.lane(1, k)
                se = lane.project(ego_xy)
                speed = driver.desired_speed * float(rng.uniform(0.6, 1.05))
                for s0 in _spaced(rng, se - 25.0, se + 60.0, int(rng.integers(1, 3)), 25.0):
                    agents.append(_moving(lane, s0, speed, "side", **sample_vehicle(rng)))
        se = road.reference.project(ego_xy)
        agents += _roadside(rng, config, road_map, road, se - 10.0, se + 80.0, road_map.urban)
        return agents, arrivals

    arms = junction.arms
    west = arms["W"]
    stop_back = junction.stop_back
    exit_arm = {"left": "N", "straight": "E", "right": "S"}[road_map.maneuver]
    route_lane_out = round(-road_map.route_roads[2][4] / arms[exit_arm].lane_width - 0.5)
    ego_lane = round(-road_map.route_roads[0][4] / west.lane_width - 0.5)
    # Oncoming traffic from the arm ahead, straight across into the approach's other side.
    if "E" in arms:
        east = arms["E"]
        for k in range(east.backward_lanes):
            if rng.random() >= config.oncoming_prob:
                continue
            incoming = east.lane(-1, k)
            path = _through(incoming, west.lane(-1, k) if k < west.backward_lanes else None)
            line = incoming.length - stop_back - 0.5
            if red_light:
                agents += _queue(rng, path, line, int(rng.integers(1, 3)), "oncoming")
            else:
                speed = road_map.speed_limit * float(rng.uniform(0.5, 1.0))
                s0 = float(rng.uniform(line - 70.0, line + 15.0))
                agent = _moving(path, s0, speed, "oncoming", **sample_vehicle(rng))
                agents.append(agent)
                to_line = line - (s0 + agent.length / 2)
                if to_line > -agent.length - 20.0:
                    arrivals.append((agent, max(to_line, 0.0) / speed))
    # Cars that already crossed, coming towards the ego on the approach's other side.
    for k in range(west.backward_lanes):
        if rng.random() < 0.5 * config.oncoming_prob:
            lane = west.lane(-1, k)
            se = lane.project(ego_xy)
            speed = road_map.speed_limit * float(rng.uniform(0.5, 1.0))
            for s0 in _spaced(rng, 5.0, se + 5.0, 1, 20.0):
                agents.append(_moving(lane, s0, speed, "oncoming", **sample_vehicle(rng)))
    # Other lanes of the approach: straight on when they can, otherwise waiting at the line.
    for k in range(west.forward_lanes):
        if k == ego_lane or rng.random() >= config.side_traffic_prob:
            continue
        lane = west.lane(1, k)
        line = lane.length - stop_back - 0.5
        se = lane.project(ego_xy)
        if red_light or "E" not in arms:
            agents += _queue(rng, lane, line, int(rng.integers(1, 3)), "side")
        else:
            path = _through(lane, arms["E"].lane(1, k))
            speed = driver.desired_speed * float(rng.uniform(0.6, 1.05))
            for s0 in _spaced(rng, se - 25.0, min(se + 50.0, line + 10.0), 1, 25.0):
                agents.append(_moving(path, s0, speed, "side", **sample_vehicle(rng)))
    # Traffic leaving the junction on the outgoing lanes, ahead of the ego.
    for name, arm in arms.items():
        if name == "W":
            continue
        for k in range(arm.forward_lanes):
            if (name == exit_arm and k == route_lane_out) or rng.random() >= 0.5 * config.side_traffic_prob:
                continue
            speed = road_map.speed_limit * float(rng.uniform(0.5, 1.0))
            s0 = float(rng.uniform(8.0, 50.0))
            agents.append(_moving(arm.lane(1, k), s0, speed, "side", **sample_vehicle(rng)))
    # Cross traffic: moving across while the ego's light is red, waiting at its line while green.
    for name, other in (("N", "S"), ("S", "N")):
        if name not in arms:
            continue
        arm = arms[name]
        for k in range(arm.backward_lanes):
            if rng.random() >= config.side_traffic_prob:
                continue
            incoming = arm.lane(-1, k)
            line = incoming.length - stop_back - 0.5
            if red_light:
                if other not in arms or k >= arms[other].forward_lanes:
                    continue
                path = _through(incoming, arms[other].lane(1, k))
                speed = float(rng.uniform(5.0, 11.0))
                s0 = float(rng.uniform(line - 50.0, line + 10.0))
                agents.append(_moving(path, s0, speed, "cross", **sample_vehicle(rng)))
            else:
                agents += _queue(rng, incoming, line, int(rng.integers(1, 3)), "cross")
    for road in (west, arms[exit_arm]):
        se = road.reference.project(ego_xy)
        agents += _roadside(rng, config, road_map, road, se - 10.0, se + 80.0, True)
    return agents, arrivals


def _roadside(
    rng, config: SyntheticConfig, road_map: RoadMap, road: Road, low: float, high: float, urban: bool
):
    """Parked cars, a cyclist or cones on the shoulders, and pedestrians on the sidewalks."""
    agents: list[Agent] = []
    # Keep clear of the junction's mouth: crosswalks, stop lines and turning traffic are there.
    margin = 0.0 if road_map.junction is None else road_map.junction.stop_back + 14.0
    lo, hi = _arm_range(road_map, road, margin)
    low, high = max(low, lo), min(high, hi)
    if high - low < 5.0:
        return agents
    shoulder = road.shoulder_right
    use = rng.random()
    if shoulder >= 1.8 and use < config.parked_prob:
        for s0 in _spaced(rng, low, high, int(rng.integers(1, 5)), 7.0):
            vehicle = sample_vehicle(rng, allow_large=False)
            lateral = road.right_edge + vehicle["width"] / 2 + float(rng.uniform(0.1, 0.3))
            agents.append(
                Agent(
                    path=road.reference,
                    s0=s0,
                    lateral=lateral,
                    yaw=float(rng.normal(0, 0.03)),
                    role="parked",
                    **vehicle,
                )
            )
    elif shoulder >= 1.2 and use < config.parked_prob + config.cyclist_prob:
        cyclist = sample_cyclist(rng)
        lateral = road.right_edge + 0.45 + float(rng.uniform(0.0, max(0.0, shoulder - 1.0)))
        s0 = float(rng.uniform(low + 10.0, high - 20.0)) if high - low > 35.0 else low
        agents.append(
            Agent(
                path=road.reference,
                s0=s0,
                lateral=lateral,
                speed=float(rng.uniform(3.0, 6.0)),
                role="cyclist",
                **cyclist,
            )
        )
    elif shoulder >= 0.6 and use < config.parked_prob + config.cyclist_prob + config.cone_prob:
        start = float(rng.uniform(low, max(low, high - 30.0)))
        step = float(rng.uniform(3.0, 5.0))
        for i in range(int(rng.integers(4, 9))):
            cone = sample_static(rng, "cone")
            agents.append(
                Agent(
                    path=road.reference,
                    s0=start + i * step,
                    lateral=road.right_edge + shoulder / 2,
                    role="cone",
                    **cone,
                )
            )
    if road.backward_lanes and road.shoulder_left >= 1.8 and rng.random() < 0.5 * config.parked_prob:
        for s0 in _spaced(rng, low, high, int(rng.integers(1, 3)), 7.0):
            vehicle = sample_vehicle(rng, allow_large=False)
            lateral = road.left_edge - vehicle["width"] / 2 - float(rng.uniform(0.1, 0.3))
            agents.append(
                Agent(path=road.reference, s0=s0, lateral=lateral, yaw=math.pi, role="parked", **vehicle)
            )
    if urban and rng.random() < config.sidewalk_pedestrian_prob:
        for _ in range(int(rng.integers(1, 5))):
            pedestrian = sample_pedestrian(rng)
            right = rng.random() < 0.5
            lateral = (
                road.right_edge - float(rng.uniform(1.2, 4.0))
                if right
                else road.left_edge + float(rng.uniform(1.2, 4.0))
            )
            s0 = float(rng.uniform(low, high))
            speed = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.9, 1.6))
            path = road.reference
            if rng.random() < 0.5:  # walking against the reference direction
                path, s0, lateral = path.reversed(), path.length - s0, -lateral
            agents.append(
                Agent(path=path, s0=s0, lateral=lateral, speed=speed, role="sidewalk", **pedestrian)
            )
    return agents


# ---------------------------------------------------------------------------- consistency
def _prune(agents: list[Agent], hazard: list[int], route: Path, s: np.ndarray, road_map: RoadMap):
    """Drop agents that overlap the expert (every 0.1 s), an earlier agent (every slice), or that
    stand on the road when they belong on the sidewalk; and agents too far to matter."""
    if not agents:
        return agents, hazard
    times = sim_times()
    slices = np.arange(0, len(times), 5)  # t = 0, 0.5, ..., 4 s
    ego = _ego_boxes(route, s)  # (N + 1, 5)
    ego_xy = ego[0, :2]
    boxes = np.stack([agent.boxes(times) for agent in agents])  # (A, N + 1, 5)
    keep = np.hypot(*(boxes[:, 0, :2] - ego_xy).T) <= KEEP_RADIUS
    keep &= ~boxes_overlap(boxes, ego[None], margin=0.1).any(axis=1)
    sidewalk = np.array([agent.role == "sidewalk" for agent in agents])
    if (sidewalk & keep).any():
        corners = box_corners(boxes[sidewalk][:, slices]).reshape(-1, 2)
        on_road = (
            points_in_any(corners, road_map.drivable_polygons(), boundary=False)
            .reshape(int(sidewalk.sum()), -1)
            .any(axis=1)
        )
        keep[np.nonzero(sidewalk)[0][on_road]] = False
    at_slices = boxes[:, slices]
    clash = boxes_overlap(at_slices[:, None], at_slices[None, :], margin=0.05).any(axis=-1)  # (A, A)
    kept: list[int] = []
    for index in np.nonzero(keep)[0]:
        if not clash[index, kept].any():
            kept.append(int(index))
    remap = {old: new for new, old in enumerate(kept)}
    return [agents[i] for i in kept], [remap[i] for i in hazard if i in remap]
