"""The scene schema: one row per scene, the single source of truth for every builder and loader.

A scene dataset is a Hugging Face ``datasets`` dataset whose rows follow
:func:`scene_features`. Conventions (``read_vla/conventions.py``): NAVSIM's ego frame (origin at the
rear axle, x forward, y left, heading counter-clockwise in radians), poses at
``t_k = 0.5 * (k + 1)`` s, the default 80 x 64 m :class:`~read_vla.field.grid.FieldGrid`.

Fields (``A`` agents, ``P``/``V`` polyline/polygon vertices, all in the current ego frame):

===================  =====================  ==================================================
field                shape / type           meaning
===================  =====================  ==================================================
token                str                    unique id of the scene
image                ``datasets.Image``     front camera (rows hold a PIL image)
command              str                    one of ``conventions.COMMANDS``
instruction          str                    extra free-text instruction, may be ""
prompt               str                    whole user prompt replacing the template; "" = template
ego_velocity         (2,) float32           ``(vx, vy)`` m/s
ego_acceleration     (2,) float32           ``(ax, ay)`` m/s^2
trajectory           (8, 3) float32         expert poses ``(x, y, heading)`` at 0.5 .. 4 s
agents.boxes         (A, 9, 5) float32      ``(x, y, heading, length, width)`` at t = 0 then the
                                            8 future slices
agents.valid         (A, 9) bool            whether each box is observed
agents.type          (A,) str               one of :data:`AGENT_TYPES`
agents.velocity      (A, 2) float32         ``(vx, vy)`` m/s at t = 0, ego frame
non_drivable         (80, 64) bool          cell centre outside the drivable area (rule of
                                            ``rasterize_polygons``); all False when unknown
route                (P, 2) float32         centreline of the route, in driving order; P may be 0
drivable_area        list of (V, 2)         drivable polygons (roads, intersections, car parks)
lanes                list of structs        ``centerline`` (P, 2) in the direction of travel
                                            (the unit heading of travel at a vertex is the
                                            direction to the next one), ``polygon`` (V, 2),
                                            ``on_route`` bool (the lane belongs to a road or
                                            intersection the route uses, travelled the
                                            route's way), ``speed_limit`` float32 m/s (0 =
                                            unknown)
intersections        list of (V, 2)         intersection polygons
red_lights           list of (V, 2)         stop zones whose light is red at one slice or more
                                            of t = 0 .. 4 s (may be empty); the zones red now
                                            are :func:`red_lights_at` slice 0
red_light_states     (Z, 9) bool            one row per ``red_lights`` zone: red at t = 0,
                                            0.5, .., 4 s, each state holding until the next
                                            slice (optional when building a row; default red
                                            at every slice)
ego_history          (3, 3) float32         ego poses at -1.5, -1.0, -0.5 s
has_history          bool                   whether ``ego_history`` is known (else zeros)
log_name             str                    log the scene comes from
timestamp            int64                  microseconds within the log
source               str                    one of :data:`SOURCES`
group_id             str                    counterfactual group: rows sharing a non-empty id
                                            show the same scene (image, ego state, traffic)
                                            with another command and its own expert; "" = none
                                            (optional when building a row; default "")
===================  =====================  ==================================================

Map polygons should reach at least 100 m around the ego so a scorer can judge every pose
of a 4 s plan; rasters are only for the field losses.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import datasets
import numpy as np
from datasets import Features, List, Value

from read_vla.conventions import COMMANDS, NUM_POSES
from read_vla.field.grid import FieldGrid

SCHEMA_VERSION = "1.2"

# What each schema version added, so an old dataset's error says what it lacks.
SCHEMA_HISTORY = {
    "1.0": "the first release",
    "1.1": "group_id (counterfactual groups: one scene once per reachable branch)",
    "1.2": "red_light_states (each red-light zone's state at every slice, not only now)",
}

# Where a scene came from.
SOURCES = ("synthetic", "records", "navsim")

# Agent types: NAVSIM's tracked-object classes plus a generic static object.
DYNAMIC_AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
AGENT_TYPES = DYNAMIC_AGENT_TYPES + (
    "static_object",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
)

NUM_AGENT_SLICES = NUM_POSES + 1  # t = 0 then the K future slices
NUM_HISTORY = 3  # poses at -1.5, -1.0, -0.5 s
NON_DRIVABLE_SHAPE = (FieldGrid().height, FieldGrid().width)  # (80, 64)


def _no_group(row: Mapping) -> str:
    return ""


def _red_throughout(row: Mapping) -> np.ndarray:
    """A row that gives no light states keeps each red light red over the whole horizon."""
    return np.ones((len(row.get("red_lights", ())), NUM_AGENT_SLICES), dtype=np.bool_)


# Fields a builder may leave out of a row, with what they then get (a function of the row).
OPTIONAL_FIELDS = {"group_id": _no_group, "red_light_states": _red_throughout}

STRING_FIELDS = ("token", "command", "instruction", "prompt", "log_name", "source", "group_id")

# Fixed-shape numeric fields: name -> (shape, numpy dtype). ``None`` marks a free dimension.
ARRAY_FIELDS: dict[str, tuple[tuple[int | None, ...], type]] = {
    "ego_velocity": ((2,), np.float32),
    "ego_acceleration": ((2,), np.float32),
    "trajectory": ((NUM_POSES, 3), np.float32),
    "non_drivable": (NON_DRIVABLE_SHAPE, np.bool_),
    "route": ((None, 2), np.float32),
    "ego_history": ((NUM_HISTORY, 3), np.float32),
}
AGENT_FIELDS: dict[str, tuple[tuple[int | None, ...], type]] = {
    "boxes": ((None, NUM_AGENT_SLICES, 5), np.float32),
    "valid": ((None, NUM_AGENT_SLICES), np.bool_),
    "velocity": ((None, 2), np.float32),
}
POLYGON_LIST_FIELDS = ("drivable_area", "intersections", "red_lights")
LANE_FIELDS = ("centerline", "polygon", "on_route", "speed_limit")


def _float_list(*shape: int | None) -> List:
    """Nested ``datasets.List`` of float32 with fixed lengths where ``shape`` gives one."""
    feature = Value("float32")
    for length in reversed(shape):
        feature = List(feature, length=-1 if length is None else length)
    return feature


def _points() -> List:
    return _float_list(None, 2)


def scene_features() -> Features:
    """The ``datasets.Features`` of one scene row (see the module docstring for each field)."""
    height, width = NON_DRIVABLE_SHAPE
    return Features(
        {
            "token": Value("string"),
            "image": datasets.Image(),
            "command": Value("string"),
            "instruction": Value("string"),
            "prompt": Value("string"),
            "ego_velocity": _float_list(2),
            "ego_acceleration": _float_list(2),
            "trajectory": _float_list(NUM_POSES, 3),
            "agents": {
                "boxes": _float_list(None, NUM_AGENT_SLICES, 5),
                "valid": List(List(Value("bool"), length=NUM_AGENT_SLICES)),
                "type": List(Value("string")),
                "velocity": _float_list(None, 2),
            },
            "non_drivable": List(List(Value("bool"), length=width), length=height),
            "route": _points(),
            "drivable_area": List(_points()),
            "lanes": List(
                {
                    "centerline": _points(),
                    "polygon": _points(),
                    "on_route": Value("bool"),
                    "speed_limit": Value("float32"),
                }
            ),
            "intersections": List(_points()),
            "red_lights": List(_points()),
            "red_light_states": List(List(Value("bool"), length=NUM_AGENT_SLICES)),
            "ego_history": _float_list(NUM_HISTORY, 3),
            "has_history": Value("bool"),
            "log_name": Value("string"),
            "timestamp": Value("int64"),
            "source": Value("string"),
            "group_id": Value("string"),
        }
    )


FIELD_NAMES = tuple(scene_features().keys())


def with_optional_fields(row: Mapping) -> dict:
    """``row`` with every optional field it leaves out filled (:data:`OPTIONAL_FIELDS`)."""
    out = dict(row)
    for name, default in OPTIONAL_FIELDS.items():
        if out.get(name) is None:
            out[name] = default(out)
    return out


def red_light_states(row: Mapping) -> np.ndarray:
    """``(Z, 9)`` bool: whether each ``red_lights`` zone of ``row`` is red at each slice.

    Rows without the field (built in memory by a builder that gives none) are red at every
    slice. Raises ``ValueError`` naming the field when the count does not match the zones.
    """
    states = row.get("red_light_states")
    if states is None:
        return _red_throughout(row)
    states = _check_array(states, (None, NUM_AGENT_SLICES), np.bool_, "red_light_states")
    zones = len(row.get("red_lights", ()))
    if len(states) != zones:
        raise ValueError(
            f"field 'red_light_states': expected one row of {NUM_AGENT_SLICES} states per "
            f"red_lights zone ({zones}), got {len(states)}"
        )
    return states


def red_lights_at(row: Mapping, slice_index: int = 0) -> list:
    """The ``red_lights`` zones of ``row`` whose light is red at ``slice_index`` (0 = now).

    What the camera of the current frame shows is slice 0: the top-down raster, the driving
    questions and the plots draw those; the PDM score replays every slice.
    """
    if not 0 <= slice_index < NUM_AGENT_SLICES:
        raise ValueError(f"slice_index must lie in [0, {NUM_AGENT_SLICES - 1}], got {slice_index}")
    zones = list(row.get("red_lights") or ())
    if not zones:
        return []
    red = red_light_states(row)[:, slice_index]
    return [zone for zone, on in zip(zones, red) if on]


# ---------------------------------------------------------------------------- validation
def _shape_text(shape: tuple[int | None, ...]) -> str:
    return (
        "(" + ", ".join("N" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
    )


def _check_array(value, shape: tuple[int | None, ...], dtype, name: str) -> np.ndarray:
    """``value`` as a numpy array of ``dtype`` and ``shape``, or a ``ValueError`` naming ``name``."""
    what = f"{'bool' if dtype is np.bool_ else 'float'} array of shape {_shape_text(shape)}"
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"field {name!r}: expected a {what}, got a ragged or non-numeric value") from None
    if array.size == 0 and shape[0] is None:
        array = array.reshape((0,) + tuple(n for n in shape[1:]))
    if array.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, array.shape)):
        raise ValueError(f"field {name!r}: expected a {what}, got shape {tuple(array.shape)}")
    if not np.isfinite(array).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        raise ValueError(f"field {name!r}: expected finite values, got {array[bad]} at index {bad}")
    if dtype is np.bool_:
        if not np.isin(array, (0.0, 1.0)).all():
            raise ValueError(f"field {name!r}: expected a {what} of booleans (0/1), got other values")
        return array.astype(np.bool_)
    return array.astype(dtype)


def _check_points(value, name: str, min_points: int) -> np.ndarray:
    points = _check_array(value, (None, 2), np.float32, name)
    if len(points) < min_points:
        raise ValueError(f"field {name!r}: expected at least {min_points} (x, y) vertices, got {len(points)}")
    return points


def _check_string(row: Mapping, name: str) -> str:
    value = row[name]
    if not isinstance(value, str):
        raise ValueError(f"field {name!r}: expected a string, got {type(value).__name__}")
    return value


def _check_image(value) -> None:
    from PIL import Image

    if isinstance(value, Image.Image):
        if value.width < 1 or value.height < 1:
            raise ValueError(f"field 'image': expected a non-empty image, got size {value.size}")
        return
    if isinstance(value, Mapping) and (value.get("bytes") or value.get("path")):
        return
    raise ValueError(
        "field 'image': expected a PIL image or a {'bytes', 'path'} dict as datasets stores it, "
        f"got {type(value).__name__}"
    )


def validate_row(row: Mapping) -> None:
    """Check one scene row against the schema.

    Args:
        row: a dict as :func:`read_vla.data.synthetic.make_scene` returns it or as a builder
            assembles it (numpy arrays or nested lists; ``image`` a PIL image).

    Raises:
        ValueError: naming the first bad field, the expected shape or type and what was found.
    """
    if not isinstance(row, Mapping):
        raise ValueError(f"a scene row must be a dict of fields, got {type(row).__name__}")
    missing = [name for name in FIELD_NAMES if name not in row and name not in OPTIONAL_FIELDS]
    if missing:
        raise ValueError(f"missing field(s) {', '.join(repr(m) for m in missing)}")
    extra = sorted(set(row) - set(FIELD_NAMES))
    if extra:
        raise ValueError(
            f"unknown field(s) {', '.join(repr(e) for e in extra)}; the schema has {', '.join(FIELD_NAMES)}"
        )
    row = with_optional_fields(row)
    for name in STRING_FIELDS:
        _check_string(row, name)
    if not row["token"]:
        raise ValueError("field 'token': expected a non-empty unique id, got ''")
    if row["command"] not in COMMANDS:
        raise ValueError(f"field 'command': expected one of {', '.join(COMMANDS)}, got {row['command']!r}")
    if row["source"] not in SOURCES:
        raise ValueError(f"field 'source': expected one of {', '.join(SOURCES)}, got {row['source']!r}")
    _check_image(row["image"])
    for name, (shape, dtype) in ARRAY_FIELDS.items():
        array = _check_array(row[name], shape, dtype, name)
        if name == "route" and len(array) == 1:
            raise ValueError("field 'route': expected no vertices (unknown) or at least 2, got 1")
    for name in ("has_history",):
        if not isinstance(row[name], (bool, np.bool_)):
            raise ValueError(f"field {name!r}: expected a bool, got {type(row[name]).__name__}")
    timestamp = row["timestamp"]
    if isinstance(timestamp, (bool, np.bool_)) or not isinstance(timestamp, (int, np.integer)):
        raise ValueError(
            f"field 'timestamp': expected an integer (microseconds), got {type(timestamp).__name__}"
        )
    _validate_agents(row["agents"])
    for name in POLYGON_LIST_FIELDS:
        polygons = row[name]
        if isinstance(polygons, (str, Mapping)) or not hasattr(polygons, "__len__"):
            raise ValueError(
                f"field {name!r}: expected a list of (V, 2) polygons, got {type(polygons).__name__}"
            )
        for index, polygon in enumerate(polygons):
            _check_points(polygon, f"{name}[{index}]", min_points=3)
    states = red_light_states(row)
    never = np.flatnonzero(~states.any(axis=1))
    if len(never):
        raise ValueError(
            f"field 'red_light_states[{int(never[0])}]': the zone is red at no slice; "
            "leave zones that are never red out of red_lights"
        )
    _validate_lanes(row["lanes"])


def _validate_agents(agents) -> None:
    if not isinstance(agents, Mapping):
        raise ValueError(
            "field 'agents': expected a dict of lists (boxes, valid, type, velocity), "
            f"got {type(agents).__name__}"
        )
    keys = set(AGENT_FIELDS) | {"type"}
    if set(agents) != keys:
        raise ValueError(
            f"field 'agents': expected keys {', '.join(sorted(keys))}, "
            f"got {', '.join(sorted(agents)) or 'none'}"
        )
    counts = {}
    for key, (shape, dtype) in AGENT_FIELDS.items():
        counts[key] = len(_check_array(agents[key], shape, dtype, f"agents.{key}"))
    types = agents["type"]
    if isinstance(types, str) or not hasattr(types, "__len__"):
        raise ValueError(f"field 'agents.type': expected a list of strings, got {type(types).__name__}")
    for index, kind in enumerate(types):
        if kind not in AGENT_TYPES:
            raise ValueError(
                f"field 'agents.type[{index}]': expected one of {', '.join(AGENT_TYPES)}, got {kind!r}"
            )
    counts["type"] = len(types)
    if len(set(counts.values())) != 1:
        found = ", ".join(f"{k}: {v}" for k, v in counts.items())
        raise ValueError(f"field 'agents': every list needs one entry per agent, got {found}")
    boxes = np.asarray(agents["boxes"], dtype=np.float64).reshape(-1, NUM_AGENT_SLICES, 5)
    if (boxes[..., 3:] < 0).any():
        raise ValueError("field 'agents.boxes': expected non-negative length and width (columns 3, 4)")


def _validate_lanes(lanes) -> None:
    if isinstance(lanes, (str, Mapping)) or not hasattr(lanes, "__len__"):
        raise ValueError(f"field 'lanes': expected a list of lane dicts, got {type(lanes).__name__}")
    for index, lane in enumerate(lanes):
        name = f"lanes[{index}]"
        if not isinstance(lane, Mapping) or set(lane) != set(LANE_FIELDS):
            found = ", ".join(sorted(lane)) if isinstance(lane, Mapping) else type(lane).__name__
            raise ValueError(f"field {name!r}: expected keys {', '.join(LANE_FIELDS)}, got {found}")
        _check_points(lane["centerline"], f"{name}.centerline", min_points=2)
        _check_points(lane["polygon"], f"{name}.polygon", min_points=3)
        if not isinstance(lane["on_route"], (bool, np.bool_)):
            raise ValueError(
                f"field '{name}.on_route': expected a bool, got {type(lane['on_route']).__name__}"
            )
        limit = lane["speed_limit"]
        if not isinstance(limit, (int, float, np.number)) or not math.isfinite(limit) or limit < 0:
            raise ValueError(f"field '{name}.speed_limit': expected a finite speed >= 0 m/s, got {limit!r}")


# ---------------------------------------------------------------------------- conversion
def _listify(value):
    return value.tolist() if isinstance(value, np.ndarray) else value


def encode_row(row: Mapping) -> dict:
    """What ``datasets`` stores for ``row``: numpy arrays become nested lists (arrow needs them).

    The image is passed through; the ``datasets.Image`` feature encodes it.
    """
    row = with_optional_fields(row)
    out = {name: _listify(row[name]) for name in FIELD_NAMES}
    out["agents"] = {key: _listify(value) for key, value in row["agents"].items()}
    for name in POLYGON_LIST_FIELDS:
        out[name] = [_listify(polygon) for polygon in row[name]]
    out["lanes"] = [
        {
            "centerline": _listify(lane["centerline"]),
            "polygon": _listify(lane["polygon"]),
            "on_route": bool(lane["on_route"]),
            "speed_limit": float(lane["speed_limit"]),
        }
        for lane in row["lanes"]
    ]
    out["red_light_states"] = (
        np.asarray(row["red_light_states"], dtype=np.bool_).reshape(-1, NUM_AGENT_SLICES).tolist()
    )
    out["has_history"] = bool(row["has_history"])
    out["timestamp"] = int(row["timestamp"])
    return out


def _as_array(value, shape: tuple[int | None, ...], dtype) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.dtype == object:
        value = [np.asarray(v) for v in value] if value.size else []
        if value and shape[0] is None and len(shape) > 1:
            value = np.stack([np.asarray(v, dtype=dtype).reshape(shape[1:]) for v in value])
    array = np.asarray(value, dtype=dtype)
    if array.size == 0:
        array = array.reshape(tuple(0 if n is None else n for n in shape))
    return array


def decode_row(stored: Mapping) -> dict:
    """A row read back from a dataset (plain or numpy format) as numpy arrays with exact shapes.

    Empty lists get their full shape (``agents.boxes`` of 0 agents is ``(0, 9, 5)``), so code
    downstream never special-cases them. The image is returned as stored (a PIL image when
    the dataset decodes images).
    """
    out = dict(stored)
    for name, (shape, dtype) in ARRAY_FIELDS.items():
        if name in stored:
            out[name] = _as_array(stored[name], shape, dtype)
    if "agents" in stored:
        agents = stored["agents"]
        out["agents"] = {
            key: _as_array(agents[key], shape, dtype) for key, (shape, dtype) in AGENT_FIELDS.items()
        }
        out["agents"]["type"] = [str(kind) for kind in agents["type"]]
    for name in POLYGON_LIST_FIELDS:
        if name in stored:
            out[name] = [_as_array(polygon, (None, 2), np.float32) for polygon in stored[name]]
    if "red_light_states" in stored:
        out["red_light_states"] = _as_array(stored["red_light_states"], (None, NUM_AGENT_SLICES), np.bool_)
    if "lanes" in stored:
        out["lanes"] = [
            {
                "centerline": _as_array(lane["centerline"], (None, 2), np.float32),
                "polygon": _as_array(lane["polygon"], (None, 2), np.float32),
                "on_route": bool(lane["on_route"]),
                "speed_limit": float(lane["speed_limit"]),
            }
            for lane in stored["lanes"]
        ]
    for name, cast in (("has_history", bool), ("timestamp", int)):
        if name in stored:
            out[name] = cast(stored[name])
    for name in STRING_FIELDS:
        if name in stored:
            out[name] = str(stored[name])
    return out


# ---------------------------------------------------------------------------- compatibility
def _version_key(version: str) -> tuple[int, ...]:
    return tuple(int(part) for part in version.split(".") if part.isdigit())


def check_compatible(
    found_version, found_features: Features | Mapping | None, where: str = "the dataset"
) -> None:
    """Fail unless a loaded dataset has this schema's version and features.

    Args:
        found_version: the schema version stored with the dataset (``None`` when absent).
        found_features: the dataset's ``features`` (``None`` to check the version only).
        where: how to name the dataset in the message, e.g. its path.

    Raises:
        ValueError: saying which version was found and which is expected, and which fields
            are missing, extra or of another type.
    """
    problems = []
    if found_version is None:
        problems.append(f"no schema version is stored (expected {SCHEMA_VERSION!r})")
    elif str(found_version) != SCHEMA_VERSION:
        found = str(found_version)
        if found in SCHEMA_HISTORY:
            newer = [v for v in SCHEMA_HISTORY if _version_key(v) > _version_key(found)]
            added = "; ".join(f"{v} added {SCHEMA_HISTORY[v]}" for v in newer)
            problems.append(
                f"schema version {found!r} found, {SCHEMA_VERSION!r} expected (an older dataset: {added})"
                if newer
                else f"schema version {found!r} found, {SCHEMA_VERSION!r} expected"
            )
        else:
            problems.append(
                f"schema version {found!r} found, {SCHEMA_VERSION!r} expected (a version this release "
                "does not know: upgrade read_vla or rebuild the dataset)"
            )
    if found_features is not None:
        expected = scene_features()
        missing = [name for name in expected if name not in found_features]
        extra = [name for name in found_features if name not in expected]
        changed = [
            name for name in expected if name in found_features and found_features[name] != expected[name]
        ]
        if missing:
            problems.append(f"missing fields: {', '.join(missing)}")
        if extra:
            problems.append(f"extra fields: {', '.join(extra)}")
        for name in changed:
            problems.append(f"field {name!r} is {found_features[name]}, expected {expected[name]}")
    if problems:
        raise ValueError(
            f"{where} does not match read_vla's scene schema {SCHEMA_VERSION}: "
            + "; ".join(problems)
            + ". Rebuild it with this version's data_prep scripts."
        )
