"""One NAVSIM scene as one row of the scene schema, in the current ego frame (rear axle).

As NAVSIM's ``Scene`` (``navsim/common/dataclasses.py``) reads a frame dict:
``ego_dynamic_state = [vx, vy, ax, ay]`` in the ego frame, ``driving_command`` a one-hot
in the order (left, forward, right, unknown), ``cams[CAM_F0].data_path`` relative to
``sensor_blobs/<split>``; the trajectory is the 8 future ego poses relative to the current
one (``Scene.get_future_trajectory``), the history the 3 frames before it.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from read_vla.conventions import COMMANDS, NUM_POSES
from read_vla.data.schema import NUM_AGENT_SLICES, NUM_HISTORY, scene_features, validate_row
from read_vla.field.grid import FieldGrid

from .agents import scene_agents
from .maps import DRIVABLE_LAYERS, NuPlanMap
from .pickles import NavsimDataError
from .route import route_centerline
from .scenes import global_ego_pose, to_ego_frame, to_ego_points, to_global_points

FRONT_CAMERA = "CAM_F0"


@dataclass(frozen=True)
class RowOptions:
    """How scenes become rows."""

    image_size: tuple[int, int] | None = (
        512,
        288,
    )  # (width, height) of the stored image; None = original file
    image_quality: int = 90  # JPEG quality of resized images
    map_radius: float = 100.0  # metres: map objects intersecting the ego-centred square of this half-size
    route_behind: float = 50.0  # metres of route centreline kept behind the ego
    route_ahead: float = 150.0  # and ahead of it

    def __post_init__(self) -> None:
        if self.image_size is not None:
            if len(self.image_size) != 2 or any(not isinstance(n, int) or n < 16 for n in self.image_size):
                raise ValueError(
                    f"image_size must be (width, height) of at least 16 pixels each, got {self.image_size!r}"
                )
        if not 1 <= self.image_quality <= 100:
            raise ValueError(f"image_quality must lie in [1, 100], got {self.image_quality}")
        for name in ("map_radius", "route_behind", "route_ahead"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


def command_of(one_hot, file=None, token: str | None = None) -> str:
    """The command of a ``driving_command`` one-hot (left, forward, right, unknown)."""
    values = np.asarray(one_hot, dtype=np.float64).reshape(-1)
    if values.shape != (len(COMMANDS),):
        raise NavsimDataError(
            file,
            f"driving_command must be a one-hot of {len(COMMANDS)} values, got {values.tolist()}",
            token=token,
            kind="frame",
        )
    if np.count_nonzero(values) != 1:
        return "unknown"
    return COMMANDS[int(np.argmax(values))]


def load_camera_image(sensor_root: Path, frame: dict, options: RowOptions, file=None) -> dict:
    """The front camera image of ``frame`` as ``{"bytes", "path"}``, resized as ``options`` say.

    Raises:
        NavsimDataError: when the frame names no front camera, or its file is missing or
            cannot be decoded.
    """
    from PIL import Image, UnidentifiedImageError

    token = str(frame.get("token"))
    try:
        relative = frame["cams"][FRONT_CAMERA]["data_path"]
    except (KeyError, TypeError):
        raise NavsimDataError(
            file, f"frame has no cams[{FRONT_CAMERA!r}].data_path", token=token, kind="camera"
        ) from None
    path = Path(sensor_root) / str(relative)
    if not path.is_file():
        raise NavsimDataError(
            path,
            f"camera image of frame {token} in log {Path(str(file)).name} does not exist; "
            "download the sensor blobs of this split",
            token=token,
            kind="camera",
        )
    try:
        data = path.read_bytes()
        with Image.open(io.BytesIO(data)) as image:
            if options.image_size is None:
                image.load()  # decode every pixel: truncated files fail here, not in training
                return {"bytes": data, "path": None}
            image.draft("RGB", options.image_size)  # JPEG: decode at the smallest scale >= the target
            rgb = image if image.mode == "RGB" else image.convert("RGB")
            resized = rgb.resize(options.image_size, Image.Resampling.BILINEAR, reducing_gap=2.0)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise NavsimDataError(
            path, f"camera image cannot be read ({error})", token=token, kind="camera"
        ) from None
    buffer = io.BytesIO()
    resized.save(buffer, format="JPEG", quality=options.image_quality)
    return {"bytes": buffer.getvalue(), "path": None}


def _ego_polygons(rings, origin) -> list[np.ndarray]:
    return [to_ego_points(origin, ring).astype(np.float32) for ring in rings if len(ring) >= 3]


def red_light_fields(map_: NuPlanMap, frames, origin, route) -> tuple[list[np.ndarray], np.ndarray]:
    """``red_lights`` and ``red_light_states`` of a scene from its frames at t = 0, 0.5, .., 4 s.

    NAVSIM's metric cache reads each frame's ``traffic_lights`` (``(connector id, is_red)``)
    and holds it for the five 0.1 s steps up to the next frame
    (navsim/planning/metric_caching/metric_cache_processor.py
    ``_interpolate_traffic_light_status``); its PDM observation turns a red light into a stop
    zone, the lane connector's polygon, only when the connector belongs to a roadblock of the
    route (.../pdm_planner/observation/pdm_observation.py ``_get_traffic_light_geometries``,
    with the route lanes of ``_load_route_dicts``), so the crossing traffic's red lights are
    no stop zones. A connector a frame does not list is not red then. Every on-route
    connector red in at least one frame is a zone, in order of its first red frame.

    Args:
        map_: the log location's map.
        frames: the frames of slices 0 ..; fewer than 9 (a caller without the future frames)
            leave the later slices in the last given frame's state.
        origin: the current ego pose ``(x, y, heading)`` (global).
        route: the scene's route roadblock ids (the current frame's, as NAVSIM uses).

    Returns:
        The zones' ``(V, 2)`` ego-frame polygons and their ``(Z, 9)`` states.
    """
    on_route = {str(r) for r in route}
    red_at: dict[int, np.ndarray] = {}
    for slice_index, frame in enumerate(list(frames)[:NUM_AGENT_SLICES]):
        for connector, is_red in frame.get("traffic_lights") or ():
            index = map_.connector_index.get(int(connector))
            if not bool(is_red) or index is None or map_.elements[index].roadblock not in on_route:
                continue
            if len(map_.elements[index].polygon) < 3:
                continue
            states = red_at.setdefault(int(connector), np.zeros(NUM_AGENT_SLICES, dtype=bool))
            states[slice_index] = True
    given = min(len(list(frames)), NUM_AGENT_SLICES)
    zones, states = [], []
    for connector, red in red_at.items():
        red[given:] = red[given - 1]
        polygon = map_.elements[map_.connector_index[connector]].polygon
        zones.append(to_ego_points(origin, polygon).astype(np.float32))
        states.append(red)
    return zones, np.array(states, dtype=bool).reshape(-1, NUM_AGENT_SLICES)


def scene_map(
    map_: NuPlanMap, frame: dict, options: RowOptions, grid: FieldGrid, future: list[dict] = ()
) -> dict:
    """The schema's map fields of the scene whose current frame is ``frame``.

    ``future`` are the frames at 0.5 .. 4 s, for the light states (without them every light
    keeps its current state).
    """
    origin = global_ego_pose(frame)
    x, y, radius = origin[0], origin[1], options.map_radius
    route = [str(r) for r in frame.get("roadblock_ids") or ()]
    on_route = set(route)
    lanes = []
    for index in map_.near_elements(x, y, radius):
        element = map_.elements[index]
        if len(element.polygon) < 3:
            continue
        lanes.append(
            {
                "centerline": to_ego_points(origin, element.centerline).astype(np.float32),
                "polygon": to_ego_points(origin, element.polygon).astype(np.float32),
                "on_route": element.roadblock in on_route,
                "speed_limit": float(element.speed_limit),
            }
        )
    drivable = []
    for layer in DRIVABLE_LAYERS:
        for index in map_.near_polygons(layer, x, y, radius):
            drivable.extend(_ego_polygons(map_.drivable_parts(layer, index), origin))
    intersections = []
    for index in map_.near_polygons("intersections", x, y, radius):
        intersections.extend(_ego_polygons(map_.drivable_parts("intersections", index), origin))
    red_lights, red_light_states = red_light_fields(map_, [frame, *future], origin, route)
    centres = grid.cell_centers(dtype=torch.float64).numpy().reshape(-1, 2)  # the rasteriser's cell centres
    non_drivable = ~map_.drivable_mask(to_global_points(origin, centres))
    line = route_centerline(map_, origin, route, behind=options.route_behind, ahead=options.route_ahead)
    return {
        "lanes": lanes,
        "drivable_area": drivable,
        "intersections": intersections,
        "red_lights": red_lights,
        "red_light_states": red_light_states,
        "non_drivable": non_drivable.reshape(grid.height, grid.width),
        "route": to_ego_points(origin, line).astype(np.float32).reshape(-1, 2),
    }


def _scene_map_checked(map_, frame, future, options, grid, log_file, token) -> dict:
    try:
        return scene_map(map_, frame, options, grid, future)
    except (KeyError, TypeError, ValueError) as error:  # a malformed roadblock_ids or traffic_lights entry
        raise NavsimDataError(
            log_file,
            f"bad route or traffic-light fields ({type(error).__name__}: {error})",
            token=token,
            kind="frame",
        ) from None


def complete_row(row: dict) -> dict:
    """``row`` with every schema field it lacks set to the feature's empty value.

    The schema's optional fields get their defaults; otherwise only plain string, bool and
    integer fields are filled (``""``, False, 0), so a schema that gains such a field (an id,
    a flag) keeps this builder working; anything else missing is a bug and fails validation.
    """
    from datasets import Value

    from read_vla.data import schema

    row.update(schema.with_optional_fields(row))
    for name, feature in scene_features().items():
        if name in row or not isinstance(feature, Value):
            continue
        if feature.dtype == "string":
            row[name] = ""
        elif feature.dtype == "bool":
            row[name] = False
        elif feature.dtype.startswith("int"):
            row[name] = 0
    return row


def scene_row(
    frames: list[dict],
    current: int,
    *,
    log_file,
    sensor_root,
    map_: NuPlanMap,
    options: RowOptions | None = None,
    grid: FieldGrid | None = None,
) -> dict:
    """The schema row of the scene whose current frame is ``frames[current]``.

    Args:
        frames: the log's frames (``load_log``); the 8 frames after ``current`` must exist.
        current: index of the current frame.
        log_file: the log pickle, for messages.
        sensor_root: ``sensor_blobs/<split>``.
        map_: the map of the log's location.
        options: image and map settings (default ``RowOptions()``).
        grid: the field grid of ``non_drivable`` (default ``FieldGrid()``).

    Returns:
        A row that passes ``schema.validate_row`` (images as JPEG or original bytes).

    Raises:
        NavsimDataError: for a bad frame (missing keys, camera file, unknown object class).
    """
    options = options or RowOptions()
    grid = grid or FieldGrid()
    frame = frames[current]
    token = str(frame.get("token"))
    try:
        origin = global_ego_pose(frame)
        future = np.stack([global_ego_pose(f) for f in frames[current + 1 : current + 1 + NUM_POSES]])
        history_frames = frames[current - NUM_HISTORY : current] if current >= NUM_HISTORY else []
        history = np.stack([global_ego_pose(f) for f in history_frames]) if history_frames else None
        dynamic = np.asarray(frame["ego_dynamic_state"], dtype=np.float64).reshape(-1)
        timestamp = int(frame["timestamp"])
        log_name = str(frame.get("log_name") or Path(str(log_file)).stem)
    except (KeyError, TypeError, ValueError, IndexError) as error:
        raise NavsimDataError(
            log_file, f"bad frame dict ({type(error).__name__}: {error})", token=token, kind="frame"
        ) from None
    if len(future) != NUM_POSES:
        raise NavsimDataError(log_file, f"scene needs {NUM_POSES} future frames", token=token, kind="frame")
    if dynamic.shape[0] < 4 or not np.isfinite(dynamic[:4]).all():
        raise NavsimDataError(
            log_file,
            f"ego_dynamic_state must hold 4 finite values, got {dynamic.tolist()}",
            token=token,
            kind="frame",
        )
    row = {
        "token": token,
        "image": load_camera_image(Path(sensor_root), frame, options, file=log_file),
        "command": command_of(frame.get("driving_command"), log_file, token),
        "instruction": "",
        "prompt": "",
        "ego_velocity": dynamic[:2].astype(np.float32),
        "ego_acceleration": dynamic[2:4].astype(np.float32),
        "trajectory": to_ego_frame(origin, future).astype(np.float32),
        "agents": scene_agents(frames, current, log_file),
        **_scene_map_checked(
            map_, frame, frames[current + 1 : current + 1 + NUM_POSES], options, grid, log_file, token
        ),
        "ego_history": (
            to_ego_frame(origin, history) if history is not None else np.zeros((NUM_HISTORY, 3))
        ).astype(np.float32),
        "has_history": history is not None,
        "log_name": log_name,
        "timestamp": timestamp,
        "source": "navsim",
    }
    row = complete_row(row)
    try:
        validate_row(row)
    except ValueError as error:
        raise NavsimDataError(log_file, f"scene row is invalid: {error}", token=token, kind="frame") from None
    return row
