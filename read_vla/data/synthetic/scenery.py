"""What the camera sees of a world: road surfaces, kerbs, markings, traffic, signals, scenery.

Builds a :class:`~.render.View` in the ego frame from a sampled :class:`~.world.World`,
with per-scene lighting and colour variation drawn from the scene's generator.
"""

from __future__ import annotations

import math

import numpy as np

from .agents import Agent
from .paths import Path, box_corners, points_in_any, strip_polygon, to_frame
from .render import Solid, View
from .roads import Road
from .world import World

KERB_WIDTH = 0.25
LINE_WIDTH = 0.15
VIEW_BEHIND = 15.0  # metres of markings drawn behind the ego
VIEW_AHEAD = 110.0  # and ahead of it

WINDOW = np.array([45.0, 55.0, 65.0])
UNDERBODY = (25, 25, 28)
SKIN = ((230, 190, 160), (200, 150, 110), (140, 95, 65), (90, 60, 40))


def _jitter(rng, colour, spread: float = 8.0):
    return tuple(
        int(c) for c in np.clip(np.asarray(colour, dtype=np.float64) + rng.normal(0.0, spread, 3), 0, 255)
    )


def _style(rng, urban: bool) -> dict:
    overcast = rng.random() < 0.25
    elevation = math.radians(rng.uniform(15.0, 70.0))
    azimuth = rng.uniform(0.0, 2 * math.pi)
    sun = (
        math.cos(elevation) * math.cos(azimuth),
        math.cos(elevation) * math.sin(azimuth),
        math.sin(elevation),
    )
    if overcast:
        grey = rng.uniform(165, 205)
        zenith, horizon = _jitter(rng, (grey - 15,) * 3, 4), _jitter(rng, (grey + 15,) * 3, 4)
    else:
        zenith = (int(rng.uniform(80, 130)), int(rng.uniform(135, 180)), int(rng.uniform(205, 245)))
        horizon = (int(rng.uniform(185, 225)), int(rng.uniform(200, 230)), int(rng.uniform(215, 240)))
    if urban:
        ground = _jitter(rng, (rng.uniform(125, 160),) * 3, 5)
    elif rng.random() < 0.7:
        ground = (int(rng.uniform(65, 100)), int(rng.uniform(95, 130)), int(rng.uniform(45, 75)))
    else:
        ground = (int(rng.uniform(140, 165)), int(rng.uniform(125, 145)), int(rng.uniform(90, 110)))
    asphalt = rng.uniform(65, 105)
    gain = rng.uniform(0.85, 1.12)
    return {
        "sun": sun,
        "ambient": float(rng.uniform(0.62, 0.75) if overcast else rng.uniform(0.35, 0.55)),
        "zenith": zenith,
        "horizon": horizon,
        "ground": ground,
        "asphalt": _jitter(rng, (asphalt, asphalt, asphalt + 3), 3),
        "kerb": _jitter(rng, (185, 185, 180), 10),
        "white": _jitter(rng, (235, 235, 230), 6),
        "yellow": _jitter(rng, (225, 180, 50), 8),
        "us_style": bool(rng.random() < 0.5),
        "exposure": tuple(float(gain * (1 + rng.normal(0.0, 0.025))) for _ in range(3)),
    }


def _path_from_points(points: np.ndarray) -> Path:
    direction = np.gradient(points, axis=0)
    return Path(points, np.arctan2(direction[:, 1], direction[:, 0]))


def _visible_section(path: Path, ego_xy: np.ndarray) -> Path | None:
    s = path.project(ego_xy)
    low, high = max(0.0, s - VIEW_BEHIND), min(path.length, s + VIEW_AHEAD)
    if high - low < 1.0:
        return None
    return path.section(low, high)


def _dashes(
    path: Path, ego_xy: np.ndarray, width: float, dash: float, gap: float, phase: float
) -> np.ndarray:
    """``(Q, 4, 2)`` quads of a dashed line along ``path`` near the ego."""
    s = path.project(ego_xy)
    period = dash + gap
    first = math.floor((max(0.0, s - VIEW_BEHIND) - phase) / period) * period + phase
    starts = np.arange(first, min(path.length, s + VIEW_AHEAD), period)
    starts = starts[starts >= 0.0]
    if len(starts) == 0:
        return np.zeros((0, 4, 2))
    ends = np.minimum(starts + dash, path.length)
    a, ha = path.at(starts)
    b, hb = path.at(ends)
    na = 0.5 * width * np.stack([-np.sin(ha), np.cos(ha)], axis=1)
    nb = 0.5 * width * np.stack([-np.sin(hb), np.cos(hb)], axis=1)
    return np.stack([a - na, b - nb, b + nb, a + na], axis=1)


def _road_markings(road: Road, ego_xy: np.ndarray, style: dict, rng, solids: list, dashed: list) -> None:
    """Centre line, lane dividers and edge lines of one road (map frame)."""
    white, yellow = style["white"], style["yellow"]
    w = road.lane_width
    gap = float(rng.uniform(5.0, 9.0))
    phase = float(rng.uniform(0.0, 8.0))
    lines = []  # (offset, dashed, colour)
    if road.backward_lanes:
        if style["us_style"]:
            lines += [(0.12, False, yellow), (-0.12, False, yellow)]
        else:
            lines.append((0.0, True, white))
    elif road.shoulder_left >= 0.3:
        lines.append((0.0, False, yellow if style["us_style"] else white))
    lines += [(-k * w, True, white) for k in range(1, road.forward_lanes)]
    lines += [(k * w, True, white) for k in range(1, road.backward_lanes)]
    if road.shoulder_right >= 0.3:
        lines.append((-road.forward_lanes * w, False, white))
    if road.backward_lanes and road.shoulder_left >= 0.3:
        lines.append((road.backward_lanes * w, False, white))
    for offset, is_dashed, colour in lines:
        path = road.reference.offset(offset)
        if is_dashed:
            dashed.append((_dashes(path, ego_xy, LINE_WIDTH, 3.0, gap, phase), colour))
        else:
            section = _visible_section(path, ego_xy)
            if section is not None:
                solids.append((strip_polygon(section, LINE_WIDTH / 2, -LINE_WIDTH / 2), colour))


def _kerbs(world: World, sections: list[Path]) -> list[np.ndarray]:
    """Kerb strips just outside the drivable area (map frame)."""
    strips = []
    for road, section in zip(world.road_map.roads, sections):
        strips.append(strip_polygon(section, road.right_edge, road.right_edge - KERB_WIDTH))
        strips.append(strip_polygon(section, road.left_edge + KERB_WIDTH, road.left_edge))
    junction = world.road_map.junction
    if junction is not None:
        for kerb in junction.kerbs:
            strips.append(strip_polygon(_path_from_points(kerb), 0.0, -KERB_WIDTH))
    return strips


def _junction_paint(world: World, style: dict) -> list[np.ndarray]:
    """Stop lines across every arm's incoming lanes (map frame quads)."""
    junction = world.road_map.junction
    quads = []
    for name, arm in junction.arms.items():
        if name == "W":
            at, lanes, sign = arm.reference.length - junction.stop_back, arm.forward_lanes, -1.0
            s0, s1 = at - 0.4, at
        else:
            at, lanes, sign = junction.stop_back, arm.backward_lanes, 1.0
            s0, s1 = at, at + 0.4
        xy, heading = arm.reference.at(np.array([s0, s1]))
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        inner, outer = xy, xy + sign * lanes * arm.lane_width * normal
        quads.append(np.stack([inner[0], inner[1], outer[1], outer[0]]))
    return quads


def _crosswalk_quads(world: World) -> list[np.ndarray]:
    quads = []
    for crosswalk in world.crosswalks:
        along = np.array([math.cos(crosswalk.heading), math.sin(crosswalk.heading)])  # the crossing line
        across = np.array([-along[1], along[0]])  # the road's direction
        half = crosswalk.length / 2
        for t in np.arange(-half + 0.4, half - 0.3, 1.0):
            c = crosswalk.center + (t + 0.25) * along
            d, e = 0.25 * along, 0.5 * crosswalk.width * across
            quads.append(np.stack([c - d - e, c + d - e, c + d + e, c - d + e]))
    return quads


# ---------------------------------------------------------------------------- solids
def _mix(a, b, t: float):
    return tuple(
        int(x) for x in (1 - t) * np.asarray(a, dtype=np.float64) + t * np.asarray(b, dtype=np.float64)
    )


def _offset_box(box, forward: float, left: float, length: float, width: float):
    x, y, h = box[0], box[1], box[2]
    return (
        x + forward * math.cos(h) - left * math.sin(h),
        y + forward * math.sin(h) + left * math.cos(h),
        h,
        length,
        width,
    )


def _vehicle_solids(agent: Agent, box, lights: str) -> list[Solid]:
    """Underbody, body, cabin or cargo box, windows and lamps of a vehicle (layers bottom up)."""
    L, W, H = agent.length, agent.width, agent.height
    colour = agent.colour
    out = [Solid(_offset_box(box, 0.0, 0.0, 0.92 * L, 0.94 * W), 0.0, 0.32, UNDERBODY)]
    if agent.shape in ("car", "suv"):
        body_top = 0.3 + 0.5 * (H - 0.3)
        cabin = 0.55 if agent.shape == "car" else 0.72
        out.append(Solid(box, 0.3, body_top, colour, layer=1))
        glass = _mix(colour, WINDOW, 0.7)
        out.append(Solid(_offset_box(box, -0.06 * L, 0.0, cabin * L, 0.88 * W), body_top, H, glass, layer=2))
        light_z = (0.55, min(0.8, body_top))
    elif agent.shape == "van":
        out.append(Solid(box, 0.3, 0.6 * H, colour, layer=1))
        upper = _offset_box(box, -0.04 * L, 0.0, 0.9 * L, 0.95 * W)
        out.append(Solid(upper, 0.6 * H, H, _mix(colour, WINDOW, 0.4), layer=2))
        light_z = (0.6, 0.85)
    elif agent.shape == "truck":
        cab = 2.3
        # Cab and cargo box stand side by side: one layer, drawn far to near.
        out.append(Solid(_offset_box(box, L / 2 - cab / 2, 0.0, cab, W), 0.32, 0.8 * H, colour, layer=1))
        cargo = _offset_box(box, -cab / 2 - 0.1, 0.0, L - cab - 0.2, W)
        out.append(Solid(cargo, 0.6, H, _mix(colour, (230, 230, 225), 0.75), layer=1))
        windscreen = _offset_box(box, L / 2 + 0.01, 0.0, 0.04, W - 0.3)
        out.append(Solid(windscreen, 0.55 * H, 0.75 * H, tuple(int(c) for c in WINDOW), layer=2, mount=0.0))
        light_z = (0.7, 1.0)
    else:  # bus
        out.append(Solid(box, 0.32, H, colour, layer=1))
        band = _offset_box(box, 0.0, 0.0, L - 0.6, W + 0.03)
        out.append(Solid(band, 0.5 * H, 0.82 * H, tuple(int(c) for c in WINDOW), layer=2))
        light_z = (0.7, 1.0)
    lit = {"brake": (255, 35, 30), "hazard": (255, 160, 20)}.get(lights)
    tail = lit or (110, 25, 25)
    front = lit if lights == "hazard" else (235, 235, 215)
    for side in (-1.0, 1.0):
        lamp = _offset_box(box, -L / 2 - 0.02, side * (W / 2 - 0.22), 0.06, 0.32)
        out.append(
            Solid(lamp, light_z[0], light_z[1], tail, emissive=lit is not None, layer=3, mount=math.pi)
        )
        head = _offset_box(box, L / 2 + 0.02, side * (W / 2 - 0.25), 0.06, 0.32)
        out.append(
            Solid(head, light_z[0], light_z[1], front, emissive=lights == "hazard", layer=3, mount=0.0)
        )
    return out


def _person_solids(agent: Agent, box, rng) -> list[Solid]:
    H = agent.height
    skin = SKIN[int(rng.integers(len(SKIN)))]
    if agent.kind == "bicycle":
        frame = Solid(_offset_box(box, 0.0, 0.0, agent.length, 0.12), 0.05, 0.95, (35, 35, 40))
        torso = Solid(_offset_box(box, -0.1, 0.0, 0.42, 0.45), 0.95, H - 0.25, agent.colour, layer=1)
        head = Solid(_offset_box(box, 0.0, 0.0, 0.22, 0.2), H - 0.25, H, skin, layer=2)
        return [frame, torso, head]
    legs = Solid(
        _offset_box(box, 0.0, 0.0, 0.8 * agent.length, 0.7 * agent.width), 0.0, 0.47 * H, (40, 45, 60)
    )
    torso = Solid(
        _offset_box(box, 0.0, 0.0, agent.length * 0.9, agent.width), 0.47 * H, 0.86 * H, agent.colour
    )
    head = Solid(_offset_box(box, 0.0, 0.0, 0.22, 0.2), 0.86 * H, H, skin)
    return [legs, torso, head]


def _static_solids(agent: Agent, box) -> list[Solid]:
    if agent.shape == "cone":
        base = Solid(box, 0.0, 0.05, (200, 90, 20))
        body = Solid(_offset_box(box, 0.0, 0.0, 0.26, 0.26), 0.05, agent.height, (240, 110, 25), layer=1)
        band = Solid(_offset_box(box, 0.0, 0.0, 0.28, 0.28), 0.35, 0.48, (240, 240, 240), layer=2)
        return [base, body, band]
    body = Solid(box, 0.0, agent.height, (215, 70, 30))
    band = Solid(
        _offset_box(box, 0.0, 0.0, agent.length + 0.02, agent.width + 0.02),
        0.55 * agent.height,
        0.8 * agent.height,
        (240, 240, 240),
        layer=1,
    )
    return [body, band]


def _signal_solids(world: World, pose) -> list[list[Solid]]:
    junction = world.road_map.junction
    heading = -pose[2]
    light = to_frame(np.array(junction.light_position), pose)
    pole = to_frame(np.array(junction.pole_position), pose)
    dark = (45, 45, 48)
    objects = [[Solid((pole[0], pole[1], heading, 0.2, 0.2), 0.0, 5.7, dark)]]
    span = float(np.hypot(*(light - pole)))
    if span > 0.5:
        mid = 0.5 * (light + pole)
        angle = math.atan2(light[1] - pole[1], light[0] - pole[0])
        objects[0].append(Solid((mid[0], mid[1], angle, span, 0.12), 5.5, 5.62, dark, layer=1))
    red = world.red_light
    head = [Solid((light[0], light[1], heading, 0.45, 0.55), 4.3, 5.6, (25, 25, 25))]
    for lit, z, on, off in (
        (red, 5.1, (255, 45, 40), (70, 20, 20)),
        (not red, 4.45, (60, 255, 120), (20, 60, 30)),
    ):
        lamp = (light[0] - 0.25 * math.cos(heading), light[1] - 0.25 * math.sin(heading), heading, 0.05, 0.42)
        # The lamps face the approach (the head's rear face, seen from the ego's side).
        head.append(Solid(lamp, z, z + 0.42, on if lit else off, emissive=lit, layer=1, mount=math.pi))
    objects.append(head)
    return objects


def _scenery(world: World, rng, pose, urban: bool, drivable_map: list[np.ndarray]) -> list[list[Solid]]:
    """Buildings beside urban roads, trees beside rural ones, never on the drivable area."""
    roads = world.road_map.roads
    ego_xy = world.road_map.route.at(np.array([world.s[0]]))[0][0]
    count = int(rng.integers(4, 12))
    which = rng.integers(len(roads), size=count)
    ahead = rng.uniform(-10.0, 100.0, count)
    side = np.where(rng.random(count) < 0.5, 1.0, -1.0)
    if urban:
        depth, length = rng.uniform(6.0, 14.0, count), rng.uniform(8.0, 20.0, count)
        height, gap = rng.uniform(5.0, 18.0, count), rng.uniform(4.0, 8.0, count)
        tone = rng.uniform(120.0, 200.0, count)[:, None] * np.stack(
            [np.ones(count), rng.uniform(0.8, 1.0, count), rng.uniform(0.7, 0.95, count)], axis=1
        )
    else:
        depth = length = rng.uniform(2.0, 4.0, count)
        height, gap = rng.uniform(4.0, 8.0, count), rng.uniform(3.0, 12.0, count)
        tone = np.tile([50.0, 95.0, 45.0], (count, 1))
    colours = np.clip(tone + rng.normal(0.0, 6.0 if urban else 12.0, (count, 3)), 0, 255).astype(int)
    boxes = np.zeros((count, 5))
    for index, road in enumerate(roads):
        mine = which == index
        if not mine.any():
            continue
        s = np.clip(road.reference.project(ego_xy) + ahead[mine], 0.0, road.reference.length)
        xy, heading = road.reference.at(s)
        edge = np.where(side[mine] > 0, road.left_edge, road.right_edge)
        lateral = edge + side[mine] * (gap[mine] + depth[mine] / 2)
        boxes[mine, :2] = xy + lateral[:, None] * np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        boxes[mine, 2] = heading
    boxes[:, 3], boxes[:, 4] = length, depth
    points = np.concatenate([box_corners(boxes), boxes[:, None, :2]], axis=1)  # (count, 5, 2)
    clear = ~points_in_any(points.reshape(-1, 2), drivable_map, boundary=False).reshape(count, 5).any(axis=1)
    local = to_frame(boxes[:, :2], pose)
    objects = []
    for index in np.nonzero(clear)[0]:
        lbox = (float(local[index, 0]), float(local[index, 1]), float(boxes[index, 2] - pose[2]))
        lbox += (float(length[index]), float(depth[index]))
        colour = tuple(int(c) for c in colours[index])
        top = float(height[index])
        if urban:
            objects.append([Solid(lbox, 0.0, top, colour)])
        else:
            trunk = Solid(lbox[:3] + (0.35, 0.35), 0.0, 0.4 * top, (90, 65, 40))
            objects.append([trunk, Solid(lbox, 0.35 * top, top, colour, layer=1)])
    return objects


# ---------------------------------------------------------------------------- the view
def build_view(world: World, rng: np.random.Generator) -> View:
    """The camera's view of ``world`` (ego frame), with this scene's lighting and colours."""
    road_map = world.road_map
    ego_xy_arr, ego_heading = road_map.route.at(np.array([world.s[0]]))
    ego_xy = ego_xy_arr[0]
    pose = (float(ego_xy[0]), float(ego_xy[1]), float(ego_heading[0]))
    style = _style(rng, road_map.urban)

    def local(points):
        return to_frame(points, pose)

    sections = [_visible_section(road.reference, ego_xy) or road.reference for road in road_map.roads]
    polygons = [(local(p), style["kerb"]) for p in _kerbs(world, sections)]
    drivable = road_map.drivable_polygons()
    asphalt = style["asphalt"]
    for road, section in zip(road_map.roads, sections):
        polygons.append((local(strip_polygon(section, road.left_edge, road.right_edge)), asphalt))
    if road_map.junction is not None:
        polygons.append((local(road_map.junction.outline), asphalt))
    solid_lines, dashed = [], []
    for road in road_map.roads:
        _road_markings(road, ego_xy, style, rng, solid_lines, dashed)
    polygons += [(local(p), c) for p, c in solid_lines]
    quads = [(local(q), c) for q, c in dashed if len(q)]
    paint = _crosswalk_quads(world)
    if road_map.junction is not None:
        paint += _junction_paint(world, style)
    if paint:
        quads.append((local(np.stack(paint)), style["white"]))

    # Shadows fall away from the sun, darker than the road they lie on.
    shadow = tuple(int(0.55 * c) for c in asphalt)
    sun = style["sun"]
    reach = min(2.0, 0.6 / max(sun[2], 0.3))
    shift = -np.array(sun[:2]) / max(np.hypot(*sun[:2]), 1e-6) * reach
    objects: list[list[Solid]] = []
    shadows = []
    for index, agent in enumerate(world.agents):
        map_box = agent.boxes(np.zeros(1))[0]
        xy = local(map_box[:2])
        box = (float(xy[0]), float(xy[1]), float(map_box[2] - pose[2]), agent.length, agent.width)
        if agent.kind == "vehicle":
            lights = (
                "hazard"
                if index in world.hazard
                else ("brake" if agent.braking or agent.speed == 0 else "off")
            )
            if agent.speed == 0 and agent.role in ("parked",):
                lights = "off"
            objects.append(_vehicle_solids(agent, box, lights))
        elif agent.kind in ("pedestrian", "bicycle"):
            objects.append(_person_solids(agent, box, rng))
        else:
            objects.append(_static_solids(agent, box))
        if agent.kind != "static_object":
            footprint = [box[0] + shift[0], box[1] + shift[1], box[2], agent.length + 0.2, agent.width + 0.2]
            corners = box_corners(np.array(footprint))
            shadows.append(corners)
    if shadows:
        quads.append((np.stack(shadows), shadow))
    if road_map.junction is not None:
        objects += _signal_solids(world, pose)
    objects += _scenery(world, rng, pose, road_map.urban, drivable)
    return View(
        sky_zenith=style["zenith"],
        sky_horizon=style["horizon"],
        ground=style["ground"],
        polygons=polygons,
        quads=quads,
        objects=objects,
        sun=sun,
        ambient=style["ambient"],
        exposure=style["exposure"],
    )
