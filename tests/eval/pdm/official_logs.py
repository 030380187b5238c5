"""Real-format NAVSIM logs written from short JSON specs, through the NAVSIM sample's map.

The PDM cases in ``official/*.json`` are scored by the official navsim code
(``dev/pdm_official/score_official.py``) and by our port (``test_official_cases.py``) on
the same logs: this module writes them, for both, from each case file's ``log`` spec. It
needs only numpy, pyogrio and pyproj, so it runs in the devkits' environments as in ours.

A spec::

    {"name": str, "frames": int, "command": "left" | "forward" | "right",
     "route": [roadblock ids],
     "ego": MOTION,
     "agents": [{"token": str, "type": "vehicle" | "pedestrian" | ..., "size": [l, w, h],
                 "first": int, "last": int, **MOTION or "pose": [x, y, heading]}],
     "lights": [{"connector": fid, "red": [frame indices where red]}]}

``MOTION`` = ``{"path": [lane or lane-connector fids], "s0": metres along it, "v0": m/s,
"offset": metres to the left, "accel": [[duration_s, m/s^2], ...]}``; speed never drops
below 0. Frames are 0.5 s apart; every other frame field (cameras, lidar, calibration) is
copied from the sample log's frame of the same index, so camera files exist.
"""

from __future__ import annotations

import hashlib
import pickle
import warnings
from pathlib import Path

import numpy as np

SAMPLE_LOG = "2021.07.21.09.37.03_veh-49_00471_00652"
LOCATION = "us-nv-las-vegas-strip"
MAP_PATH = Path("maps") / LOCATION / "9.15.1915" / "map.gpkg"
FRAME_DT = 0.5  # s
START_US = 1_626_900_000_000_000
COMMANDS = {"left": [1, 0, 0, 0], "forward": [0, 1, 0, 0], "right": [0, 0, 1, 0], "unknown": [0, 0, 0, 1]}
_PATHS: dict[str, dict[int, np.ndarray]] = {}


def baseline_paths(root: Path) -> dict[int, np.ndarray]:
    """``{lane or connector fid: (P, 2) UTM centreline}`` of the sample's Las Vegas map."""
    key = str(Path(root).resolve())
    if key not in _PATHS:
        import pyogrio
        import pyproj
        import shapely

        path = Path(root) / MAP_PATH
        meta = pyogrio.raw.read(path, layer="meta")
        crs = dict(zip(*(list(c) for c in meta[3])))["projectedCoordSystem"]
        transform = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)
        info, _, wkb, values = pyogrio.raw.read(path, layer="baseline_paths", return_fids=True)
        columns = dict(zip(info["fields"], values))
        out = {}
        for geometry, lane, connector in zip(
            shapely.from_wkb(wkb), columns["lane_fid"], columns["lane_connector_fid"]
        ):
            lonlat = shapely.get_coordinates(geometry)
            x, y = transform.transform(lonlat[:, 0], lonlat[:, 1])
            fid = int(lane) if np.isfinite(lane) else int(connector)
            out[fid] = np.column_stack([x, y])
        _PATHS[key] = out
    return _PATHS[key]


def _polyline(root: Path, fids: list[int], offset: float) -> tuple[np.ndarray, np.ndarray]:
    paths = baseline_paths(root)
    points = paths[int(fids[0])]
    for fid in fids[1:]:
        piece = paths[int(fid)]
        points = np.concatenate([points, piece[1:] if np.hypot(*(piece[0] - points[-1])) < 0.05 else piece])
    keep = np.concatenate([[True], np.hypot(*np.diff(points, axis=0).T) > 1e-6])
    points = points[keep]
    d = np.diff(points, axis=0)
    headings = np.arctan2(d[:, 1], d[:, 0])
    normal = np.stack([-np.sin(headings), np.cos(headings)], axis=1)
    normal = np.concatenate([normal, normal[-1:]])
    points = points + offset * normal
    arcs = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    return points, arcs


def _profile(motion: dict, times: np.ndarray, dt: float = 0.005) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length, speed and acceleration at ``times`` of a piecewise-constant acceleration."""
    t_end = times[-1] + 1.0
    grid = np.arange(0.0, t_end + dt / 2, dt)
    accel = np.zeros_like(grid)
    start = 0.0
    for duration, value in motion.get("accel", []):
        accel[(grid >= start - 1e-9) & (grid < start + duration - 1e-9)] = value
        start += duration
    s, v = np.zeros_like(grid), np.zeros_like(grid)
    s[0], v[0] = motion.get("s0", 0.0), motion.get("v0", 0.0)
    actual = accel.copy()
    for k in range(1, len(grid)):
        v_next = v[k - 1] + accel[k - 1] * dt
        if v_next < 0.0:
            v_next = 0.0
            actual[k - 1] = -v[k - 1] / dt
        v[k] = v_next
        s[k] = s[k - 1] + 0.5 * (v[k - 1] + v[k]) * dt
    actual[v <= 0.0] = 0.0  # standing still
    index = np.round(times / dt).astype(int)
    return s[index], v[index], actual[index]


def _states(root: Path, motion: dict, times: np.ndarray) -> dict[str, np.ndarray]:
    """Global poses ``(F, 3)``, speeds, longitudinal accelerations and yaw rates at ``times``."""
    points, arcs = _polyline(root, motion["path"], motion.get("offset", 0.0))
    s, v, a = _profile(motion, times)
    x, y = np.interp(s, arcs, points[:, 0]), np.interp(s, arcs, points[:, 1])
    ahead = np.minimum(s + 0.5, arcs[-1])
    behind = np.maximum(s - 0.5, 0.0)
    hx = np.interp(ahead, arcs, points[:, 0]) - np.interp(behind, arcs, points[:, 0])
    hy = np.interp(ahead, arcs, points[:, 1]) - np.interp(behind, arcs, points[:, 1])
    heading = np.arctan2(hy, hx)
    # Curvature from the heading change over the same 1 m window.
    h2 = np.unwrap(
        np.stack(
            [
                _heading_at(points, arcs, np.maximum(s - 1.0, 0.0)),
                _heading_at(points, arcs, np.minimum(s + 1.0, arcs[-1])),
            ]
        ),
        axis=0,
    )
    curvature = (h2[1] - h2[0]) / 2.0
    return {"pose": np.stack([x, y, heading], axis=1), "v": v, "a": a, "yaw_rate": v * curvature}


def _heading_at(points: np.ndarray, arcs: np.ndarray, s: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(arcs, s, side="right") - 1, 0, len(points) - 2)
    d = points[i + 1] - points[i]
    return np.arctan2(d[:, 1], d[:, 0])


def _token(*parts) -> str:
    return hashlib.sha1("/".join(str(p) for p in parts).encode()).hexdigest()[:16]


def _rotation(heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def log_frames(spec: dict, root: Path) -> list[dict]:
    """The frame dicts of ``spec``'s log (``root`` = the NAVSIM sample: map, template log)."""
    root = Path(root)
    with warnings.catch_warnings():  # the sample was pickled under numpy 1 (numpy.core names)
        warnings.simplefilter("ignore", DeprecationWarning)
        template = pickle.loads((root / "navsim_logs" / "mini" / f"{SAMPLE_LOG}.pkl").read_bytes())
    name = spec["name"]
    count = int(spec["frames"])
    times = FRAME_DT * np.arange(count)
    ego = _states(root, spec["ego"], times)
    agents = []
    for agent in spec.get("agents", []):
        if "pose" in agent:
            pose = np.repeat(np.asarray(agent["pose"], dtype=np.float64)[None], count, axis=0)
            states = {"pose": pose, "v": np.zeros(count), "a": np.zeros(count), "yaw_rate": np.zeros(count)}
        else:
            states = _states(root, agent, times)
        agents.append((agent, states))
    log_name = f"2021.08.01.10.00.00_veh-49_{name}"
    frames = []
    for i in range(count):
        base = template[min(i, len(template) - 1)]
        x, y, heading = ego["pose"][i]
        token = _token(name, i)
        quaternion = np.array([np.cos(heading / 2), 0.0, 0.0, np.sin(heading / 2)])
        translation = np.array([x, y, 0.0])
        ego2global = np.eye(4)
        ego2global[:3, :3] = _rotation(heading)
        ego2global[:3, 3] = translation
        lidar2ego = np.asarray(base["lidar2ego"], dtype=np.float64)
        v, a = float(ego["v"][i]), float(ego["a"][i])
        yaw_rate = float(ego["yaw_rate"][i])
        can_bus = np.zeros(18)
        can_bus[:3] = translation
        can_bus[3:7] = quaternion
        can_bus[7:9] = [a, v * yaw_rate]
        can_bus[10] = v
        can_bus[15] = yaw_rate
        boxes, names, velocities, tracks = [], [], [], []
        to_ego = _rotation(-heading)[:2, :2]
        for agent, states in agents:
            if not agent.get("first", 0) <= i <= agent.get("last", count - 1):
                continue
            ax_, ay_, ah = states["pose"][i]
            offset = to_ego @ np.array([ax_ - x, ay_ - y])
            length, width, height = agent["size"]
            boxes.append([offset[0], offset[1], height / 2, length, width, height, ah - heading])
            speed = float(states["v"][i])
            velocity = to_ego @ (speed * np.array([np.cos(ah), np.sin(ah)]))
            velocities.append([velocity[0], velocity[1], 0.0])
            names.append(agent["type"])
            tracks.append(_token(name, agent["token"]))
        lights = [
            (int(light["connector"]), bool(i in light.get("red", []))) for light in spec.get("lights", [])
        ]
        frame = {
            "token": token,
            "frame_idx": i,
            "timestamp": START_US + int(round(1e6 * times[i])),
            "log_name": log_name,
            "log_token": _token(name, "log"),
            "scene_name": f"log-{name}-scene-0001",
            "scene_token": _token(name, "scene"),
            "map_location": LOCATION,
            "roadblock_ids": [str(r) for r in spec["route"]],
            "vehicle_name": "veh-49",
            "can_bus": can_bus,
            "lidar_path": base["lidar_path"],
            "lidar2ego_translation": np.asarray(base["lidar2ego_translation"]),
            "lidar2ego_rotation": list(base["lidar2ego_rotation"]),
            "ego2global_translation": translation,
            "ego2global_rotation": quaternion,
            "ego_dynamic_state": [v, 0.0, a, v * yaw_rate],
            "traffic_lights": lights,
            "driving_command": np.array(COMMANDS[spec.get("command", "forward")]),
            "cams": base["cams"],
            "sample_prev": _token(name, i - 1) if i > 0 else None,
            "sample_next": _token(name, i + 1) if i < count - 1 else None,
            "ego2global": ego2global,
            "lidar2ego": lidar2ego,
            "lidar2global": ego2global @ lidar2ego,
            "anns": {
                "gt_boxes": np.array(boxes, dtype=np.float64).reshape(-1, 7),
                "gt_names": np.array(names, dtype="<U32"),
                "gt_velocity_3d": np.array(velocities, dtype=np.float64).reshape(-1, 3),
                "instance_tokens": [_token(t, "instance") for t in tracks],
                "track_tokens": tracks,
            },
        }
        frames.append(frame)
    return frames


def write_log(spec: dict, root: Path, out_root: Path, split: str = "mini") -> Path:
    """Write ``spec``'s log as ``out_root/navsim_logs/<split>/<log name>.pkl``; returns the path."""
    frames = log_frames(spec, root)
    path = Path(out_root) / "navsim_logs" / split / f"{frames[0]['log_name']}.pkl"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(frames, protocol=4))
    return path


def plan_poses(frames: list[dict], current: int, plan: dict | list) -> np.ndarray:
    """``(8, 3)`` ego-frame poses of a case's plan: explicit poses, or ``{"logged": true}``."""
    if isinstance(plan, dict) and plan.get("logged"):
        origin = _pose(frames[current])
        future = np.stack([_pose(f) for f in frames[current + 1 : current + 9]])
        c, s = np.cos(origin[2]), np.sin(origin[2])
        d = future[:, :2] - origin[:2]
        rel = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
        h = (future[:, 2] - origin[2] + np.pi) % (2 * np.pi) - np.pi
        return np.column_stack([rel, h])
    return np.asarray(plan, dtype=np.float64).reshape(8, 3)


def _pose(frame: dict) -> np.ndarray:
    w, _, _, z = frame["ego2global_rotation"]
    return np.array(
        [frame["ego2global_translation"][0], frame["ego2global_translation"][1], 2 * np.arctan2(z, w)]
    )
