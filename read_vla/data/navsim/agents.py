"""Annotated objects of a NAVSIM scene as the schema's agents, in the current ego frame.

As NAVSIM builds its tracked objects (``annotations_to_detection_tracks`` and
``gt_boxes_oriented_box`` in ``navsim/planning/scenario_builder/navsim_scenario_utils.py``):

- ``anns.gt_boxes`` rows are ``(x, y, z, length, width, height, yaw)`` in the frame's ego
  (rear-axle) frame; the global box is the 2-D rule ``R(ego heading) (x, y) + ego xy`` with
  heading ``yaw + ego heading`` wrapped (the stored yaw is not wrapped);
- ``anns.gt_velocity_3d[:, :2]`` is used as an ego-frame velocity and rotated by the
  frame's ego heading; only vehicles, pedestrians and bicycles (nuPlan's ``AGENT_TYPES``)
  move, the other classes are static objects with zero velocity;
- objects are matched across frames by ``track_tokens``.

Every object seen at t = 0 or in one of the 8 future frames is one agent, in order of first
appearance; its box at each slice is in the current ego frame, ``valid`` says whether it was
annotated then (invalid slices hold zeros).
"""

from __future__ import annotations

import numpy as np

from read_vla.conventions import NUM_POSES
from read_vla.data.schema import AGENT_TYPES, DYNAMIC_AGENT_TYPES, NUM_AGENT_SLICES
from read_vla.geometry import wrap_angle

from .pickles import NavsimDataError
from .scenes import global_ego_pose, to_ego_frame, to_global_points

# NAVSIM's class names (navsim_scenario_utils.tracked_object_types) -> the schema's AGENT_TYPES.
NAVSIM_AGENT_TYPES = {
    "vehicle": "vehicle",
    "pedestrian": "pedestrian",
    "bicycle": "bicycle",
    "traffic_cone": "traffic_cone",
    "barrier": "barrier",
    "czone_sign": "czone_sign",
    "generic_object": "generic_object",
}
assert set(NAVSIM_AGENT_TYPES.values()) <= set(AGENT_TYPES)


def _annotations(frame: dict, file, token: str) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
    """``(boxes (N, 7), names, velocities (N, 2), track tokens)`` of one frame, checked."""
    anns = frame.get("anns")
    if anns is None:
        raise NavsimDataError(
            file,
            f"frame {frame.get('token')!r} has no 'anns' (annotations); "
            "OpenScene's test logs lack them: use NAVSIM's navtest logs",
            token=token,
            kind="frame",
        )
    try:
        boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        names = [str(name) for name in np.asarray(anns["gt_names"]).reshape(-1)]
        velocity = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)[:, :2]
        tracks = [str(t) for t in anns["track_tokens"]]
    except (KeyError, ValueError, TypeError) as error:
        raise NavsimDataError(
            file, f"frame {frame.get('token')!r}: bad 'anns' ({error})", token=token, kind="frame"
        ) from None
    if not len(boxes) == len(names) == len(velocity) == len(tracks):
        raise NavsimDataError(
            file,
            f"frame {frame.get('token')!r}: 'anns' lists disagree in length (gt_boxes {len(boxes)}, "
            f"gt_names {len(names)}, gt_velocity_3d {len(velocity)}, track_tokens {len(tracks)})",
            token=token,
            kind="frame",
        )
    unknown = sorted(set(names) - set(NAVSIM_AGENT_TYPES))
    if unknown:
        raise NavsimDataError(
            file,
            f"frame {frame.get('token')!r}: unknown object class(es) {', '.join(map(repr, unknown))}; "
            f"NAVSIM knows {', '.join(NAVSIM_AGENT_TYPES)}",
            token=token,
            kind="frame",
        )
    velocity = np.where(np.isfinite(velocity), velocity, 0.0)  # nuPlan stores NaN for unknown speeds
    return boxes, names, velocity, tracks


def scene_agents(frames: list[dict], current: int, file=None) -> dict:
    """The schema's ``agents`` of the scene whose current frame is ``frames[current]``.

    Args:
        frames: the log's frames; ``frames[current + 1 .. current + 8]`` must exist.
        current: index of the current frame.
        file: the log file, for error messages.

    Returns:
        ``{"boxes": (A, 9, 5), "valid": (A, 9), "type": [A], "velocity": (A, 2)}``: boxes
        ``(x, y, heading, length, width)`` and velocities in the current ego frame; an agent
        first seen in a future frame gets its velocity from that frame.
    """
    token = str(frames[current].get("token"))
    origin = global_ego_pose(frames[current])
    order: dict[str, int] = {}
    boxes: list[np.ndarray] = []
    valid: list[np.ndarray] = []
    types: list[str] = []
    velocities: list[np.ndarray] = []
    for slot in range(NUM_AGENT_SLICES):
        frame = frames[current + slot]
        raw, names, velocity, tracks = _annotations(frame, file, token)
        if not len(raw):
            continue
        pose = global_ego_pose(frame)
        centres = to_global_points(pose, raw[:, :2])  # NAVSIM's 2-D rule
        headings = wrap_angle(raw[:, 6] + pose[2])
        relative = to_ego_frame(origin, np.concatenate([centres, headings[:, None]], axis=1))
        c, s = np.cos(pose[2] - origin[2]), np.sin(pose[2] - origin[2])
        moved = np.stack(
            [c * velocity[:, 0] - s * velocity[:, 1], s * velocity[:, 0] + c * velocity[:, 1]], axis=1
        )
        for i, track in enumerate(tracks):
            if track not in order:
                order[track] = len(order)
                boxes.append(np.zeros((NUM_AGENT_SLICES, 5)))
                valid.append(np.zeros(NUM_AGENT_SLICES, dtype=bool))
                kind = NAVSIM_AGENT_TYPES[names[i]]
                types.append(kind)
                velocities.append(moved[i] if kind in DYNAMIC_AGENT_TYPES else np.zeros(2))
            index = order[track]
            if valid[index][slot]:
                continue  # a track listed twice in one frame: NAVSIM keeps both; one box suffices
            boxes[index][slot] = (*relative[i], raw[i, 3], raw[i, 4])
            valid[index][slot] = True
    count = len(types)
    return {
        "boxes": np.asarray(boxes, dtype=np.float32).reshape(count, NUM_AGENT_SLICES, 5),
        "valid": np.asarray(valid, dtype=bool).reshape(count, NUM_AGENT_SLICES),
        "type": types,
        "velocity": np.asarray(velocities, dtype=np.float32).reshape(count, 2),
    }


assert NUM_AGENT_SLICES == NUM_POSES + 1
