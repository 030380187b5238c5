"""Agents of the synthetic world and their motion over the 4 s horizon.

Every agent moves along a :class:`~.geometry.Path` (a lane centreline, the ego's route, a
pedestrian's crossing line) with a closed-form longitudinal profile: constant acceleration
(stopping for good when braking to rest) or a smooth stop at a given distance (queueing at
a red light). Boxes are ``(x, y, heading, length, width)`` in the map frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .paths import Path

# Vehicle classes: (name, length range, width range, height range, sampling weight).
VEHICLE_CLASSES = (
    ("car", (4.0, 4.9), (1.75, 1.95), (1.4, 1.6), 0.62),
    ("suv", (4.6, 5.2), (1.9, 2.05), (1.65, 1.9), 0.2),
    ("van", (5.2, 6.2), (2.0, 2.2), (2.2, 2.6), 0.08),
    ("truck", (7.0, 10.0), (2.4, 2.55), (3.0, 3.6), 0.06),
    ("bus", (10.5, 12.5), (2.5, 2.55), (3.0, 3.3), 0.04),
)
CAR_COLOURS = (
    (200, 200, 205),
    (30, 30, 35),
    (150, 150, 155),
    (160, 30, 30),
    (30, 60, 140),
    (235, 235, 235),
    (60, 90, 60),
    (190, 150, 40),
    (90, 60, 40),
    (110, 120, 130),
)
CLOTHES = (
    (40, 40, 60),
    (150, 40, 40),
    (40, 90, 150),
    (200, 180, 60),
    (60, 60, 60),
    (220, 220, 220),
    (90, 60, 110),
)


@dataclass
class Agent:
    """One traffic participant or obstacle, moving along ``path``."""

    kind: str  # schema agent type: vehicle, pedestrian, bicycle, static_object
    path: Path  # path followed in the map frame
    s0: float  # arc length of the box centre at t = 0
    length: float
    width: float
    height: float
    speed: float = 0.0  # m/s at t = 0, along the path
    accel: float = 0.0  # m/s^2; braking agents come to rest and stay there
    stop_distance: float | None = None  # travel this far, braking smoothly to rest
    lateral: float = 0.0  # offset to the left of the path
    yaw: float = 0.0  # heading offset from the path (parked cars stand a little askew)
    role: str = "background"  # lead, blocker, crossing, background
    shape: str = "car"  # what the renderer draws: car, suv, van, truck, bus, pedestrian, ...
    colour: tuple[int, int, int] = (150, 150, 150)

    def displacement(self, times: np.ndarray) -> np.ndarray:
        """Distance travelled along the path at ``times`` (seconds, >= 0)."""
        t = np.asarray(times, dtype=np.float64)
        v = self.speed
        if v <= 0.0:
            return np.zeros_like(t)
        if self.stop_distance is not None:
            d = max(self.stop_distance, 1e-3)
            a = -v * v / (2 * d)
            t_stop = 2 * d / v
            return np.where(t < t_stop, v * t + 0.5 * a * t * t, d)
        a = self.accel
        if a < 0.0:
            t_stop = v / -a
            return np.where(t < t_stop, v * t + 0.5 * a * t * t, v * v / (-2 * a))
        return v * t + 0.5 * a * t * t

    def speeds(self, times: np.ndarray) -> np.ndarray:
        """Speed along the path at ``times``."""
        t = np.asarray(times, dtype=np.float64)
        v = self.speed
        if v <= 0.0:
            return np.zeros_like(t)
        if self.stop_distance is not None:
            a = -v * v / (2 * max(self.stop_distance, 1e-3))
        else:
            a = self.accel
        return np.maximum(v + a * t, 0.0)

    @property
    def braking(self) -> bool:
        """Whether its brake lights are on (decelerating, or standing in traffic)."""
        return (self.stop_distance is not None and self.speed > 0) or (self.accel < -0.3 and self.speed > 0)

    def boxes(self, times: np.ndarray) -> np.ndarray:
        """``(M, 5)`` map-frame boxes at ``times``."""
        xy, heading = self.path.at(self.s0 + self.displacement(times))
        if self.lateral:
            xy = xy + self.lateral * np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        length = np.full_like(heading, self.length)
        width = np.full_like(heading, self.width)
        return np.concatenate([xy, (heading + self.yaw)[:, None], length[:, None], width[:, None]], axis=1)

    def velocity(self) -> np.ndarray:
        """``(2,)`` map-frame velocity at t = 0."""
        _, heading = self.path.at(np.array([self.s0]))
        return self.speed * np.array([math.cos(heading[0]), math.sin(heading[0])])


def sample_vehicle(rng: np.random.Generator, allow_large: bool = True) -> dict:
    """Size, shape and colour of a random vehicle, as keyword arguments of :class:`Agent`."""
    classes = VEHICLE_CLASSES if allow_large else VEHICLE_CLASSES[:3]
    weights = np.array([c[4] for c in classes])
    name, length, width, height, _ = classes[int(rng.choice(len(classes), p=weights / weights.sum()))]
    base = np.array(CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))], dtype=np.float64)
    colour = tuple(int(c) for c in np.clip(base * rng.uniform(0.85, 1.1) + rng.normal(0, 6, 3), 0, 255))
    return {
        "kind": "vehicle",
        "length": float(rng.uniform(*length)),
        "width": float(rng.uniform(*width)),
        "height": float(rng.uniform(*height)),
        "shape": name,
        "colour": colour,
    }


def sample_pedestrian(rng: np.random.Generator) -> dict:
    colour = CLOTHES[int(rng.integers(len(CLOTHES)))]
    return {
        "kind": "pedestrian",
        "length": float(rng.uniform(0.45, 0.6)),
        "width": float(rng.uniform(0.5, 0.65)),
        "height": float(rng.uniform(1.55, 1.9)),
        "shape": "pedestrian",
        "colour": colour,
    }


def sample_cyclist(rng: np.random.Generator) -> dict:
    colour = CLOTHES[int(rng.integers(len(CLOTHES)))]
    return {
        "kind": "bicycle",
        "length": float(rng.uniform(1.65, 1.85)),
        "width": float(rng.uniform(0.6, 0.75)),
        "height": float(rng.uniform(1.6, 1.8)),
        "shape": "bicycle",
        "colour": colour,
    }


def sample_static(rng: np.random.Generator, shape: str) -> dict:
    """A traffic cone or a road barrier."""
    if shape == "cone":
        return {"kind": "static_object", "length": 0.4, "width": 0.4, "height": 0.75, "shape": "cone"}
    return {
        "kind": "static_object",
        "length": float(rng.uniform(1.2, 2.5)),
        "width": 0.4,
        "height": float(rng.uniform(0.9, 1.2)),
        "shape": "barrier",
    }
