"""Post-hoc differentiable trajectory refinement on a risk field (Sec. 3.4, Eq. refine).

Given predicted trajectories ``tau_0 = {(x_k, y_k, theta_k)}`` and a risk field, only the
trajectories whose initial mean risk exceeds ``rho`` are moved, by minimising

    L_refine = lambda_risk * L_risk + lambda_traj * L_traj,   L_risk = mean_k R(x_k, y_k, t_k)

over the waypoint positions and headings with Adam; the planner is never queried again.
Positions are optimised through an invertible linear change of variables, their second
differences (a preconditioner: the same trajectories are reachable, but a hazard at one
pose bends the trajectory before it instead of denting one waypoint against the smoothness
of its neighbours). ``L_traj`` is a weighted sum of six terms, all per trajectory:

* ``keep``: mean squared displacement from the initial positions (m^2) plus, with its own
  weight, ``mean_k (1 - cos(theta_k - theta_k^0))`` for the headings;
* ``heading``: ``mean_k f_k (1 - cos(theta_k - phi_k))`` with ``phi_k`` the direction of
  motion at pose ``k`` (central difference, the ego origin prepended) and
  ``f_k = min(1, v_k / turn_speed)`` its speed's share (``v_k`` the slower of the current
  and the initial speed at pose ``k``): a standing car has no direction of motion to follow;
* ``smooth``: mean squared acceleration (finite differences, the ego origin at ``t = 0``
  prepended) of the *displacement* from the initial trajectory, so refinement adds no kinks
  but does not straighten a turn the planner chose;
* ``accel`` / ``jerk``: mean squared excess of the acceleration / jerk magnitude of the
  refined trajectory beyond ``max_accel`` / ``max_jerk`` (zero inside the bounds);
* ``progress``: squared shortfall of the final pose's progress along the initial
  trajectory's direction (origin to initial final pose) below the initial progress.

The threshold is absolute (``rho``, for fields whose safe cells sit near 0, like the
rule-based one) or, with ``rho_quantile = q``, relative to each scene's own field: a
trajectory is refined when its mean risk exceeds the ``q``-quantile of its scene's field
over every cell and slice. A learned field need not reach 0 on drivable cells (a field
that has not learned the scene spreads its prior over every road cell), and an absolute
``rho`` below that floor refines every plan; a quantile refines the plans that run through
the scene's riskier part whatever the field's scale.

Headings follow motion only where there is motion: refinement turns pose ``k`` away from
its initial heading by at most ``max_curvature * s_k``, with ``s_k`` the distance driven up
to it (the shorter of the initial and the refined path), so a vehicle that stands keeps
its heading exactly and a slow one turns little, whatever sideways nudge the risk gives.

Every trajectory is optimised independently (the losses are summed, and Adam is
elementwise), so batching and chunking do not change any result. The iterate with the
lowest objective is returned, so a refined trajectory never ends worse on ``L_refine`` than
it started.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from read_vla.field.grid import FieldGrid
from read_vla.geometry import wrap_angle

__all__ = [
    "RefineConfig",
    "RefineResult",
    "field_quantile",
    "refine_trajectories",
    "trajectory_regulariser",
    "trajectory_risk",
]


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class RefineConfig:
    """Constants of the refinement (defaults: risk values in [0, 1], NAVSIM's 8 x 0.5 s poses)."""

    rho: float = 0.1  # refine only trajectories whose initial mean risk is above this
    rho_quantile: float | None = None  # if set, the threshold is this quantile of the scene's field
    steps: int = 100  # Adam steps
    lr: float = 0.05  # Adam learning rate (m/s^2 of second difference, radians), cosine-decayed to 0
    lambda_risk: float = 1.0  # weight of L_risk, the mean risk along the trajectory
    lambda_traj: float = 1.0  # weight of L_traj, the trajectory regulariser
    keep_weight: float = 0.02  # per m^2 of mean squared displacement from the initial positions
    keep_heading_weight: float = 0.1  # per unit of mean (1 - cos) heading change from the initial
    heading_weight: float = 0.5  # per unit of mean (1 - cos) between heading and direction of motion
    smooth_weight: float = 0.02  # per (m/s^2)^2 of mean squared acceleration of the displacement
    accel_weight: float = 0.1  # per (m/s^2)^2 of mean squared acceleration beyond max_accel
    max_accel: float = 4.0  # m/s^2, acceleration magnitude allowed without penalty
    jerk_weight: float = 0.1  # per (m/s^3)^2 of mean squared jerk beyond max_jerk
    max_jerk: float = 4.0  # m/s^3, jerk magnitude allowed without penalty
    progress_weight: float = 1.0  # per m^2 of final progress lost along the initial direction
    min_motion: float = 0.1  # metres: below this, the initial plan gives no direction of progress
    turn_speed: float = 1.0  # m/s: the heading term follows motion fully from this speed, less below
    max_curvature: float = 0.2  # 1/m (5 m radius): most refinement may turn a pose per metre driven to it
    chunk_poses: int = 16384  # poses optimised at once (bounds memory; results do not depend on it)

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if value is None and item.name == "rho_quantile":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"RefineConfig.{item.name} must be a finite number, got {value!r}")
        if self.rho_quantile is not None and not 0.0 <= self.rho_quantile <= 1.0:
            raise ValueError(f"RefineConfig.rho_quantile must lie in [0, 1], got {self.rho_quantile}")
        for name in ("steps", "chunk_poses"):
            value = getattr(self, name)
            minimum = 0 if name == "steps" else 1
            if not isinstance(value, int) or value < minimum:
                raise ValueError(f"RefineConfig.{name} must be an integer >= {minimum}, got {value!r}")
        for name in ("lr", "max_accel", "max_jerk", "min_motion", "turn_speed", "max_curvature"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RefineConfig.{name} must be > 0, got {getattr(self, name)}")
        for item in fields(self):
            if item.name.endswith("_weight") or item.name.startswith("lambda_"):
                if getattr(self, item.name) < 0:
                    raise ValueError(f"RefineConfig.{item.name} must be >= 0, got {getattr(self, item.name)}")


@dataclass
class RefineResult:
    """Output of ``refine_trajectories``; leading dims ``L`` are ``(B,)`` or ``(B, M)`` as given.

    Attributes:
        trajectories: ``(*L, K, 3)`` in the input dtype; rows not refined are the input bit for bit.
        risk_before: ``(*L,)`` float32 mean risk of the input trajectories.
        risk_after: ``(*L,)`` float32 mean risk of the returned trajectories (``== risk_before``
            where not refined).
        refined: ``(*L,)`` bool, True where ``risk_before > threshold`` and the trajectory was
            optimised.
        threshold: ``(B,)`` float32, the threshold of every field sample: ``rho``, or the
            ``rho_quantile``-quantile of that sample's field.
    """

    trajectories: torch.Tensor
    risk_before: torch.Tensor
    risk_after: torch.Tensor
    refined: torch.Tensor
    threshold: torch.Tensor


# ---------------------------------------------------------------------------- helpers
def _field_batch(field) -> int | None:
    size = getattr(field, "batch_size", None)
    return int(size) if isinstance(size, int) else None


def trajectory_risk(field, positions: torch.Tensor) -> torch.Tensor:
    """Risk at every pose, pose ``k`` queried at slice ``k``.

    Args:
        field: any object with ``query(points (B, N, 2), slice_index (B, N) long) -> (B, N)``.
        positions: ``(B, M, K, 2)`` waypoint positions ``(x, y)`` in metres.

    Returns:
        ``(B, M, K)`` float32, differentiable with respect to ``positions``.
    """
    B, M, K, _ = positions.shape
    slice_index = torch.arange(K, device=positions.device).repeat(M).expand(B, M * K)
    values = field.query(positions.reshape(B, M * K, 2), slice_index)
    if tuple(values.shape) != (B, M * K):
        raise ValueError(
            f"field.query returned shape {tuple(values.shape)} for points of shape {(B, M * K, 2)}; "
            f"expected {(B, M * K)}"
        )
    return values.to(torch.float32).reshape(B, M, K)


def field_quantile(field, q: float) -> torch.Tensor:
    """``(B,)`` float32: the ``q``-quantile of every field sample's values over all its cells
    and slices.

    Args:
        field: an object with ``sample_grid() -> (B, T, H, W)`` (e.g. ``GaussianRiskField``),
            or with a ``grid`` (``FieldGrid``) and ``query``, queried at every cell centre.
        q: the quantile, in [0, 1] (linear interpolation between cell values).
    """
    with torch.no_grad():
        if hasattr(field, "sample_grid"):
            values = field.sample_grid()
        elif isinstance(getattr(field, "grid", None), FieldGrid) and _field_batch(field) is not None:
            grid, B = field.grid, _field_batch(field)
            device = getattr(field, "device", None)
            centres = grid.cell_centers(device=device).reshape(1, -1, 2)  # (1, N, 2), N = H * W
            T, N = grid.num_slices, centres.shape[1]
            points = centres.repeat(1, T, 1).expand(B, T * N, 2)
            slices = torch.arange(T, device=device).repeat_interleave(N).expand(B, T * N)
            values = field.query(points, slices)
        else:
            raise TypeError(
                f"rho_quantile needs the whole field: {type(field).__name__} has neither sample_grid() "
                "nor a FieldGrid grid with batch_size; pass an absolute rho instead"
            )
        values = values.to(torch.float32).reshape(values.shape[0], -1)
        return torch.quantile(values, q, dim=1)


def _default_times(field, K: int, device) -> torch.Tensor:
    grid = getattr(field, "grid", None)
    if grid is not None and hasattr(grid, "slice_times") and getattr(grid, "num_slices", 0) >= K:
        return grid.slice_times(device=device, dtype=torch.float32)[:K]
    return FieldGrid(num_slices=K).slice_times(device=device, dtype=torch.float32)


def _check_times(times, K: int, device) -> torch.Tensor:
    times = torch.as_tensor(times, dtype=torch.float32, device=device)
    if times.shape != (K,):
        raise ValueError(
            f"times must have shape (K,) = ({K},) matching the trajectories, got {tuple(times.shape)}"
        )
    if not torch.isfinite(times).all() or float(times[0]) <= 0 or (K > 1 and bool((times.diff() <= 0).any())):
        raise ValueError(
            f"times must be finite, positive and strictly increasing seconds, got {times.tolist()}"
        )
    return times


def _derivatives(positions: torch.Tensor, times: torch.Tensor):
    """Acceleration ``(..., K-1, 2)`` and jerk ``(..., K-2, 2)`` of ``positions (..., K, 2)``.

    Finite differences on non-uniform times with the ego origin at ``t = 0`` prepended.
    """
    origin = positions.new_zeros(*positions.shape[:-2], 1, 2)
    points = torch.cat([origin, positions], dim=-2)  # (..., K+1, 2)
    t = torch.cat([times.new_zeros(1), times])  # (K+1,)
    dt = t.diff()  # (K,)
    velocity = points.diff(dim=-2) / dt[:, None]  # (..., K, 2) at the interval midpoints
    t_mid = 0.5 * (t[1:] + t[:-1])
    accel = velocity.diff(dim=-2) / t_mid.diff()[:, None]  # (..., K-1, 2)
    t_acc = 0.5 * (t_mid[1:] + t_mid[:-1])
    jerk = accel.diff(dim=-2) / t_acc.diff()[:, None]  # (..., K-2, 2)
    return accel, jerk


def _norm(vectors: torch.Tensor) -> torch.Tensor:
    # The tiny floor keeps the gradient finite at exactly zero.
    return torch.sqrt((vectors**2).sum(dim=-1) + 1e-12)


def _mean(values: torch.Tensor) -> torch.Tensor:
    """Mean over the last dim, 0 when it is empty (K too short for that derivative)."""
    if values.shape[-1] == 0:
        return values.new_zeros(values.shape[:-1])
    return values.mean(dim=-1)


def trajectory_regulariser(
    positions: torch.Tensor,
    headings: torch.Tensor,
    initial: torch.Tensor,
    times: torch.Tensor,
    config: RefineConfig,
) -> torch.Tensor:
    """``L_traj`` per trajectory (see the module docstring for every term).

    Args:
        positions: ``(..., K, 2)`` current waypoint positions.
        headings: ``(..., K)`` current headings in radians (need not be wrapped).
        initial: ``(..., K, 3)`` the initial trajectory.
        times: ``(K,)`` pose times in seconds.
        config: the weights and bounds.

    Returns:
        ``(...)`` float32.
    """
    c = config
    p0, h0 = initial[..., :2], initial[..., 2]
    keep = ((positions - p0) ** 2).sum(dim=-1).mean(dim=-1)
    keep_heading = (1.0 - torch.cos(headings - h0)).mean(dim=-1)

    motion, speed = _motion(positions, times)
    length = _norm(motion)
    along = motion[..., 0] * torch.cos(headings) + motion[..., 1] * torch.sin(headings)
    share = _turn_share(speed, _motion(p0, times)[1], c)
    heading = (share * (1.0 - along / length.clamp_min(1e-6))).mean(dim=-1)

    accel_disp, _ = _derivatives(positions - p0, times)
    smooth = _mean((accel_disp**2).sum(dim=-1))
    accel, jerk = _derivatives(positions, times)
    accel_excess = _mean(torch.relu(_norm(accel) - c.max_accel) ** 2)
    jerk_excess = _mean(torch.relu(_norm(jerk) - c.max_jerk) ** 2)

    end0 = p0[..., -1, :]
    reach0 = _norm(end0)
    direction = end0 / reach0.clamp_min(c.min_motion)[..., None]
    moving = (reach0 > c.min_motion).to(positions.dtype)
    shortfall = torch.relu(reach0 - (positions[..., -1, :] * direction).sum(dim=-1)) * moving
    progress = shortfall**2

    return (
        c.keep_weight * keep
        + c.keep_heading_weight * keep_heading
        + c.heading_weight * heading
        + c.smooth_weight * smooth
        + c.accel_weight * accel_excess
        + c.jerk_weight * jerk_excess
        + c.progress_weight * progress
    )


def _motion(positions: torch.Tensor, times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Direction of motion ``(..., K, 2)`` and speed ``(..., K)`` m/s at every pose.

    Central differences with the ego origin before pose 0, a backward one at the last pose.
    """
    origin = positions.new_zeros(*positions.shape[:-2], 1, 2)
    padded = torch.cat([origin, positions], dim=-2)  # (..., K+1, 2)
    central = padded[..., 2:, :] - padded[..., :-2, :]  # (..., K-1, 2) at poses 0 .. K-2
    last = padded[..., -1:, :] - padded[..., -2:-1, :]  # backward difference at the final pose
    motion = torch.cat([central, last], dim=-2)  # (..., K, 2)
    t = torch.cat([times.new_zeros(1), times])  # (K+1,)
    span = torch.cat([t[2:] - t[:-2], t[-1:] - t[-2:-1]])  # (K,) seconds each difference covers
    return motion, _norm(motion) / span


def _turn_share(speed: torch.Tensor, initial_speed: torch.Tensor, config: RefineConfig) -> torch.Tensor:
    """``f = min(1, v / turn_speed)`` with ``v`` the slower of the current and the initial speed.

    The initial speed counts too: refinement may nudge a standing plan sideways, and that
    nudge is not a reason to turn the vehicle.
    """
    return (torch.minimum(speed, initial_speed) / config.turn_speed).clamp(max=1.0)


def _driven(positions: torch.Tensor) -> torch.Tensor:
    """``(..., K)`` path length in metres from the ego origin to every pose."""
    origin = positions.new_zeros(*positions.shape[:-2], 1, 2)
    steps = torch.linalg.vector_norm(torch.cat([origin, positions], dim=-2).diff(dim=-2), dim=-1)
    return steps.cumsum(dim=-1)


# ---------------------------------------------------------------------------- optimisation
def _double_sum(K: int, device) -> torch.Tensor:
    """``(K, K)`` lower-triangular ``L[k, j] = k - j + 1``: positions from second differences.

    ``L`` inverts the second difference with the origin prepended (and a zero velocity
    change at ``t = 0``): ``d = L z`` has ``d_k - 2 d_{k-1} + d_{k-2} = z_k``. It is invertible,
    so optimising ``z`` reaches exactly the trajectories that optimising positions reaches.
    """
    k = torch.arange(K, device=device)
    offset = (k[:, None] - k[None, :]).to(torch.float32)
    return torch.where(offset >= 0, offset + 1.0, torch.zeros_like(offset))


def _optimise(field, initial: torch.Tensor, valid: torch.Tensor, times: torch.Tensor, config: RefineConfig):
    """Adam on packed trajectories ``initial (B, m, K, 3)``; ``valid (B, m)`` marks real rows.

    The waypoint positions are optimised through an invertible linear change of variables
    (a preconditioner): ``positions = initial + dt^2 * L z`` with ``z`` the second
    differences of the displacement, in m/s^2. Adam on the positions themselves moves the
    one pose that meets a hazard against the smoothness term of its neighbours, which takes
    hundreds of steps to spread; on ``z`` a hazard at pose k bends the whole trajectory
    before it at once. Headings turn from the initial ones by ``b tanh(turn / b)``, with
    ``turn`` optimised and ``b = max_curvature * s`` (``s`` the distance driven to the pose,
    the shorter of the initial and current path, held fixed within a step), so a standing
    pose keeps its heading.

    Returns the best iterate ``(B, m, K, 3)`` (headings unwrapped) per row.
    """
    B, m, K, _ = initial.shape
    basis = _double_sum(K, initial.device) * float(times.diff(prepend=times.new_zeros(1)).mean()) ** 2
    second = initial.new_zeros(B, m, K, 2, requires_grad=True)
    turn = initial.new_zeros(B, m, K, requires_grad=True)
    initial_driven = _driven(initial[..., :2])
    optimiser = torch.optim.Adam([second, turn], lr=config.lr)
    mask = valid.to(torch.float32)
    best = initial.clone()
    best_loss = torch.full(valid.shape, math.inf, device=initial.device)

    def objective() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # loss (B, m), poses
        positions = initial[..., :2] + torch.einsum("kj,bmjc->bmkc", basis, second)
        bound = config.max_curvature * torch.minimum(_driven(positions.detach()), initial_driven)
        headings = initial[..., 2] + bound * torch.tanh(turn / bound.clamp_min(1e-6))
        risk = trajectory_risk(field, positions).mean(dim=-1)
        regulariser = trajectory_regulariser(positions, headings, initial, times, config)
        return config.lambda_risk * risk + config.lambda_traj * regulariser, positions, headings

    def remember(loss: torch.Tensor, positions: torch.Tensor, headings: torch.Tensor) -> None:
        with torch.no_grad():
            better = (loss < best_loss) & valid
            current = torch.cat([positions, headings[..., None]], dim=-1)
            best.copy_(torch.where(better[..., None, None], current, best))
            best_loss.copy_(torch.where(better, loss, best_loss))

    for step in range(config.steps):
        loss, positions, headings = objective()
        remember(loss.detach(), positions.detach(), headings.detach())
        # autograd.grad, not backward: nothing accumulates in the field's own tensors.
        grad_z, grad_h = torch.autograd.grad((loss * mask).sum(), [second, turn])
        second.grad, turn.grad = grad_z, grad_h
        for group in optimiser.param_groups:
            group["lr"] = config.lr * 0.5 * (1.0 + math.cos(math.pi * step / config.steps))
        optimiser.step()
    with torch.no_grad():
        remember(*objective())
    return best


def refine_trajectories(
    trajectories: torch.Tensor,
    field,
    config: RefineConfig | None = None,
    times: torch.Tensor | None = None,
) -> RefineResult:
    """Refine the trajectories whose mean risk on ``field`` exceeds the threshold (Eq. refine):
    ``config.rho``, or the ``config.rho_quantile``-quantile of each sample's field.

    Args:
        trajectories: ``(B, K, 3)`` poses ``(x, y, heading)`` in the ego frame, one per field
            sample, or ``(B, M, K, 3)`` with ``M`` candidates per field sample.
        field: any object with ``query(points (B, N, 2), slice_index (B, N) long) -> (B, N)``
            (e.g. ``GaussianRiskField``); pose ``k`` is queried at slice ``k``.
        config: the refinement constants; default ``RefineConfig()``.
        times: ``(K,)`` pose times in seconds for the kinematic terms; default the field grid's
            slice times when it has a grid, else those of a ``FieldGrid`` with ``K`` slices.

    Returns:
        ``RefineResult``; headings of refined trajectories are wrapped to (-pi, pi].
    """
    config = config or RefineConfig()
    if not hasattr(field, "query"):
        raise TypeError(f"field must have a query(points, slice_index) method, got {type(field).__name__}")
    if (
        not isinstance(trajectories, torch.Tensor)
        or trajectories.dim() not in (3, 4)
        or trajectories.shape[-1] != 3
    ):
        shape = (
            tuple(trajectories.shape)
            if isinstance(trajectories, torch.Tensor)
            else type(trajectories).__name__
        )
        raise ValueError(
            f"trajectories must have shape (B, K, 3) or (B, M, K, 3) of (x, y, heading), got {shape}"
        )
    single = trajectories.dim() == 3
    traj = trajectories.detach().to(torch.float32)
    traj = traj[:, None] if single else traj  # (B, M, K, 3)
    B, M, K, _ = traj.shape
    if K == 0:
        raise ValueError("trajectories have no poses (K = 0)")
    if not torch.isfinite(traj).all():
        raise ValueError("trajectories contain NaN or Inf")
    field_batch = _field_batch(field)
    if field_batch is not None and field_batch != B:
        raise ValueError(f"trajectories have batch {B} but the field has batch_size {field_batch}")
    times = _default_times(field, K, traj.device) if times is None else _check_times(times, K, traj.device)

    with torch.no_grad():
        risk_before = trajectory_risk(field, traj[..., :2]).mean(dim=-1)  # (B, M)
    if not torch.isfinite(risk_before).all():
        raise ValueError("field.query returned NaN or Inf along the trajectories")
    if config.rho_quantile is None:
        threshold = torch.full((B,), float(config.rho), device=traj.device)
    else:
        threshold = field_quantile(field, config.rho_quantile).to(traj.device)
        if threshold.shape != (B,) or not torch.isfinite(threshold).all():
            raise ValueError(
                f"the field's {config.rho_quantile:g}-quantile must be {B} finite values, one per field "
                f"sample; got shape {tuple(threshold.shape)} (NaN or Inf in the field?)"
            )
    refined = risk_before > threshold[:, None]
    out = trajectories.detach().clone()
    out4 = out[:, None] if single else out  # a view: writes land in out
    risk_after = risk_before.clone()

    if config.steps > 0 and bool(refined.any()):
        # Pack each sample's refined candidates to the front, so samples with few of them
        # cost few queries; chunks along the candidate axis bound memory.
        rank = refined.long().cumsum(dim=1) - 1  # (B, M)
        per_sample = int(refined.sum(dim=1).max())
        chunk = max(1, config.chunk_poses // max(1, B * K))
        b_idx, m_idx = refined.nonzero(as_tuple=True)
        packed = traj.new_zeros(B, per_sample, K, 3)
        packed[b_idx, rank[b_idx, m_idx]] = traj[b_idx, m_idx]
        valid = torch.zeros(B, per_sample, dtype=torch.bool, device=traj.device)
        valid[b_idx, rank[b_idx, m_idx]] = True
        result = torch.empty_like(packed)
        for start in range(0, per_sample, chunk):
            part = slice(start, start + chunk)
            result[:, part] = _optimise(field, packed[:, part], valid[:, part], times, config).detach()
        result[..., 2] = wrap_angle(result[..., 2])
        chosen = result[b_idx, rank[b_idx, m_idx]].to(out.dtype)  # (R, K, 3)
        out4[b_idx, m_idx] = chosen
        with torch.no_grad():
            after = trajectory_risk(field, out4.to(torch.float32)[..., :2]).mean(dim=-1)
        risk_after = torch.where(refined, after, risk_before)

    if single:
        risk_before, risk_after, refined = risk_before[:, 0], risk_after[:, 0], refined[:, 0]
    return RefineResult(out, risk_before, risk_after, refined, threshold)
