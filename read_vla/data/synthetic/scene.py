"""One synthetic scene as a schema row: the expert, the agents, the map, the rasters and the image."""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import replace
from functools import lru_cache

import numpy as np

from read_vla.conventions import NUM_POSES, POSE_DT

from .config import SyntheticConfig
from .expert import SIM_DT, history_arc_lengths
from .paths import poses_to_frame, rasterize_polygons_fast, strip_polygon, to_frame
from .render import Renderer
from .scenery import build_view
from .topdown import render_top_down
from .world import World, sample_world

ROUTE_BEHIND = 30.0  # metres of route kept behind the ego
ROUTE_AHEAD = 150.0  # and ahead of it
HISTORY_LAGS = np.array([1.5, 1.0, 0.5])  # seconds before t = 0 of the history poses
RED_ZONE_DEPTH = 3.0  # metres a red light's stop zone reaches past the stop line

TURN_COMMANDS = {"left": "turn left", "straight": "go straight", "right": "turn right"}


@lru_cache(maxsize=8)
def _renderer(config: SyntheticConfig) -> Renderer:
    return Renderer(config.camera, config.supersample)


def _command(world: World, config: SyntheticConfig, rng: np.random.Generator) -> str:
    """The navigation command: the route's branch at intersections; NAVSIM's rule elsewhere.

    NAVSIM (OpenScene's ``get_driving_command``) takes the route centreline point
    ``command_distance`` metres ahead and calls it a turn when its lateral offset in the
    current frame reaches ``command_lateral_threshold``.
    """
    road_map = world.road_map
    if road_map.junction is not None:
        command = TURN_COMMANDS[road_map.maneuver]
    else:
        s0 = world.s[0]
        xy, heading = road_map.route.at(np.array([s0, s0 + config.command_distance]))
        lateral = to_frame(xy[1], (xy[0, 0], xy[0, 1], heading[0]))[1]
        if lateral >= config.command_lateral_threshold:
            command = "turn left"
        elif lateral <= -config.command_lateral_threshold:
            command = "turn right"
        else:
            command = "go straight"
    if rng.random() < config.unknown_command_prob:
        command = "unknown"
    return command


def _red_zone(world: World) -> np.ndarray:
    """The stop zone of the approach's red light: its lanes from the stop line into the junction."""
    junction = world.road_map.junction
    arm = junction.arms["W"]
    line = arm.reference.length - junction.stop_back
    xy, heading = arm.reference.at(np.array([line, line + RED_ZONE_DEPTH]))
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    outer = xy - arm.forward_lanes * arm.lane_width * normal
    return np.stack([outer[0], outer[1], xy[1], xy[0]])


def _lane_rows(road_map, local) -> list[dict]:
    """Every lane of the map (and the junction's connector on the route), in the frame ``local`` maps to."""
    lanes = []
    for road in road_map.roads:
        on_route = {direction for key, direction in road_map.on_route if key == id(road)}
        for direction, _, centreline in road.lanes():
            lanes.append(
                {
                    "centerline": local(centreline.points),
                    "polygon": local(strip_polygon(centreline, road.lane_width / 2, -road.lane_width / 2)),
                    "on_route": direction in on_route,
                    "speed_limit": float(road.speed_limit),
                }
            )
    if road_map.connector is not None:
        width = road_map.connector_width
        lanes.append(
            {
                "centerline": local(road_map.connector.points),
                "polygon": local(strip_polygon(road_map.connector, width / 2, -width / 2)),
                "on_route": True,
                "speed_limit": float(road_map.speed_limit),
            }
        )
    return lanes


def world_to_row(world: World, config: SyntheticConfig, token: str) -> dict:
    """The schema row of ``world`` (without the image), everything in the ego frame."""
    road_map = world.road_map
    route = road_map.route
    s0, v0, a0 = float(world.s[0]), float(world.v[0]), float(world.a[0])
    xy0, h0 = route.at(np.array([s0]))
    pose = (float(xy0[0, 0]), float(xy0[0, 1]), float(h0[0]))
    steps = np.round(POSE_DT * np.arange(1, NUM_POSES + 1) / SIM_DT).astype(int)

    def poses(s: np.ndarray) -> np.ndarray:
        xy, heading = route.at(s)
        return poses_to_frame(np.concatenate([xy, heading[:, None]], axis=1), pose).astype(np.float32)

    def local(points: np.ndarray) -> np.ndarray:
        return to_frame(points, pose).astype(np.float32)

    trajectory = poses(world.s[steps])
    history = poses(history_arc_lengths(s0, v0, a0, HISTORY_LAGS))
    kappa = float(route.curvature(np.array([s0]))[0])

    slice_times = np.concatenate([[0.0], POSE_DT * np.arange(1, NUM_POSES + 1)])
    boxes = np.zeros((len(world.agents), NUM_POSES + 1, 5), dtype=np.float32)
    velocity = np.zeros((len(world.agents), 2), dtype=np.float32)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    for index, agent in enumerate(world.agents):
        map_boxes = agent.boxes(slice_times)
        boxes[index] = np.concatenate([poses_to_frame(map_boxes[:, :3], pose), map_boxes[:, 3:]], axis=1)
        vx, vy = agent.velocity()
        velocity[index] = (c * vx + s * vy, -s * vx + c * vy)

    drivable = [local(p) for p in road_map.drivable_polygons()]
    lanes = _lane_rows(road_map, local)
    junction = road_map.junction
    route_section = route.section(max(0.0, s0 - ROUTE_BEHIND), s0 + ROUTE_AHEAD)
    return {
        "token": token,
        "command": "",  # filled by make_scene, which owns the generator
        "instruction": "",
        "prompt": "",
        "ego_velocity": np.array([v0, 0.0], dtype=np.float32),
        "ego_acceleration": np.array([a0, v0 * v0 * kappa], dtype=np.float32),
        "trajectory": trajectory,
        "agents": {
            "boxes": boxes,
            "valid": np.ones(boxes.shape[:2], dtype=bool),
            "type": [agent.kind for agent in world.agents],
            "velocity": velocity,
        },
        "non_drivable": ~rasterize_polygons_fast(drivable, config.grid),
        "route": local(route_section.points),
        "drivable_area": drivable,
        "lanes": lanes,
        "intersections": [] if junction is None else [local(junction.outline)],
        "red_lights": [local(_red_zone(world))] if world.red_light else [],
        "ego_history": history,
        "has_history": True,
        "log_name": token,
        "timestamp": 0,
        "source": "synthetic",
        "group_id": "",
    }


def make_scene(seed: int, config: SyntheticConfig | None = None) -> dict:
    """One synthetic scene as a schema row (``read_vla.data.schema``), ``image`` a PIL image.

    Deterministic: the same ``seed`` and ``config`` give the same row and image bytes. Only
    ``numpy.random.default_rng(seed)`` is drawn from. This is the first row of
    :func:`make_scene_group` (the branch the route takes).

    Args:
        seed: a non-negative integer.
        config: what to sample; ``SyntheticConfig()`` when ``None``.
    """
    return make_scene_group(seed, config)[0]


def make_scene_group(seed: int, config: SyntheticConfig | None = None) -> list[dict]:
    """The rows of one sampled scene: one, or one per reachable branch for a counterfactual group.

    A counterfactual group (``config.counterfactual_prob`` of intersection scenes with more
    than one branch reachable from the ego's lane) shares the image, the ego state, the
    agents and the map; each member has its branch's command, route and expert trajectory,
    and every member carries ``group_id = "synthetic-<seed>"``. The first row is the branch
    the scene was sampled with (token ``synthetic-<seed>``), the others follow in the order
    left, straight, right (token ``synthetic-<seed>-<branch>``). A single scene has
    ``group_id = ""``.

    Args:
        seed: a non-negative integer.
        config: what to sample; ``SyntheticConfig()`` when ``None``.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    config = config or SyntheticConfig()
    rng = np.random.default_rng(int(seed))
    world = sample_world(rng, config)
    token = f"synthetic-{int(seed)}"
    row = world_to_row(world, config, token=token)
    command = _command(world, config, rng)
    if config.image == "bev":
        image = render_top_down(row, config.grid, config.bev_pixels_per_metre)
    else:
        image = _renderer(config).render(build_view(world, rng))
    if not world.branches:
        row["command"] = command
        return [{"token": row.pop("token"), "image": image, **row}]
    # Every member names its branch: an "unknown" command would make two members alike.
    row["command"] = TURN_COMMANDS[world.road_map.maneuver]
    rows = [row]
    for road_map, s, v, a in world.branches:
        branch = replace(world, road_map=road_map, s=s, v=v, a=a, branches=[])
        other = world_to_row(branch, config, token=f"{token}-{road_map.maneuver}")
        other["command"] = TURN_COMMANDS[road_map.maneuver]
        rows.append(other)
    out = []
    for member in rows:
        member["group_id"] = token
        out.append({"token": member.pop("token"), "image": image, **member})
    return out


def iter_scenes(seeds: Iterable[int], config: SyntheticConfig | None = None) -> Iterator[dict]:
    """Scenes for each seed in ``seeds`` (e.g. ``range(1000)``), generated lazily."""
    config = config or SyntheticConfig()
    for seed in seeds:
        yield make_scene(seed, config)


def iter_scene_groups(seeds: Iterable[int], config: SyntheticConfig | None = None) -> Iterator[dict]:
    """Every row of :func:`make_scene_group` for each seed in ``seeds``, generated lazily."""
    config = config or SyntheticConfig()
    for seed in seeds:
        yield from make_scene_group(seed, config)
