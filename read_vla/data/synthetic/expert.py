"""The expert driver: the route's lane centreline with an IDM speed profile.

The longitudinal model is the Intelligent Driver Model (Treiber et al., 2000), the model
PDM-Closed also uses, extended with a speed cap from the route's curvature (braking ahead
of curves) and with stop points (red lights, yielding, pedestrians) treated as standing
obstacles. Integrated at 0.1 s; a hard position limit keeps the ego's front bumper behind
every obstacle it follows, so the expert never overlaps what it stops for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from read_vla.conventions import EGO_LENGTH, EGO_REAR_TO_CENTER

from .paths import Path

# The ego vehicle (read_vla.conventions): NAVSIM's Chrysler Pacifica, pose at the rear axle.
EGO_FRONT = EGO_REAR_TO_CENTER + EGO_LENGTH / 2  # 4.049 m, rear axle to front bumper

SIM_DT = 0.1  # seconds per integration step
HORIZON = 4.0  # seconds of future
HARD_DECEL = 7.0  # m/s^2, the most the expert ever brakes


@dataclass(frozen=True)
class Driver:
    """Parameters of the expert's longitudinal behaviour."""

    desired_speed: float  # m/s on a free straight road
    max_accel: float = 1.5  # m/s^2 (PDM-Closed's value)
    comfort_decel: float = 2.5  # m/s^2, IDM's comfortable deceleration b
    headway: float = 1.5  # s, IDM's time gap T
    min_gap: float = 2.0  # m, IDM's jam distance s0
    lateral_accel: float = 2.0  # m/s^2 allowed in curves
    curve_decel: float = 1.5  # m/s^2 used to slow down ahead of curves


@dataclass
class Obstacle:
    """Something ahead on the route: ``rear`` is the route arc length of its rear at each step."""

    rear: np.ndarray  # (N + 1,) over the simulation steps
    speed: np.ndarray  # (N + 1,)


def sim_times() -> np.ndarray:
    return SIM_DT * np.arange(int(round(HORIZON / SIM_DT)) + 1)


def curve_speed_cap(
    route: Path, s0: float, driver: Driver, span: float = 160.0
) -> tuple[np.ndarray, np.ndarray]:
    """Speed cap along the route ahead of ``s0``, honouring curvature ahead with braking distance.

    ``cap(s) = min over s' >= s of sqrt(v_curve(s')^2 + 2 b (s' - s))``, ``v_curve =
    sqrt(a_lat / |kappa|)``: the fastest speed from which the driver can still slow to every
    curve's speed at ``b = curve_decel``.

    Returns:
        ``(s_grid, cap)``, both ``(M,)``, on a 1 m grid.
    """
    grid = s0 + np.arange(0.0, span, 1.0)
    kappa = np.abs(route.curvature(grid))
    v_curve = np.sqrt(driver.lateral_accel / np.maximum(kappa, 1e-6))
    v_curve = np.minimum(v_curve, driver.desired_speed)
    term = v_curve**2 + 2 * driver.curve_decel * grid
    best = np.minimum.accumulate(term[::-1])[::-1]
    return grid, np.sqrt(np.maximum(best - 2 * driver.curve_decel * grid, 0.0))


def idm_accel(speed: float, target: float, gap: float, lead_speed: float, driver: Driver) -> float:
    """IDM acceleration with a free-road target ``target`` and one leader (``gap = inf`` for none)."""
    a, b = driver.max_accel, driver.comfort_decel
    if speed <= target:
        free = a * (1.0 - (speed / max(target, 1e-3)) ** 4)
    else:
        # Above the curve cap: slow down firmly but comfortably rather than IDM's steep term.
        free = -min(b, 1.5 * (speed - target))
    if not math.isfinite(gap):
        return free
    s_star = driver.min_gap + max(
        0.0, speed * driver.headway + speed * (speed - lead_speed) / (2 * math.sqrt(a * b))
    )
    return free - a * (s_star / max(gap, 0.05)) ** 2


def drive(route: Path, s0: float, v0: float, driver: Driver, obstacles: list[Obstacle]):
    """Integrate the expert along ``route`` from arc length ``s0`` at speed ``v0``.

    Returns:
        ``(s, v, a)``, each ``(N + 1,)`` at :func:`sim_times`; ``a[0]`` is the acceleration at t = 0.
    """
    times = sim_times()
    n = len(times)
    grid, cap = curve_speed_cap(route, s0, driver)
    s = np.empty(n)
    v = np.empty(n)
    acc = np.empty(n)
    s[0], v[0] = s0, v0
    for k in range(n):
        target = float(np.interp(s[k], grid, cap))
        a = idm_accel(v[k], target, math.inf, 0.0, driver)
        for obstacle in obstacles:
            gap = obstacle.rear[k] - (s[k] + EGO_FRONT)
            if gap < 200.0:
                a = min(a, idm_accel(v[k], target, gap, obstacle.speed[k], driver))
        a = max(a, -HARD_DECEL)
        if v[k] <= 0.0 and a < 0.0:
            a = 0.0
        acc[k] = a
        if k == n - 1:
            break
        v_next = v[k] + a * SIM_DT
        if v_next < 0.0:
            # Come to rest within the step instead of rolling backwards.
            s_next = s[k] + 0.5 * v[k] * (v[k] / -a)
            v_next = 0.0
        else:
            s_next = s[k] + 0.5 * (v[k] + v_next) * SIM_DT
        for obstacle in obstacles:
            limit = obstacle.rear[k + 1] - EGO_FRONT - 0.3
            if s_next > limit:
                s_next = max(s[k], limit)
                v_next = min(v_next, obstacle.speed[k + 1])
        s[k + 1], v[k + 1] = s_next, v_next
    return s, v, acc


def history_arc_lengths(s0: float, v0: float, a0: float, lags: np.ndarray) -> np.ndarray:
    """Arc lengths at ``-lags`` seconds, extrapolating the current speed and acceleration backwards.

    A car accelerating from rest was standing still before it started.
    """
    lags = np.asarray(lags, dtype=np.float64)
    back = v0 * lags - 0.5 * a0 * lags**2
    if a0 > 0.0:
        start = v0 / a0  # seconds since it was at rest
        back = np.where(lags > start, v0 * v0 / (2 * a0), back)
    return s0 - back


def stop_speed(distance: float, decel: float) -> float:
    """Highest speed from which a car can stop within ``distance`` metres at ``decel``."""
    return math.sqrt(2.0 * decel * max(distance, 0.0))
