"""Hand-built scenes with known answers: a straight two-lane road heading along +x."""

from __future__ import annotations

import numpy as np
import pytest

T = 0.5 * np.arange(1, 9)  # plan times


def rect(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float32)


def straight_plan(speed: float, accel: float = 0.0, y=None) -> np.ndarray:
    x = np.maximum(speed * T + 0.5 * accel * T**2, 0.0)
    if accel < 0:
        stop = -speed / accel
        x = np.where(T > stop, speed * stop + 0.5 * accel * stop**2, x)
    y = np.zeros(8) if y is None else np.asarray(y, dtype=np.float64)
    return np.stack([x, y, np.zeros(8)], axis=-1)


def road_row(
    speed=10.0, accel=0.0, agents=(), red_lights=(), token="road", log="log", timestamp=0, speed_limit=10.0
):
    """Ego in the right lane (y = 0) of two eastbound 3.5 m lanes, drivable y in [-1.75, 5.25]."""
    boxes, valid, kinds, velocity = [], [], [], []
    for agent in agents:
        start = np.asarray(agent["box"], dtype=np.float32)
        v = np.asarray(agent.get("velocity", (0.0, 0.0)), dtype=np.float32)
        times = np.concatenate([[0.0], T])
        slices = np.repeat(start[None], 9, axis=0)
        slices[:, 0] += v[0] * times
        slices[:, 1] += v[1] * times
        boxes.append(slices)
        valid.append(np.ones(9, dtype=bool))
        kinds.append(agent.get("type", "vehicle"))
        velocity.append(v)
    lanes = [
        {
            "centerline": np.array([[-50, 0], [250, 0]], np.float32),
            "polygon": rect(-50, 250, -1.75, 1.75),
            "on_route": True,
            "speed_limit": speed_limit,
        },
        {
            "centerline": np.array([[-50, 3.5], [250, 3.5]], np.float32),
            "polygon": rect(-50, 250, 1.75, 5.25),
            "on_route": True,
            "speed_limit": speed_limit,
        },
    ]
    history = np.stack([-speed * np.array([1.5, 1.0, 0.5]), np.zeros(3), np.zeros(3)], axis=-1).astype(
        np.float32
    )
    return {
        "token": token,
        "trajectory": straight_plan(speed, accel).astype(np.float32),
        "ego_velocity": np.array([speed, 0.0], np.float32),
        "ego_acceleration": np.array([accel, 0.0], np.float32),
        "command": "go straight",
        "agents": {
            "boxes": np.array(boxes, np.float32).reshape(-1, 9, 5),
            "valid": np.array(valid, bool).reshape(-1, 9),
            "type": kinds,
            "velocity": np.array(velocity, np.float32).reshape(-1, 2),
        },
        "route": np.array([[-30.0, 0.0], [250.0, 0.0]], np.float32),
        "drivable_area": [rect(-50, 250, -1.75, 5.25)],
        "lanes": lanes,
        "intersections": [],
        "red_lights": [np.asarray(z, np.float32) for z in red_lights],
        "ego_history": history,
        "has_history": True,
        "log_name": log,
        "timestamp": int(timestamp),
    }


@pytest.fixture
def road():
    return road_row
