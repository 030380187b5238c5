"""Validate user records (one JSON object per line) and turn them into scene rows.

A record carries the schema's fields (``read_vla.data.schema``) with the image given as a
path under an image root. Required: ``image``, ``command``, ``ego_velocity``,
``ego_acceleration``, ``trajectory``. Everything else is optional and defaults to "unknown":

- ``token``: ``"<records file stem>-<line>"``; tokens must be unique across the file.
- ``instruction``, ``prompt``, ``log_name``: ``""``; ``timestamp``: 0; ``source``: ``"records"``.
- ``agents``: none. Given either column-wise as the schema stores it
  (``{"boxes": [A][9][5], "valid": [A][9], "type": [A], "velocity": [A][2]}``) or as a list
  of per-agent objects ``{"boxes": [9][5], "type": "vehicle", "valid"?: [9], "velocity"?: [2]}``.
  ``valid`` defaults to all True; boxes of invalid slices may be ``null``/NaN; ``velocity``
  defaults to the displacement from the t = 0 box to the first future box over 0.5 s.
- ``non_drivable``: rasterised from ``drivable_area`` (cells whose centre lies outside every
  drivable polygon) when polygons are given, otherwise all False (the constraint is empty).
- ``route``, ``drivable_area``, ``lanes``, ``intersections``, ``red_lights``: empty;
  ``red_light_states``: each red light red at every slice.
- ``ego_history``: zeros with ``has_history`` False.
- ``group_id``: ``""``; records sharing a non-empty id show one scene with different commands.
- ``split``: not stored; routes the record to ``train``, ``validation`` or ``test``; without it
  (or ``null``) the builder assigns the record's log to a split.

Physical plausibility (``RecordLimits``, every bound an option of ``build_from_records.py``):

- the ego speed may not exceed ``max_speed`` (70 m/s, 252 km/h) and the ego acceleration
  ``max_acceleration`` (20 m/s^2, about 2 g);
- the speed implied by each 0.5 s step (current pose to pose 0, then between consecutive
  poses) may not exceed ``max_speed``, i.e. no step longer than 35 m;
- the acceleration implied by consecutive steps (the change of their mean velocity over
  0.5 s, as vectors, so turning counts too) may not exceed ``max_acceleration``;
- the mean velocity over the first step may differ from ``ego_velocity`` by at most
  ``max_velocity_gap`` (10 m/s): the poses must continue the motion the ego state describes;
- where the ego moves (at least ``HEADING_CHECK_SPEED``, 2 m/s, around a pose), the pose's
  heading may differ from its direction of travel, or from the reverse of it, by at most
  ``max_heading_offset`` (0.6 rad, 34 degrees): a heading in degrees, of the world frame or
  wrapped from a bad value lies far off the path it belongs to.

Real logs stay far inside these bounds (hard braking is about 8 m/s^2, 1 g); records beyond
them almost always hold world coordinates instead of ego-frame offsets, km/h instead of m/s,
or poses of another scene. Driving backwards is allowed: ``reverses`` tells such records
apart and the build summary counts them.
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from read_vla.conventions import MAX_ACCELERATION, MAX_SPEED, NUM_POSES, POSE_DT, normalize_command
from read_vla.data.schema import (
    AGENT_TYPES,
    FIELD_NAMES,
    NON_DRIVABLE_SHAPE,
    NUM_AGENT_SLICES,
    NUM_HISTORY,
    SOURCES,
    validate_row,
)
from read_vla.field.grid import FieldGrid
from read_vla.field.targets import rasterize_polygons
from read_vla.geometry import wrap_angle  # noqa: F401 (re-exported: the heading convention)

SPLITS = ("train", "validation", "test")
REQUIRED_FIELDS = ("image", "command", "ego_velocity", "ego_acceleration", "trajectory")
RECORD_ONLY_FIELDS = ("split",)  # accepted in a record, not stored in the row

# Case-insensitive names users give agent classes, mapped to the schema's AGENT_TYPES.
AGENT_TYPE_SYNONYMS = {
    **{kind: kind for kind in AGENT_TYPES},
    "car": "vehicle",
    "truck": "vehicle",
    "bus": "vehicle",
    "van": "vehicle",
    "person": "pedestrian",
    "walker": "pedestrian",
    "cyclist": "bicycle",
    "bike": "bicycle",
    "cone": "traffic_cone",
}

# A complete record: every field a record may hold (docs/record_format.md shows the
# same object; ``build_from_records.py --help`` prints it). In a records file it is one line.
EXAMPLE_RECORD = {
    "token": "log-0042-000130",
    "image": "log-0042/front/000130.jpg",
    "command": "turn left",
    "instruction": "yield to the cyclist",
    "prompt": "",
    "ego_velocity": [6.2, 0.0],
    "ego_acceleration": [0.4, 0.0],
    "trajectory": [
        [3.15, 0.01, 0.008],
        [6.41, 0.08, 0.032],
        [9.76, 0.25, 0.07],
        [13.2, 0.59, 0.123],
        [16.71, 1.15, 0.191],
        [20.26, 2.0, 0.275],
        [23.81, 3.21, 0.373],
        [27.31, 4.83, 0.486],
    ],
    "agents": [
        {
            "type": "car",
            "boxes": [[18.0 + 2.5 * k, 0.2, 0.0, 4.6, 1.9] for k in range(9)],
            "velocity": [5.0, 0.0],
        },
        {
            "type": "pedestrian",
            "boxes": [[30.0, round(-8.0 + 0.6 * k, 1), 1.571, 0.6, 0.6] for k in range(7)] + [None, None],
            "valid": [True] * 7 + [False, False],
        },
    ],
    "non_drivable": None,
    "drivable_area": [
        [[-20.0, -7.0], [100.0, -7.0], [100.0, 7.0], [-20.0, 7.0]],
        [[25.0, 7.0], [40.0, 7.0], [40.0, 60.0], [25.0, 60.0]],
    ],
    "route": [[0.0, 0.0], [15.0, 0.5], [30.0, 6.0], [40.0, 20.0]],
    "lanes": [
        {
            "centerline": [[-20.0, 0.0], [100.0, 0.0]],
            "polygon": [[-20.0, -1.75], [100.0, -1.75], [100.0, 1.75], [-20.0, 1.75]],
            "on_route": True,
            "speed_limit": 13.9,
        }
    ],
    "intersections": [[[25.0, -7.0], [40.0, -7.0], [40.0, 7.0], [25.0, 7.0]]],
    "red_lights": [],
    "red_light_states": [],
    "ego_history": [[-9.0, 0.0, 0.0], [-6.0, 0.0, 0.0], [-3.0, 0.0, 0.0]],
    "has_history": True,
    "log_name": "log-0042",
    "timestamp": 65000000,
    "source": "records",
    "group_id": "",
    "split": None,
}


# Plain-text guide to every record field (``build_from_records.py --help``; docs/record_format.md has the
# same as a table). Frame: NAVSIM's ego frame at the current pose (read_vla/conventions.py).
FIELD_GUIDE = """\
Frame and units: every position is in the ego frame of the current pose (origin at the rear
axle, x forward, y left, metres); headings in radians, counter-clockwise from +x, wrapped to
(-pi, pi]; speeds m/s, accelerations m/s^2; poses at t = 0.5, 1.0, ..., 4.0 s.

required
  image             path of the front-camera image at t = 0, relative to --image-root (any size;
                    PNG/JPEG/WEBP stored as they are, other formats as PNG; the collator resizes
                    to its pixel budget keeping the aspect ratio)
  command           turn left | go straight | turn right | unknown (also left, straight, right)
  ego_velocity      [vx, vy] m/s at t = 0
  ego_acceleration  [ax, ay] m/s^2 at t = 0
  trajectory        8 expert poses [x, y, heading] at 0.5 .. 4 s
optional (default)
  token             unique id ("<records file stem>-<line>")
  instruction       extra free text for the prompt ("")
  prompt            whole user prompt replacing the template ("" = template)
  agents            list of {"type", "boxes": 9 x [x, y, heading, length, width] at t = 0 then
                    the 8 pose times, "valid"?: 9 booleans (all true; an invalid box may be null),
                    "velocity"?: [vx, vy] (from the first two boxes)} (none)
                    types: vehicle, pedestrian, bicycle, static_object, traffic_cone, barrier,
                    czone_sign, generic_object (also car, truck, bus, person, cyclist, cone)
  drivable_area     list of polygons, each a list of [x, y] ([])
  non_drivable      80 x 64 booleans, row i at x = i + 0.5, column j at y = j - 31.5 (null:
                    rasterised from drivable_area, else all false)
  route             [[x, y], ...] route centreline in driving order ([])
  lanes             list of {"centerline", "polygon", "on_route" (false), "speed_limit" m/s (0 =
                    unknown)} ([])
  intersections     list of polygons ([])
  red_lights        list of stop-zone polygons whose light is red at t = 0 or later ([])
  red_light_states  per red_lights zone, 9 booleans: red at t = 0, 0.5, .., 4 s (all true)
  ego_history       3 poses [x, y, heading] at -1.5, -1.0, -0.5 s (zeros)
  has_history       whether ego_history is known (true when it is given, else false)
  log_name          log the scene comes from; splits keep a log together ("")
  timestamp         integer microseconds within the log (0)
  source            records | synthetic | navsim ("records")
  group_id          scenes sharing a non-empty id are one scene with different commands ("")
  split             train | validation | test (null: assigned by log with the fractions)
"""


def example_record_json(one_line: bool = False) -> str:
    """``EXAMPLE_RECORD`` as JSON: readable (lists of numbers on one line), or the one line a file holds."""
    if one_line:
        return json.dumps(EXAMPLE_RECORD)

    def dump(value, depth: int) -> str:
        pad, inner = "  " * depth, "  " * (depth + 1)
        flat = isinstance(value, list) and all(not isinstance(v, (list, dict)) for v in value)
        if not isinstance(value, (list, dict)) or flat or not value:
            return json.dumps(value)
        if isinstance(value, dict):
            items = [f"{inner}{json.dumps(k)}: {dump(v, depth + 1)}" for k, v in value.items()]
            return "{\n" + ",\n".join(items) + "\n" + pad + "}"
        return "[\n" + ",\n".join(inner + dump(v, depth + 1) for v in value) + "\n" + pad + "]"

    return dump(EXAMPLE_RECORD, 0)


# Stored as they are (no re-encoding, so JPEGs keep their bytes); other formats become PNG.
_PASSTHROUGH_FORMATS = ("PNG", "JPEG", "WEBP")


@dataclass(frozen=True)
class RecordLimits:
    """Bounds beyond which a record is physically absurd for a car (see the module docstring)."""

    max_speed: float = MAX_SPEED  # m/s (252 km/h); bounds ego speed and the speed implied by each 0.5 s step
    max_acceleration: float = MAX_ACCELERATION  # m/s^2 (about 2 g); bounds ego and implied acceleration
    max_velocity_gap: float = 10.0  # m/s between ego_velocity and the mean velocity of the first step
    # rad between a moving pose's heading and its direction of travel (or its reverse); a car
    # slips sideways by a few degrees, a heading in other units or of another pose by far more
    max_heading_offset: float = 0.6

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_acceleration", "max_velocity_gap", "max_heading_offset"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value <= 0
            ):
                raise ValueError(f"RecordLimits.{name} must be a positive finite number, got {value!r}")

    @property
    def max_step(self) -> float:
        """Longest distance in metres between consecutive poses (0.5 s apart)."""
        return self.max_speed * POSE_DT

    def to_dict(self) -> dict:
        return {
            "max_speed": self.max_speed,
            "max_acceleration": self.max_acceleration,
            "max_velocity_gap": self.max_velocity_gap,
            "max_heading_offset": self.max_heading_offset,
        }


class RecordError(ValueError):
    """A bad record: where it is (line), which field, and why."""

    def __init__(self, reason: str, field: str | None = None, line: int | None = None, file=None):
        self.reason = reason
        self.field = field
        self.line = line
        self.file = None if file is None else str(file)
        super().__init__(str(self))

    def __str__(self) -> str:
        where = [f"line {self.line}"] if self.line is not None else []
        if self.file is not None:
            where = [f"{self.file}{' ' + where[0] if where else ''}"]
        if self.field is not None:
            where.append(f"field {self.field!r}")
        return f"{', '.join(where)}: {self.reason}" if where else self.reason

    def to_dict(self) -> dict:
        return {"line": self.line, "field": self.field, "reason": self.reason}


# ---------------------------------------------------------------------------- helpers
def _array(value, shape: tuple[int | None, ...], field: str, allow_nan: bool = False) -> np.ndarray:
    """``value`` as float64 of ``shape`` (``None`` = any length), or a ``RecordError``."""
    dims = (
        "(" + ", ".join("N" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
    )
    try:
        array = np.asarray([] if value is None else value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordError(
            f"expected numbers of shape {dims}, got a ragged or non-numeric value", field
        ) from None
    if array.size == 0 and shape[0] is None:
        array = array.reshape((0,) + tuple(shape[1:]))
    if array.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, array.shape)):
        raise RecordError(f"expected shape {dims}, got {tuple(array.shape)}", field)
    if not allow_nan and not np.isfinite(array).all():
        index = [int(i) for i in np.argwhere(~np.isfinite(array))[0]]
        got = "null" if _item(value, index) is None else str(array[tuple(index)])
        raise RecordError(f"expected finite numbers, got {got} at index {index}", field)
    return array


def _item(value, index: list[int]):
    """``value[i0][i1]...`` of a nested list, or a non-``None`` marker when it cannot be followed."""
    for i in index:
        if not isinstance(value, (list, tuple)) or i >= len(value):
            return 0
        value = value[i]
    return value


def _bool_array(value, shape: tuple[int | None, ...], field: str) -> np.ndarray:
    array = _array(value, shape, field)
    if not np.isin(array, (0.0, 1.0)).all():
        raise RecordError("expected booleans (true/false or 0/1)", field)
    return array.astype(bool)


def _string(record: Mapping, field: str, default: str) -> str:
    value = record.get(field, default)
    if value is None:
        return default
    if not isinstance(value, str):
        raise RecordError(f"expected a string, got {type(value).__name__}", field)
    return value


def _polygons(record: Mapping, field: str, min_points: int) -> list[np.ndarray]:
    value = record.get(field) or []
    if isinstance(value, (str, Mapping)) or not isinstance(value, list):
        raise RecordError("expected a list of polygons, each a list of [x, y] vertices", field)
    polygons = []
    for index, polygon in enumerate(value):
        points = _array(polygon, (None, 2), f"{field}[{index}]")
        if len(points) < min_points:
            raise RecordError(
                f"expected at least {min_points} [x, y] vertices, got {len(points)}", f"{field}[{index}]"
            )
        polygons.append(points.astype(np.float32))
    return polygons


# ---------------------------------------------------------------------------- image
def resolve_image_path(value, image_root: Path) -> Path:
    """The image file a record names, checked to lie inside ``image_root``.

    Raises:
        RecordError: for a non-string path, a path escaping the root, or a missing file.
    """
    if not isinstance(value, str) or not value.strip():
        raise RecordError("expected a path (string) relative to --image-root", "image")
    root = Path(image_root).resolve()
    path = (root / value).resolve()
    if not path.is_relative_to(root):
        raise RecordError(
            f"path {value!r} escapes the image root {str(root)!r}; keep images under it", "image"
        )
    if not path.is_file():
        raise RecordError(f"image file {str(path)!r} does not exist", "image")
    return path


def load_image_bytes(path: Path) -> dict:
    """Read and fully decode an image; return it as ``{"bytes", "path"}`` for ``datasets.Image``.

    Raises:
        RecordError: when the file is not a readable, non-empty image.
    """
    from PIL import Image, UnidentifiedImageError

    data = path.read_bytes()
    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()  # decode every pixel: truncated files fail here, not in training
            if image.width < 1 or image.height < 1:
                raise RecordError(f"image {str(path)!r} is empty ({image.width} x {image.height})", "image")
            if image.format not in _PASSTHROUGH_FORMATS:
                buffer = io.BytesIO()
                image.convert("RGB").save(buffer, format="PNG")
                data = buffer.getvalue()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        if isinstance(error, RecordError):
            raise
        raise RecordError(f"image {str(path)!r} cannot be read: {error}", "image") from None
    return {"bytes": data, "path": None}


# ---------------------------------------------------------------------------- agents
def _agents(value, field: str = "agents") -> dict:
    if value is None:
        value = []
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - {"boxes", "valid", "type", "velocity"})
        if unknown:
            raise RecordError(f"unknown key(s) {', '.join(unknown)}; use boxes, valid, type, velocity", field)
        boxes = value.get("boxes") or []
        count = len(boxes)
        agents = [
            {
                key: value[key][i]
                for key in ("boxes", "valid", "type", "velocity")
                if value.get(key) is not None and i < len(value[key])
            }
            for i in range(count)
        ]
        for key in ("valid", "type", "velocity"):
            if value.get(key) is not None and len(value[key]) != count:
                raise RecordError(f"{count} boxes but {len(value[key])} entries in {key!r}", field)
    elif isinstance(value, list):
        agents = value
    else:
        raise RecordError("expected a list of agent objects or a dict of per-agent lists", field)

    boxes, valid, types, velocity = [], [], [], []
    for index, agent in enumerate(agents):
        name = f"{field}[{index}]"
        if not isinstance(agent, Mapping):
            raise RecordError(f"expected an object with boxes and type, got {type(agent).__name__}", name)
        unknown = sorted(set(agent) - {"boxes", "valid", "type", "velocity"})
        if unknown:
            raise RecordError(f"unknown key(s) {', '.join(unknown)}; use boxes, valid, type, velocity", name)
        if "valid" in agent and agent["valid"] is not None:
            mask = _bool_array(agent["valid"], (NUM_AGENT_SLICES,), f"{name}.valid")
        else:
            mask = np.ones(NUM_AGENT_SLICES, dtype=bool)
        raw = agent.get("boxes")
        if isinstance(raw, list):  # JSON null stands for an unobserved slice
            raw = [[math.nan] * 5 if box is None else box for box in raw]
        box = _array(raw, (NUM_AGENT_SLICES, 5), f"{name}.boxes", allow_nan=True)
        bad = ~np.isfinite(box).all(axis=1) & mask
        if bad.any():
            raise RecordError(
                f"slice {int(np.argmax(bad))} is marked valid but holds NaN, Inf or null; mark it invalid",
                f"{name}.boxes",
            )
        box = np.where(mask[:, None], box, 0.0)
        if (box[:, 3:] < 0).any():
            raise RecordError("length and width (columns 3 and 4) must be >= 0", f"{name}.boxes")
        box[:, 2] = wrap_angle(box[:, 2])
        kind = agent.get("type")
        if not isinstance(kind, str) or kind.strip().lower() not in AGENT_TYPE_SYNONYMS:
            raise RecordError(
                f"unknown agent type {kind!r}; use one of {', '.join(AGENT_TYPES)} "
                "(synonyms: car, person, cyclist)",
                f"{name}.type",
            )
        if agent.get("velocity") is not None:
            vel = _array(agent["velocity"], (2,), f"{name}.velocity")
        elif mask[0] and mask[1]:
            vel = (box[1, :2] - box[0, :2]) / POSE_DT
        else:
            vel = np.zeros(2)
        boxes.append(box)
        valid.append(mask)
        types.append(AGENT_TYPE_SYNONYMS[kind.strip().lower()])
        velocity.append(vel)
    return {
        "boxes": np.asarray(boxes, dtype=np.float32).reshape(-1, NUM_AGENT_SLICES, 5),
        "valid": np.asarray(valid, dtype=bool).reshape(-1, NUM_AGENT_SLICES),
        "type": types,
        "velocity": np.asarray(velocity, dtype=np.float32).reshape(-1, 2),
    }


def _lanes(value) -> list[dict]:
    if value is None:
        return []
    if not isinstance(value, list):
        raise RecordError("expected a list of lane objects", "lanes")
    lanes = []
    for index, lane in enumerate(value):
        name = f"lanes[{index}]"
        if not isinstance(lane, Mapping) or "centerline" not in lane or "polygon" not in lane:
            raise RecordError(
                "expected an object with centerline and polygon (and on_route, speed_limit)", name
            )
        unknown = sorted(set(lane) - {"centerline", "polygon", "on_route", "speed_limit"})
        if unknown:
            raise RecordError(f"unknown key(s) {', '.join(unknown)}", name)
        centerline = _array(lane["centerline"], (None, 2), f"{name}.centerline")
        polygon = _array(lane["polygon"], (None, 2), f"{name}.polygon")
        if len(centerline) < 2 or len(polygon) < 3:
            raise RecordError("a lane needs at least 2 centreline and 3 polygon vertices", name)
        on_route = lane.get("on_route", False)
        if not isinstance(on_route, bool):
            raise RecordError(f"expected true or false, got {on_route!r}", f"{name}.on_route")
        limit = lane.get("speed_limit", 0.0)
        if (
            isinstance(limit, bool)
            or not isinstance(limit, (int, float))
            or not math.isfinite(limit)
            or limit < 0
        ):
            raise RecordError(
                f"expected a speed >= 0 in m/s (0 = unknown), got {limit!r}", f"{name}.speed_limit"
            )
        lanes.append(
            {
                "centerline": centerline.astype(np.float32),
                "polygon": polygon.astype(np.float32),
                "on_route": on_route,
                "speed_limit": float(limit),
            }
        )
    return lanes


# ---------------------------------------------------------------------------- record -> row
def _step_velocities(trajectory: np.ndarray) -> np.ndarray:
    """``(K, 2)`` mean velocity over each 0.5 s step, the current pose (the origin) first."""
    points = np.concatenate([np.zeros((1, 2)), trajectory[:, :2]], axis=0)
    return np.diff(points, axis=0) / POSE_DT


def _step_name(k: int) -> str:
    return "the step from the current pose to pose 0" if k == 0 else f"the step from pose {k - 1} to pose {k}"


def _check_motion(
    velocity: np.ndarray, acceleration: np.ndarray, trajectory: np.ndarray, limits: RecordLimits
):
    frame_hint = "; poses must be ego-frame offsets in metres relative to the current pose, 0.5 s apart"
    speed = float(np.linalg.norm(velocity))
    if speed > limits.max_speed:
        raise RecordError(
            f"ego speed {speed:.1f} m/s exceeds {limits.max_speed:g} m/s; velocities are in m/s, not km/h",
            "ego_velocity",
        )
    accel = float(np.linalg.norm(acceleration))
    if accel > limits.max_acceleration:
        raise RecordError(
            f"ego acceleration {accel:.1f} m/s^2 exceeds {limits.max_acceleration:g} m/s^2",
            "ego_acceleration",
        )
    steps = _step_velocities(trajectory)  # (K, 2) m/s
    speeds = np.linalg.norm(steps, axis=1)
    worst = int(np.argmax(speeds))
    if speeds[worst] > limits.max_speed:
        origin = "the current pose (the origin)" if worst == 0 else f"pose {worst - 1}"
        raise RecordError(
            f"pose {worst} is {speeds[worst] * POSE_DT:.1f} m from {origin} in {POSE_DT} s "
            f"({speeds[worst]:.1f} m/s), more than {limits.max_step:g} m ({limits.max_speed:g} m/s)"
            + frame_hint,
            "trajectory",
        )
    gap = float(np.linalg.norm(steps[0] - velocity))
    if gap > limits.max_velocity_gap:
        raise RecordError(
            f"pose 0 implies a mean velocity of ({steps[0][0]:.1f}, {steps[0][1]:.1f}) m/s over the first "
            f"{POSE_DT} s but ego_velocity is ({velocity[0]:.1f}, {velocity[1]:.1f}) m/s, {gap:.1f} m/s apart "
            f"(at most {limits.max_velocity_gap:g} m/s); the poses must continue the ego's motion (same "
            "units, same scene, ego frame)",
            "trajectory",
        )
    _check_headings(trajectory, limits)
    if len(steps) > 1:
        accels = np.linalg.norm(np.diff(steps, axis=0), axis=1) / POSE_DT  # (K - 1,) m/s^2
        worst = int(np.argmax(accels))
        if accels[worst] > limits.max_acceleration:
            before, after = speeds[worst], speeds[worst + 1]
            raise RecordError(
                f"the speed goes from {before:.1f} m/s ({_step_name(worst)}) to {after:.1f} m/s "
                f"({_step_name(worst + 1)}), an acceleration of {accels[worst]:.1f} m/s^2, more than "
                f"{limits.max_acceleration:g} m/s^2" + frame_hint,
                "trajectory",
            )


HEADING_CHECK_SPEED = 2.0  # m/s around a pose before its direction of travel is judged


def _check_headings(trajectory: np.ndarray, limits: RecordLimits) -> None:
    """Each moving pose's heading against its direction of travel (see the module docstring)."""
    points = np.concatenate([np.zeros((1, 2)), trajectory[:, :2]], axis=0)  # the current pose first
    for k in range(len(trajectory)):
        # The chord through the pose's neighbours (the last pose: the step into it).
        after = points[min(k + 2, len(points) - 1)]
        chord = after - points[k]
        span = (min(k + 2, len(points) - 1) - k) * POSE_DT
        if np.linalg.norm(chord) < HEADING_CHECK_SPEED * span:
            continue
        travel = math.atan2(chord[1], chord[0])
        offset = abs(float(wrap_angle(trajectory[k, 2] - travel)))
        offset = min(offset, math.pi - offset)  # driving backwards points the other way
        if offset > limits.max_heading_offset:
            raise RecordError(
                f"pose {k} has heading {trajectory[k, 2]:.3f} rad but the ego travels along {travel:.3f} rad there, "
                f"{offset:.2f} rad apart (at most {limits.max_heading_offset:g}); headings are radians in the ego "
                "frame (0 along the current heading, counter-clockwise positive)",
                "trajectory",
            )


REVERSE_SPEED = 0.5  # m/s backwards along the heading before a step counts as driving backwards


def reverses(velocity, trajectory) -> bool:
    """Whether the ego drives backwards: backwards ego velocity, or a step against the heading.

    A step counts when its mean velocity along the heading of the pose it starts from (the
    current pose's heading is 0) is below ``-REVERSE_SPEED``; slower creep is pose noise.
    """
    velocity = np.asarray(velocity, dtype=np.float64)
    trajectory = np.asarray(trajectory, dtype=np.float64)
    if velocity[0] < -REVERSE_SPEED:
        return True
    steps = _step_velocities(trajectory)
    headings = np.concatenate([[0.0], trajectory[:-1, 2]])
    along = steps[:, 0] * np.cos(headings) + steps[:, 1] * np.sin(headings)
    return bool((along < -REVERSE_SPEED).any())


def record_to_row(
    record: Mapping,
    image_root,
    *,
    line: int | None = None,
    default_token: str | None = None,
    limits: RecordLimits | None = None,
) -> tuple[dict, str]:
    """Validate one record and build its scene row.

    Args:
        record: the parsed JSON object.
        image_root: directory the record's ``image`` path is relative to (and must stay in).
        line: 1-based line number, for error messages.
        default_token: token used when the record has none.
        limits: physical plausibility bounds.

    Returns:
        ``(row, split)``: a row that passes ``schema.validate_row`` (image as encoded bytes)
        and the split the record asks for (``"train"`` unless it says otherwise).

    Raises:
        RecordError: naming the line, the field and the reason.
    """
    try:
        return _record_to_row(record, Path(image_root), default_token, limits or RecordLimits())
    except RecordError as error:
        error.line = line
        raise


def _history(record) -> tuple[np.ndarray, bool]:
    """``(ego_history (NUM_HISTORY, 3), has_history)``: given poses (headings wrapped) or zeros."""
    if record.get("ego_history") is not None:
        ego_history = _array(record["ego_history"], (NUM_HISTORY, 3), "ego_history")
        ego_history[:, 2] = wrap_angle(ego_history[:, 2])
        has_history = record.get("has_history", True)
    else:
        ego_history = np.zeros((NUM_HISTORY, 3))
        has_history = record.get("has_history", False)
        if has_history:
            raise RecordError("has_history is true but no ego_history is given", "has_history")
    if not isinstance(has_history, bool):
        raise RecordError(f"expected true or false, got {has_history!r}", "has_history")
    return ego_history, has_history


def _timestamp(record) -> int:
    """Microseconds as an integer (a whole float is accepted)."""
    timestamp = record.get("timestamp", 0)
    if isinstance(timestamp, float) and timestamp.is_integer():
        timestamp = int(timestamp)
    if isinstance(timestamp, bool) or not isinstance(timestamp, int):
        raise RecordError(f"expected an integer number of microseconds, got {timestamp!r}", "timestamp")
    return timestamp


def _record_to_row(record, image_root: Path, default_token, limits: RecordLimits) -> tuple[dict, str]:
    if not isinstance(record, Mapping):
        raise RecordError(f"expected a JSON object, got {type(record).__name__}")
    unknown = sorted(set(record) - set(FIELD_NAMES) - set(RECORD_ONLY_FIELDS))
    if unknown:
        raise RecordError(
            f"unknown field(s) {', '.join(repr(u) for u in unknown)}; "
            f"known fields: {', '.join(FIELD_NAMES + RECORD_ONLY_FIELDS)}"
        )
    for name in REQUIRED_FIELDS:
        if record.get(name) is None:
            raise RecordError("required field is missing", name)
    split = _string(record, "split", "train")
    if split not in SPLITS:
        raise RecordError(f"expected one of {', '.join(SPLITS)}, got {split!r}", "split")
    token = _string(record, "token", default_token or "")
    if not token:
        raise RecordError("expected a non-empty unique id", "token")
    try:
        command = normalize_command(record["command"])
    except ValueError as error:
        raise RecordError(str(error), "command") from None

    velocity = _array(record["ego_velocity"], (2,), "ego_velocity")
    acceleration = _array(record["ego_acceleration"], (2,), "ego_acceleration")
    trajectory = _array(record["trajectory"], (NUM_POSES, 3), "trajectory")
    trajectory[:, 2] = wrap_angle(trajectory[:, 2])
    _check_motion(velocity, acceleration, trajectory, limits)

    drivable_area = _polygons(record, "drivable_area", min_points=3)
    if record.get("non_drivable") is not None:
        non_drivable = _bool_array(record["non_drivable"], NON_DRIVABLE_SHAPE, "non_drivable")
    elif drivable_area:
        non_drivable = ~rasterize_polygons(drivable_area, FieldGrid()).numpy()
    else:
        non_drivable = np.zeros(NON_DRIVABLE_SHAPE, dtype=bool)

    route = _array(record.get("route"), (None, 2), "route")
    if len(route) == 1:
        raise RecordError("expected no vertices or at least 2, got 1", "route")
    ego_history, has_history = _history(record)
    timestamp = _timestamp(record)
    source = _string(record, "source", "records")
    if source not in SOURCES:
        raise RecordError(f"expected one of {', '.join(SOURCES)}, got {source!r}", "source")

    image = load_image_bytes(resolve_image_path(record["image"], image_root))
    row = {
        "token": token,
        "image": image,
        "command": command,
        "instruction": _string(record, "instruction", ""),
        "prompt": _string(record, "prompt", ""),
        "ego_velocity": velocity.astype(np.float32),
        "ego_acceleration": acceleration.astype(np.float32),
        "trajectory": trajectory.astype(np.float32),
        "agents": _agents(record.get("agents")),
        "non_drivable": non_drivable,
        "route": route.astype(np.float32),
        "drivable_area": drivable_area,
        "lanes": _lanes(record.get("lanes")),
        "intersections": _polygons(record, "intersections", min_points=3),
        "red_lights": _polygons(record, "red_lights", min_points=3),
        "red_light_states": record.get("red_light_states"),  # None: red at every slice
        "ego_history": ego_history.astype(np.float32),
        "has_history": has_history,
        "log_name": _string(record, "log_name", ""),
        "timestamp": timestamp,
        "source": source,
        "group_id": _string(record, "group_id", ""),
    }
    try:
        validate_row(row)  # the schema has the last word; this catches anything checked above too late
    except ValueError as error:
        match = re.match(r"field '([^']+)': (.*)", str(error))
        if match:
            raise RecordError(match.group(2), match.group(1)) from None
        raise RecordError(str(error)) from None
    return row, split


def parse_record_line(text: str, line: int) -> dict | None:
    """Parse one JSONL line; ``None`` for a blank line.

    Raises:
        RecordError: when the line is not a JSON object.
    """
    if not text.strip():
        return None
    text = text.rstrip("\r\n")  # else an error at the end of a truncated line is "line 2, column 1"
    try:
        record = json.loads(text)
    except json.JSONDecodeError as error:
        where = f"column {error.pos + 1} of {len(text)}"
        message = error.msg if error.msg.endswith(" at") else f"{error.msg} at"
        truncated = error.pos >= len(text.rstrip()) or error.msg.startswith("Unterminated string")
        hint = "; the line looks truncated" if truncated else ""
        raise RecordError(f"not valid JSON ({message} {where}){hint}", line=line) from None
    if not isinstance(record, dict):
        raise RecordError(f"expected a JSON object, got {type(record).__name__}", line=line)
    return record
