"""Closed-loop simulation of plans: interpolation to 0.1 s, batch LQR tracking, kinematic bicycle.

What NAVSIM does before scoring (navsim/evaluate/pdm_score.py ``transform_trajectory`` and
``get_trajectory_as_array``; .../pdm_planner/simulation/pdm_simulator.py): the 8 poses are
prefixed with the initial ego pose and interpolated to 41 states at 0.1 s; a batch LQR tracker
(.../simulation/batch_lqr.py, batch_lqr_utils.py, after nuplan-devkit's
nuplan/planning/simulation/controller/tracker/lqr.py and tracker_utils.py) computes an
acceleration and a steering rate each step, and a kinematic bicycle with first-order actuator
lags (.../simulation/batch_kinematic_bicycle.py, after nuplan's motion_model/kinematic_bicycle.py)
integrates them with Euler steps. Every metric is computed on the simulated states.

All functions are pure numpy on a batch ``N`` of trajectories; states follow NAVSIM's
``StateIndex`` layout (``config.X`` ... ``config.YAW_ACCEL``, rear-axle quantities).
"""

from __future__ import annotations

import numpy as np

from read_vla.geometry import wrap_angle

from . import config


def initial_state(velocity, acceleration) -> np.ndarray:
    """``(11,)`` state of the ego at t = 0 in its own frame (rear axle at the origin, heading 0).

    As NAVSIM's ``ego_status_to_ego_state``: steering angle, steering rate, yaw rate and yaw
    acceleration start at 0; velocity and acceleration are the logged rear-axle values.
    """
    state = np.zeros(config.STATE_SIZE)
    state[[config.VX, config.VY]] = np.asarray(velocity, dtype=np.float64)[:2]
    state[[config.AX, config.AY]] = np.asarray(acceleration, dtype=np.float64)[:2]
    return state


def interpolate_poses(poses: np.ndarray, times: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``(N, T, 3)`` poses at ``times`` ``(T,)`` to ``query`` ``(Q,)``.

    Headings are unwrapped first (nuPlan's ``InterpolatedTrajectory`` interpolates angles
    along the short way); outside ``times`` the end poses are held, as NAVSIM clips the
    query times to the trajectory's span.
    """
    poses = np.asarray(poses, dtype=np.float64)
    query = np.clip(query, times[0], times[-1])
    index = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    w = ((query - times[index]) / (times[index + 1] - times[index]))[None, :, None]
    unwrapped = poses.copy()
    unwrapped[..., 2] = np.unwrap(poses[..., 2], axis=-1)
    out = unwrapped[:, index] * (1 - w) + unwrapped[:, index + 1] * w
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def plan_to_reference(plans: np.ndarray, num_steps: int = config.NUM_STEPS) -> np.ndarray:
    """``(N, 8, 3)`` ego-frame plans -> ``(N, num_steps + 1, 3)`` poses at 0.1 s, t = 0 first."""
    plans = np.asarray(plans, dtype=np.float64)
    N, K, _ = plans.shape
    poses = np.concatenate([np.zeros((N, 1, 3)), plans], axis=1)
    times = config.PLAN_DT * np.arange(K + 1)
    return interpolate_poses(poses, times, config.INTERVAL * np.arange(num_steps + 1))


# ---------------------------------------------------------------------------- LQR profile fit
def _penalty_rows(rows: int) -> np.ndarray:
    """``(rows, rows + 1)`` regulariser of the acceleration fit, as NAVSIM builds it.

    batch_lqr_utils.py ``_make_banded_difference_matrix`` means a difference matrix but sets
    the ``+1`` band first and then the ``-1`` diagonal by assignment, which overwrites every
    ``+1`` except the last row's: the "jerk" penalty is on the accelerations themselves
    (``-a_j``) and on the last difference only. The tracker's velocity fit, and with it every
    simulated plan that brakes or accelerates, depends on it, so it is kept as it is.
    """
    band = np.zeros((rows, rows + 1))
    band[:, 1:] = np.eye(rows)
    band[:, :-1] = -np.eye(rows)
    return band


def _fit_profiles(
    poses: np.ndarray, dt: float, tracker: config.TrackerConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles ``(N, T - 1)`` of reference poses ``(N, T, 3)``.

    batch_lqr_utils.py ``get_velocity_curvature_profiles_with_derivatives_from_poses``: two
    regularised least-squares fits, initial velocity + accelerations from the xy displacements
    (``_penalty_rows``), then initial curvature + curvature rates from the heading displacements
    (curvature-rate penalty).
    """
    N, T, _ = poses.shape
    M = T - 1  # displacements
    diff = np.diff(poses, axis=1)
    xy = diff[..., :2]
    dheading = wrap_angle(diff[..., 2])
    headings = poses[:, :-1, 2]

    # Velocity: displacement_k = dt * (v0 + dt * sum_{j<k} a_j) along heading_k.
    y = xy.reshape(N, -1)  # (N, 2M) interleaved (dx, dy)
    column = np.zeros((N, 2 * M))
    column[:, 0::2] = np.cos(headings)
    column[:, 1::2] = np.sin(headings)
    A = np.repeat(column[..., None] * dt**2, M, axis=2)  # (N, 2M, M)
    A[..., 0] = column * dt
    upper = np.repeat(np.triu(np.ones((M, M), dtype=bool), k=1), 2, axis=0)
    A[:, upper] = 0.0
    R = np.concatenate([np.zeros((M - 2, 1)), _penalty_rows(M - 2)], axis=1)  # (M - 2, M)
    At = A.transpose(0, 2, 1)
    # NAVSIM takes the pseudo-inverse; the regularised normal matrix is positive definite,
    # so solving it gives the same least-squares solution at a fraction of the cost.
    x = np.linalg.solve(
        At @ A + tracker.jerk_penalty * (R.T @ R)[None], np.einsum("bij,bj->bi", At, y)[..., None]
    )[..., 0]  # (N, M): v0, a_0 .. a_{M-2}
    velocity = x[:, :1] + np.concatenate([np.zeros((N, 1)), np.cumsum(x[:, 1:] * dt, axis=1)], axis=1)

    # Curvature: dheading_k = dt * v_k * (kappa0 + dt * sum_{j<k} kappa_rate_j).
    B = np.repeat(np.tri(M)[None], N, axis=0)
    B[:, :, 0] = velocity * dt
    B[:, 1:, 1:] *= (velocity * dt**2)[:, 1:, None]
    Q = tracker.curvature_rate_penalty * np.eye(M)
    Q[0, 0] = tracker.initial_curvature_penalty
    Bt = B.transpose(0, 2, 1)
    k = np.linalg.solve(Bt @ B + Q[None], np.einsum("bij,bj->bi", Bt, dheading)[..., None])[..., 0]
    curvature = k[:, :1] + np.concatenate([np.zeros((N, 1)), np.cumsum(k[:, 1:] * dt, axis=1)], axis=1)
    return velocity, curvature


# ---------------------------------------------------------------------------- one tracker step
def _track_step(
    index: int,
    states: np.ndarray,
    reference: np.ndarray,
    velocity_profile: np.ndarray,
    curvature_profile: np.ndarray,
    dt: float,
    tracker: config.TrackerConfig,
    wheel_base: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and steering-rate commands ``(N,)`` at step ``index`` (batch_lqr.py ``track_trajectory``)."""
    N = len(states)
    H = tracker.tracking_horizon
    target = reference[:, index]
    dx, dy = states[:, config.X] - target[:, 0], states[:, config.Y] - target[:, 1]
    lateral_error = -dx * np.sin(target[:, 2]) + dy * np.cos(target[:, 2])
    heading_error = wrap_angle(states[:, config.HEADING] - target[:, 2])
    velocity = states[:, config.VX]
    lateral = np.stack([lateral_error, heading_error, states[:, config.STEER]], axis=-1)

    num_profile = velocity_profile.shape[1]
    ref_index = min(index + H, num_profile - 1)
    ref_velocity = velocity_profile[:, ref_index]
    curvature = np.empty((N, H))
    length = ref_index - index
    curvature[:, :length] = curvature_profile[:, index:ref_index]
    curvature[:, length:] = curvature_profile[:, ref_index, None]

    accel = np.zeros(N)
    steering_rate = np.zeros(N)
    stop = (ref_velocity <= tracker.stopping_velocity) & (velocity <= tracker.stopping_velocity)
    accel[stop] = -tracker.stopping_proportional_gain * (velocity[stop] - ref_velocity[stop])
    go = ~stop
    if go.any():
        # One-step longitudinal LQR on v_{k+H} = v_k + H dt a.
        b = H * dt
        error = velocity[go] - ref_velocity[go]
        accel[go] = -(b * tracker.q_longitudinal * error) / (
            b * tracker.q_longitudinal * b + tracker.r_longitudinal
        )
        v_profile = velocity[go, None] + np.concatenate(
            [np.zeros((go.sum(), 1)), np.cumsum(np.repeat(accel[go, None], H - 1, axis=1) * dt, axis=1)],
            axis=1,
        )  # (n, H)
        steering_rate[go] = _lateral_lqr(lateral[go], v_profile, curvature[go], dt, tracker, wheel_base)
    return accel, steering_rate


def _lateral_lqr(
    lateral: np.ndarray,
    velocity: np.ndarray,
    curvature: np.ndarray,
    dt: float,
    tracker: config.TrackerConfig,
    wheel_base: float,
) -> np.ndarray:
    """Steering rate ``(n,)`` minimising the lateral state error H steps ahead (batch_lqr.py)."""
    n, H = velocity.shape
    # The step matrix [[1, v dt, 0], [0, 1, v dt / L], [0, 0, 1]] has closed-form products:
    # ``error`` is the zero-input lateral state after H steps (A x0 + g), ``B`` the input column.
    vdt = velocity * dt  # (n, H)
    before = np.concatenate([np.zeros((n, 1)), np.cumsum(vdt, axis=1)[:, :-1]], axis=1)  # sum_{j<k}
    turned = np.concatenate([np.zeros((n, 1)), np.cumsum(vdt * curvature, axis=1)[:, :-1]], axis=1)
    e0, e1, e2 = lateral[:, 0], lateral[:, 1], lateral[:, 2]
    heading_k = e1[:, None] + e2[:, None] / wheel_base * before - turned  # e1 before step k
    error = np.stack(
        [
            e0 + (vdt * heading_k).sum(axis=1),
            e1 + e2 / wheel_base * vdt.sum(axis=1) - (vdt * curvature).sum(axis=1),
            e2,
        ],
        axis=-1,
    )
    steps = dt * np.arange(H)  # b2 before step k
    b1_k = np.concatenate([np.zeros((n, 1)), np.cumsum(vdt * steps / wheel_base, axis=1)[:, :-1]], axis=1)
    B = np.stack(
        [(vdt * b1_k).sum(axis=1), (vdt * steps / wheel_base).sum(axis=1), np.full(n, H * dt)], axis=-1
    )
    error[:, 1:] = np.arctan2(np.sin(error[:, 1:]), np.cos(error[:, 1:]))
    q = np.asarray(tracker.q_lateral)
    bq = B * q  # (n, 3): B^T Q with diagonal Q
    return -(bq * error).sum(-1) / ((bq * B).sum(-1) + tracker.r_lateral)


# ---------------------------------------------------------------------------- motion model
def _propagate(
    states: np.ndarray,
    accel_cmd: np.ndarray,
    steering_rate_cmd: np.ndarray,
    dt: float,
    bicycle: config.BicycleConfig,
    wheel_base: float,
) -> np.ndarray:
    """One Euler step of the kinematic bicycle with actuator lags (batch_kinematic_bicycle.py)."""
    out = states.copy()
    accel, steer = states[:, config.AX], states[:, config.STEER]
    # First-order lags on acceleration and steering angle.
    ideal_steer = dt * steering_rate_cmd + steer
    new_accel = dt / (dt + bicycle.accel_time_constant) * (accel_cmd - accel) + accel
    new_steer = dt / (dt + bicycle.steering_angle_time_constant) * (ideal_steer - steer) + steer
    new_steering_rate = (new_steer - steer) / dt
    # The derivatives use the current speed and steering angle, the lagged commands.
    speed = states[:, config.VX]
    heading = states[:, config.HEADING]
    out[:, config.X] = states[:, config.X] + dt * speed * np.cos(heading)
    out[:, config.Y] = states[:, config.Y] + dt * speed * np.sin(heading)
    out[:, config.HEADING] = wrap_angle(heading + dt * speed * np.tan(steer) / wheel_base)
    out[:, config.VX] = speed + dt * new_accel
    out[:, config.VY] = 0.0
    out[:, config.STEER] = np.clip(
        steer + dt * new_steering_rate, -bicycle.max_steering_angle, bicycle.max_steering_angle
    )
    out[:, config.YAW_RATE] = out[:, config.VX] * np.tan(out[:, config.STEER]) / wheel_base
    out[:, config.AX] = new_accel
    out[:, config.AY] = 0.0
    out[:, config.YAW_ACCEL] = (out[:, config.YAW_RATE] - states[:, config.YAW_RATE]) / dt
    out[:, config.STEER_RATE] = new_steering_rate
    return out


def simulate(
    reference: np.ndarray,
    start: np.ndarray,
    dt: float = config.INTERVAL,
    tracker: config.TrackerConfig = config.TRACKER,
    bicycle: config.BicycleConfig = config.BICYCLE,
    vehicle: config.Vehicle = config.PACIFICA,
) -> np.ndarray:
    """Track reference poses with the LQR controller and the kinematic bicycle.

    Args:
        reference: ``(N, T, 3)`` poses at ``dt`` (t = 0 first), e.g. ``plan_to_reference``.
        start: ``(11,)`` or ``(N, 11)`` initial state (``initial_state``).

    Returns:
        ``(N, T, 11)`` simulated states; state 0 is ``start``.
    """
    reference = np.asarray(reference, dtype=np.float64)
    N, T, _ = reference.shape
    states = np.zeros((N, T, config.STATE_SIZE))
    states[:, 0] = start
    velocity_profile, curvature_profile = _fit_profiles(reference, dt, tracker)
    for index in range(1, T):
        accel, steering_rate = _track_step(
            index - 1,
            states[:, index - 1],
            reference,
            velocity_profile,
            curvature_profile,
            dt,
            tracker,
            vehicle.wheel_base,
        )
        states[:, index] = _propagate(
            states[:, index - 1], accel, steering_rate, dt, bicycle, vehicle.wheel_base
        )
    return states


def simulate_plans(plans: np.ndarray, start: np.ndarray) -> np.ndarray:
    """``(N, 8, 3)`` ego-frame plans -> ``(N, 41, 11)`` simulated states (NAVSIM's pipeline)."""
    return simulate(plan_to_reference(plans), start)
