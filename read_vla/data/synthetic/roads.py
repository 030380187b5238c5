"""Road layouts of the synthetic world: straight roads, curves, T and 4-way intersections.

A layout is built in a *map frame* and later expressed in the ego frame. Traffic keeps
right. A :class:`Road` is a reference line (the divider between the two directions) with
``forward_lanes`` on its right, travelling along the reference, and ``backward_lanes`` on
its left. Intersections are axis-aligned in the map frame: the ego approaches from -x
(arm ``W``) towards a junction centred on the origin; arms ``E`` (straight on), ``N``
(left) and ``S`` (right) lead away. The junction's kerb corners are rounded with fillets so
turning vehicles stay on the drivable area.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from read_vla.conventions import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH

from .expert import EGO_FRONT
from .paths import ARC_STEP, Path, concat_paths, points_in_any, strip_polygon

LAYOUTS = ("straight", "curve", "t_junction", "four_way")
MANEUVERS = ("left", "straight", "right")

ROAD_BEHIND = 140.0  # metres of road behind the ego (history, agents catching up)
ROAD_AHEAD = 170.0  # metres ahead of the ego; map polygons reach >= 100 m around it
ARM_LENGTH = 150.0  # length of each intersection arm beyond the junction


@dataclass
class Road:
    """A two-way (or one-way) road along ``reference``; offsets are to the left of it."""

    reference: Path
    forward_lanes: int  # lanes on the right of the reference, travelling along it
    backward_lanes: int  # lanes on its left, travelling against it
    lane_width: float  # metres
    shoulder_right: float  # paved shoulder beyond the outer forward lane, metres
    shoulder_left: float  # paved shoulder beyond the outer backward lane
    speed_limit: float  # m/s

    @property
    def right_edge(self) -> float:
        return -(self.forward_lanes * self.lane_width + self.shoulder_right)

    @property
    def left_edge(self) -> float:
        return self.backward_lanes * self.lane_width + self.shoulder_left

    def lane_offset(self, direction: int, index: int) -> float:
        """Offset of the centre of lane ``index`` (0 = next to the divider) in ``direction`` (+1/-1)."""
        return -direction * (index + 0.5) * self.lane_width

    def lane(self, direction: int, index: int) -> Path:
        """Centreline of a lane in its direction of travel."""
        path = self.reference.offset(self.lane_offset(direction, index))
        return path if direction > 0 else path.reversed()

    def lanes(self):
        """``(direction, index, centreline)`` of every lane."""
        for index in range(self.forward_lanes):
            yield 1, index, self.lane(1, index)
        for index in range(self.backward_lanes):
            yield -1, index, self.lane(-1, index)

    def polygon(self) -> np.ndarray:
        return strip_polygon(self.reference, self.left_edge, self.right_edge)


@dataclass
class Junction:
    """An intersection: outline polygon, kerb polylines and what is painted or mounted on it."""

    outline: np.ndarray  # (V, 2) counter-clockwise
    kerbs: list[np.ndarray]  # polylines with the drivable area on their left
    arms: dict[str, Road]  # 'W' (the approach), 'E', 'N', 'S' that exist
    stop_back: float  # metres from each arm's mouth back to its stop line
    crosswalks: bool  # zebra crossings painted at the arm mouths
    light_position: tuple[float, float]  # (x, y) of the signal head over the approach lanes
    pole_position: tuple[float, float]  # (x, y) of the signal's pole, off the road


@dataclass
class RoadMap:
    """A sampled layout with the ego's route through it (all in the map frame)."""

    layout: str
    maneuver: str  # the route's choice: left, straight, right
    roads: list[Road]
    route: Path  # centreline of the ego's route lane, from far behind to far ahead
    route_roads: list[tuple[float, float, Road | None, int, float]]  # (s0, s1, road, direction, offset)
    ego_s: float  # route arc length of the ego's rear axle at t = 0
    speed_limit: float
    urban: bool
    junction: Junction | None = None
    connector: Path | None = None  # route's path through the junction
    connector_width: float = 0.0
    stop_s: float | None = None  # route arc length of the approach's stop line
    junction_span: tuple[float, float] | None = None  # route arc lengths entering/leaving the junction
    on_route: set = field(default_factory=set)  # (id(road), direction) pairs on the route
    # The other branches reachable from the ego's lane, as road maps sharing every road, the
    # junction and the ego's arc length (counterfactual samples); empty when not asked for.
    alternatives: dict[str, RoadMap] = field(default_factory=dict)

    def drivable_polygons(self) -> list[np.ndarray]:
        """Road surfaces (lanes and shoulders) and the junction, each ``(V, 2)``."""
        polygons = [road.polygon() for road in self.roads]
        if self.junction is not None:
            polygons.append(self.junction.outline)
        return polygons


# ---------------------------------------------------------------------------- sampling helpers
def _lanes(rng, weights) -> int:
    return int(rng.choice(len(weights), p=np.asarray(weights) / np.sum(weights)))


def _shoulder(rng, config) -> float:
    if rng.random() < config.no_shoulder_prob:
        return 0.0
    return float(rng.uniform(*config.shoulder_width))


def _road(rng, config, reference: Path, forward: int, backward: int, speed_limit: float) -> Road:
    return Road(
        reference=reference,
        forward_lanes=forward,
        backward_lanes=backward,
        lane_width=float(rng.uniform(*config.lane_width)),
        shoulder_right=_shoulder(rng, config),
        shoulder_left=_shoulder(rng, config),
        speed_limit=speed_limit,
    )


MAX_LAYOUT_TRIES = 20


def sample_road_map(rng: np.random.Generator, config) -> RoadMap:
    """Sample a layout by ``config.layout_weights`` and the route the ego follows through it.

    A layout whose route the ego's body cannot follow without a corner leaving the road (a
    tight turn into a narrow lane with no shoulder) is drawn again: such roads exist, but a
    car takes them by leaving its lane centre, which this expert does not do.
    """
    weights = np.asarray(config.layout_weights, dtype=np.float64)
    for _ in range(MAX_LAYOUT_TRIES):
        layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=weights / weights.sum()))]
        if layout in ("straight", "curve"):
            road_map = _open_road(rng, config, layout)
        else:
            road_map = _intersection(rng, config, layout)
        if layout == "straight" or _body_fits(road_map):
            return road_map
    raise RuntimeError(
        f"no layout out of {MAX_LAYOUT_TRIES} tries lets the ego follow its route on the road; "
        "widen SyntheticConfig.lane_width or shoulder_width, or raise curve_radius"
    )


def _body_fits(road_map: RoadMap, ahead: float = 75.0) -> bool:
    """Whether the ego's box, following the route centreline for ``ahead`` metres, stays on the road."""
    s = road_map.ego_s + np.arange(-2.0, ahead, 1.0)
    xy, heading = road_map.route.at(s)
    c, n = np.cos(heading)[:, None], np.sin(heading)[:, None]
    along = EGO_REAR_TO_CENTER + EGO_LENGTH * np.array([0.5, -0.5, -0.5, 0.5])
    across = EGO_WIDTH * np.array([0.5, 0.5, -0.5, -0.5])
    corners = np.stack([xy[:, :1] + along * c - across * n, xy[:, 1:] + along * n + across * c], axis=-1)
    return bool(points_in_any(corners.reshape(-1, 2), road_map.drivable_polygons(), boundary=False).all())


# ---------------------------------------------------------------------------- open roads
def _open_road(rng, config, layout: str) -> RoadMap:
    speed_limit = float(rng.uniform(*config.open_road_speed))
    pieces: list[tuple[float, float]]
    if layout == "straight":
        pieces = [(ROAD_BEHIND + ROAD_AHEAD, 0.0)]
    else:
        radius = math.exp(rng.uniform(math.log(config.curve_radius[0]), math.log(config.curve_radius[1])))
        angle = math.radians(rng.uniform(*config.curve_angle_deg))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        start = ROAD_BEHIND + float(rng.uniform(*config.curve_start))
        arc = radius * angle
        pieces = [
            (start, 0.0),
            (arc, sign / radius),
            (max(ROAD_BEHIND + ROAD_AHEAD - start - arc, 60.0), 0.0),
        ]
    reference = Path.build((-ROAD_BEHIND, 0.0, 0.0), pieces)
    forward = 1 + _lanes(rng, config.lane_count_weights)
    backward = _lanes(rng, config.oncoming_lane_weights)
    road = _road(rng, config, reference, forward, backward, speed_limit)
    index = int(rng.integers(forward))
    route = road.lane(1, index)
    ego_s = route.project(np.array([0.0, road.lane_offset(1, index)]))
    return RoadMap(
        layout=layout,
        maneuver="straight",
        roads=[road],
        route=route,
        route_roads=[(0.0, route.length, road, 1, road.lane_offset(1, index))],
        ego_s=ego_s,
        speed_limit=speed_limit,
        urban=bool(rng.random() < 0.3),
        on_route={(id(road), 1)},
    )


# ---------------------------------------------------------------------------- intersections
def _turn_path(start: np.ndarray, heading: float, end: np.ndarray, turn: int) -> Path:
    """Quarter turn (``turn`` +1 left, -1 right) from ``start`` to ``end``: a straight then an arc
    or an arc then a straight, tangent at both ends, radius as large as the geometry allows."""
    c, s = math.cos(heading), math.sin(heading)
    dx = (end[0] - start[0]) * c + (end[1] - start[1]) * s
    dy = abs(-(end[0] - start[0]) * s + (end[1] - start[1]) * c)
    radius = min(dx, dy)
    pieces = [(dx - radius, 0.0), (radius * math.pi / 2, turn / radius), (dy - radius, 0.0)]
    return Path.build((float(start[0]), float(start[1]), heading), pieces)


def _arc_points(center, radius: float, start_angle: float, end_angle: float) -> np.ndarray:
    delta = (end_angle - start_angle + math.pi) % (2 * math.pi) - math.pi
    steps = max(2, math.ceil(abs(delta) / ARC_STEP) + 1)
    angles = start_angle + delta * np.linspace(0.0, 1.0, steps)
    return np.stack([center[0] + radius * np.cos(angles), center[1] + radius * np.sin(angles)], axis=1)


def _junction_outline(arms: set, box: tuple[float, float, float, float], fillet: float):
    """Outline (counter-clockwise) and kerb polylines of a junction with rounded corners."""
    xmin, xmax, ymin, ymax = box
    ext = {
        "W": xmin - fillet if "W" in arms else xmin,
        "E": xmax + fillet if "E" in arms else xmax,
        "S": ymin - fillet if "S" in arms else ymin,
        "N": ymax + fillet if "N" in arms else ymax,
    }
    # Corners in counter-clockwise order: (x-side arm, y-side arm, box corner, enters from x-side).
    corners = [("W", "S", (xmin, ymin), True), ("E", "S", (xmax, ymin), False)]
    corners += [("E", "N", (xmax, ymax), True), ("W", "N", (xmin, ymax), False)]
    pieces, kerbs = [], []
    for x_arm, y_arm, (bx, by), from_x_side in corners:
        ex, ey = ext[x_arm], ext[y_arm]
        if x_arm in arms and y_arm in arms:
            first, second = ((ex, by), (bx, ey)) if from_x_side else ((bx, ey), (ex, by))
            arc = _arc_points(
                (ex, ey),
                fillet,
                math.atan2(first[1] - ey, first[0] - ex),
                math.atan2(second[1] - ey, second[0] - ex),
            )
            pieces.append(arc)
            kerbs.append(arc)
        else:
            pieces.append(np.array([[ex, ey]]))
    # A side whose arm is missing is a straight kerb between its two corners.
    sides = ["S", "E", "N", "W"]  # side after corner k (SW->SE is S, SE->NE is E, ...)
    for k, side in enumerate(sides):
        if side not in arms:
            kerbs.append(np.stack([pieces[k][-1], pieces[(k + 1) % 4][0]]))
    return np.concatenate(pieces), kerbs


def _intersection(rng, config, layout: str) -> RoadMap:
    speed_limit = float(rng.uniform(*config.urban_speed))
    if layout == "four_way":
        arms = {"W", "E", "N", "S"}
    else:
        arms = [{"W", "N", "S"}, {"W", "E", "N"}, {"W", "E", "S"}][int(rng.choice(3, p=[0.5, 0.25, 0.25]))]
    choices = [m for m, arm in (("left", "N"), ("straight", "E"), ("right", "S")) if arm in arms]
    maneuver = choices[int(rng.integers(len(choices)))]
    counterfactual = bool(rng.random() < config.counterfactual_prob)
    near = bool(rng.random() < config.near_junction_prob)

    n_f = 1 + _lanes(rng, config.lane_count_weights)  # ego direction
    n_b = 1 + _lanes(rng, config.lane_count_weights[:2])  # oncoming
    n_up = 1 + _lanes(rng, config.lane_count_weights[:2])  # crossing road, travelling +y (on its +x side)
    n_down = 1 + _lanes(rng, config.lane_count_weights[:2])  # crossing road, travelling -y
    width = float(rng.uniform(*config.lane_width))
    cross_width = float(rng.uniform(*config.lane_width))
    sh_r, sh_l, sh_c = _shoulder(rng, config), _shoulder(rng, config), _shoulder(rng, config)
    fillet = float(rng.uniform(*config.fillet_radius))
    xmin, xmax = -(n_down * cross_width + sh_c), n_up * cross_width + sh_c
    ymin, ymax = -(n_f * width + sh_r), n_b * width + sh_l
    outline, kerbs = _junction_outline(arms, (xmin, xmax, ymin, ymax), fillet)
    ext_w, ext_e, ext_n, ext_s = xmin - fillet, xmax + fillet, ymax + fillet, ymin - fillet

    def road(start, heading, forward, backward, lane_width, right, left):
        reference = Path.build((start[0], start[1], heading), [(ARM_LENGTH, 0.0)])
        return Road(reference, forward, backward, lane_width, right, left, speed_limit)

    roads = {"W": road((ext_w - ARM_LENGTH, 0.0), 0.0, n_f, n_b, width, sh_r, sh_l)}
    if "E" in arms:
        roads["E"] = road((ext_e, 0.0), 0.0, n_f, n_b, width, sh_r, sh_l)
    if "N" in arms:
        roads["N"] = road((0.0, ext_n), math.pi / 2, n_up, n_down, cross_width, sh_c, sh_c)
    if "S" in arms:
        roads["S"] = road((0.0, ext_s), -math.pi / 2, n_down, n_up, cross_width, sh_c, sh_c)

    # Left turns leave from the innermost lane into the innermost lane, right turns from the
    # outermost into the outermost: the lane the ego is in is part of what the image shows.
    if maneuver == "left":
        lane_in = 0
    elif maneuver == "right":
        lane_in = n_f - 1
    else:
        lane_in = int(rng.integers(n_f))

    crosswalks = bool(rng.random() < config.crosswalk_prob)
    stop_back = 4.0 if crosswalks else 0.5
    front_gap = float(rng.uniform(*(config.near_junction_distance if near else config.junction_distance)))

    # Signal head over the middle of the approach lanes on the far side of the junction, on a
    # mast arm from a pole standing off the road (beyond the far right kerb, which is
    # non-drivable whichever arms exist); without an arm ahead it stands on the far kerb.
    if "E" in arms:
        light = (ext_e + 1.0, -0.5 * n_f * width)
        pole = (ext_e + 0.5, ymin - 1.0)
    else:
        light = pole = (xmax + 1.5, -0.5 * n_f * width)
    junction = Junction(outline, kerbs, roads, stop_back, crosswalks, light, pole)

    def branch(choice: str) -> RoadMap:
        """The road map whose route takes ``choice`` from the ego's lane ``lane_in``."""
        exit_arm = {"left": "N", "straight": "E", "right": "S"}[choice]
        approach, target = roads["W"], roads[exit_arm]
        lane_out = {"left": 0, "straight": lane_in, "right": target.forward_lanes - 1}[choice]
        approach_lane = approach.lane(1, lane_in)
        exit_lane = target.lane(1, lane_out)
        start, end = approach_lane.points[-1], exit_lane.points[0]
        if choice == "straight":
            connector = Path(np.stack([start, end]), np.zeros(2))
        else:
            connector = _turn_path(start, 0.0, end, 1 if choice == "left" else -1)
        route = concat_paths([approach_lane, connector, exit_lane])
        s_in = approach_lane.length
        s_out = s_in + connector.length
        stop_s = s_in - stop_back
        segments = [
            (0.0, s_in, approach, 1, approach.lane_offset(1, lane_in)),
            (s_in, s_out, None, 1, 0.0),
            (s_out, route.length, target, 1, target.lane_offset(1, lane_out)),
        ]
        return RoadMap(
            layout=layout,
            maneuver=choice,
            roads=list(roads.values()),
            route=route,
            route_roads=segments,
            ego_s=stop_s - front_gap - EGO_FRONT,
            speed_limit=speed_limit,
            urban=True,
            junction=junction,
            connector=connector,
            connector_width=min(width, cross_width),
            stop_s=stop_s,
            junction_span=(s_in, s_out),
            on_route={(id(approach), 1), (id(target), 1)},
        )

    road_map = branch(maneuver)
    if counterfactual and road_map.ego_s < road_map.junction_span[0]:
        # Branches reachable from the ego's lane: left from the innermost, right from the
        # outermost, straight on from any. The approach lane, and so the ego's pose, is shared.
        reachable = {"left": lane_in == 0, "straight": True, "right": lane_in == n_f - 1}
        for choice in choices:
            if choice != maneuver and reachable[choice]:
                alternative = branch(choice)
                if _body_fits(alternative):
                    road_map.alternatives[choice] = alternative
    return road_map


def route_segment(road_map: RoadMap, s: float):
    """The ``(s0, s1, road, direction, offset)`` route segment containing arc length ``s``."""
    for segment in road_map.route_roads:
        if segment[0] <= s <= segment[1]:
            return segment
    return road_map.route_roads[-1] if s > 0 else road_map.route_roads[0]
