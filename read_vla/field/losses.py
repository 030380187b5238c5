"""The five partial constraints of Sec. 3.2, the dense rule-based control, and their weighted sum.

``ndr`` and ``agent`` are per-scene means (each scene's masked cells, then the scenes that
have any), so a scene's weight does not depend on its mask's size or on the rest of the
batch, and gradient accumulation or data-parallel training matches one large batch up to the
mean over scenes. Both leave the grid's outer ring out (``interior_mask``). Every loss returns a scalar and is safe on empty masks: it returns an exact 0 that stays
connected to the graph (so distributed training sees a gradient for every parameter),
never NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from .gaussian import GaussianRiskField
from .targets import constant_velocity_rollout, kinematic_residuals


def _zero_like(values: torch.Tensor) -> torch.Tensor:
    return values.sum() * 0.0


def _check_mask(name: str, mask: torch.Tensor, values: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    if tuple(mask.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(mask.shape)}")
    return mask.to(device=values.device, dtype=torch.bool)


def interior_mask(height: int, width: int, border_cells: int, device=None) -> torch.Tensor:
    """``(H, W)`` bool: True on cells at least ``border_cells`` cells away from the grid's edge.

    No Gaussian sources lie outside the grid, so a field of weights capped at 1 cannot reach
    ``r0 = 1`` on its outermost ring (about 0.78 on an edge cell, 0.62 on a corner with the
    representation's 0.7 m scales): ``non_drivable_loss`` and ``agent_loss`` leave that ring out
    rather than push the decoder towards weights it cannot hold.
    """
    if not isinstance(border_cells, int) or border_cells < 0:
        raise ValueError(f"border_cells must be an integer >= 0, got {border_cells!r}")
    mask = torch.zeros(height, width, dtype=torch.bool, device=device)
    b = border_cells
    if 2 * b < height and 2 * b < width:
        mask[b : height - b, b : width - b] = True
    return mask


def _per_scene_mean(squared: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the scenes that have masked cells of each scene's mean over its masked cells.

    ``squared`` and ``mask`` are ``(B, ...)``; a scene weighs the same whatever its mask's size
    and whatever else is in the batch (the paper's sets S are a scene's cells).
    """
    B = squared.shape[0]
    mask = mask.reshape(B, -1)
    counts = mask.sum(dim=1)  # (B,)
    has = counts > 0
    if not bool(has.any()):
        return _zero_like(squared)
    sums = (squared.reshape(B, -1) * mask).sum(dim=1)  # (B,)
    return (sums[has] / counts[has]).mean()


def non_drivable_loss(
    values: torch.Tensor, non_drivable: torch.Tensor | None, r0: float = 1.0, border_cells: int = 1
) -> torch.Tensor:
    """Eq. (3): the time-averaged field should reach ``r0`` on non-drivable cells.

    Args:
        values: ``(B, T, H, W)`` grid samples ``C``.
        non_drivable: ``(B, H, W)`` bool mask (``None`` or all False: the loss is 0).
        r0: target risk.
        border_cells: cells this close to the grid's edge are left out (``interior_mask``).

    Returns:
        Scalar: per scene, the mean over its masked interior cells of ``(mean_t C - r0)^2``;
        then the mean over the scenes that have such cells.
    """
    if non_drivable is None:
        return _zero_like(values)
    B, T, H, W = values.shape
    mask = _check_mask("non_drivable", non_drivable, values, (B, H, W))
    mask = mask & interior_mask(H, W, border_cells, values.device)
    mean_t = values.float().mean(dim=1)  # (B, H, W)
    return _per_scene_mean((mean_t - r0) ** 2, mask)


def agent_loss(
    values: torch.Tensor, agent_occupancy: torch.Tensor | None, r0: float = 1.0, border_cells: int = 1
) -> torch.Tensor:
    """Eq. (4): the field should reach ``r0`` on cells covered by future agent boxes.

    Args:
        values: ``(B, T, H, W)`` grid samples.
        agent_occupancy: ``(B, T, H, W)`` bool, cells covered at slice ``k``.
        r0: target risk.
        border_cells: cells this close to the grid's edge are left out (``interior_mask``).

    Returns:
        Scalar: per scene, the mean over its masked interior (cell, slice) pairs of
        ``(C - r0)^2``; then the mean over the scenes that have such pairs.
    """
    if agent_occupancy is None:
        return _zero_like(values)
    mask = _check_mask("agent_occupancy", agent_occupancy, values, tuple(values.shape))
    H, W = values.shape[-2:]
    mask = mask & interior_mask(H, W, border_cells, values.device)
    return _per_scene_mean((values.float() - r0) ** 2, mask)


def dense_target_loss(
    values: torch.Tensor, target: torch.Tensor | None, border_cells: int = 1
) -> torch.Tensor:
    """A dense target for every cell and slice: the rule-based control of Table 5.

    Instead of the five partial constraints, the decoder regresses the grid values of a
    prescribed field (``read_vla.field.rule_based.rule_based_values``).

    Args:
        values: ``(B, T, H, W)`` grid samples.
        target: ``(B, T, H, W)`` target values in ``[0, 1]`` (``None``: the loss is 0).
        border_cells: cells this close to the grid's edge are left out (``interior_mask``).

    Returns:
        Scalar: mean over the batch and the interior (cell, slice) pairs of ``(C - target)^2``.
    """
    if target is None:
        return _zero_like(values)
    if tuple(target.shape) != tuple(values.shape):
        raise ValueError(f"dense_target must have shape {tuple(values.shape)}, got {tuple(target.shape)}")
    H, W = values.shape[-2:]
    inside = interior_mask(H, W, border_cells, values.device)
    squared = (values.float() - target.to(device=values.device, dtype=torch.float32)) ** 2
    return squared[..., inside].mean()


def sparsity_loss(values: torch.Tensor) -> torch.Tensor:
    """Eq. (5): the mean of ``C`` over every cell and slice (and the batch)."""
    return values.float().mean()


def expert_path_loss(field: GaussianRiskField, trajectory: torch.Tensor) -> torch.Tensor:
    """Eq. (6): the field should vanish on the expert's waypoints.

    Args:
        field: the predicted field, ``T`` slices.
        trajectory: ``(B, K, 3)`` expert poses, ``K == T``; pose ``k`` is queried at slice ``k``.

    Returns:
        Scalar: mean over the batch and poses of ``R(x_k, y_k, t_k)^2``.
    """
    _check_trajectory(field, trajectory)
    return _expert_path_term(field.query_trajectory(trajectory.to(field.dtype)))


def _expert_path_term(risk: torch.Tensor) -> torch.Tensor:
    """Eq. (6) from the field at the expert's poses, ``risk (B, K)``."""
    return (risk**2).mean()


def turn_weights(trajectory: torch.Tensor, turn_scale: float = 0.5) -> torch.Tensor:
    """Per-sample down-weighting of the residual constraint for intentional turns.

    ``w_b = exp(-(|psi_K| / turn_scale)^2)`` with ``psi_K`` the heading of the last expert pose
    (relative to the current heading, so it is the total heading change).

    Args:
        trajectory: ``(B, K, 3)``.
        turn_scale: radians; a turn of this size keeps weight ``1/e``.

    Returns:
        ``(B,)`` in (0, 1].
    """
    if turn_scale <= 0:
        raise ValueError(f"turn_scale must be positive, got {turn_scale}")
    dpsi = trajectory[:, -1, 2].abs()
    return torch.exp(-((dpsi / turn_scale) ** 2))


def kinematic_residual_loss(
    field: GaussianRiskField,
    trajectory: torch.Tensor,
    velocity: torch.Tensor,
    residual_scale: torch.Tensor,
    turn_scale: float = 0.5,
) -> torch.Tensor:
    """Eq. (7): on the constant-velocity rollout, the field should match the normalised residual.

    ``p_kin(t_k) = v t_k``, ``r_k = ||p_kin(t_k) - p_gt(t_k)||``, target
    ``clamp(r_k / s_k, 0, 1)``, matched at ``R(p_kin(t_k), t_k)``; each sample is weighted by
    ``turn_weights``.

    Args:
        field: the predicted field.
        trajectory: ``(B, K, 3)`` expert poses, ``K == T``; pose ``k`` must be at slice ``k``'s
            time ``grid.slice_times()[k]`` (0.5 (k + 1) s by the project's convention).
        velocity: ``(B, 2)`` ego velocity in m/s.
        residual_scale: ``(K,)`` or ``(B, K)`` training-set scales ``s_k`` in metres (> 0).
        turn_scale: see ``turn_weights``.

    Returns:
        Scalar: mean over the batch of ``w_b * mean_k (R(p_kin, t_k) - target_k)^2``.
    """
    p_kin, target, weight = _residual_inputs(field, trajectory, velocity, residual_scale, turn_scale)
    index = torch.arange(p_kin.shape[1], device=p_kin.device).expand(p_kin.shape[:2])
    return _residual_term(field.query(p_kin, index), target, weight)


def _residual_inputs(field, trajectory, velocity, residual_scale, turn_scale: float):
    """Eq. (7)'s query points ``p_kin (B, K, 2)``, targets ``(B, K)`` and sample weights ``(B,)``."""
    _check_trajectory(field, trajectory)
    B, K = trajectory.shape[:2]
    if velocity.shape != (B, 2):
        raise ValueError(f"velocity must have shape ({B}, 2), got {tuple(velocity.shape)}")
    scale = residual_scale.to(device=trajectory.device, dtype=field.dtype)
    if scale.shape == (K,):
        scale = scale.expand(B, K)
    if scale.shape != (B, K):
        raise ValueError(
            f"residual_scale must have shape ({K},) or ({B}, {K}), got {tuple(residual_scale.shape)}"
        )
    if (scale <= 0).any():
        raise ValueError("residual_scale must be positive; compute it with read_vla.field.residual_scales")
    traj = trajectory.to(field.dtype)
    times = field.grid.slice_times(device=traj.device, dtype=field.dtype)
    velocity = velocity.to(field.dtype)
    p_kin = constant_velocity_rollout(velocity, times)  # (B, K, 2)
    residual = kinematic_residuals(traj, velocity, times)  # (B, K), the r_t of residual_scales
    target = (residual / scale).clamp(0.0, 1.0)
    return p_kin, target, turn_weights(traj, turn_scale)


def _residual_term(risk: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Eq. (7) from the field on the rollout ``risk (B, K)``, its ``target (B, K)`` and ``weight (B,)``."""
    return (weight * ((risk - target) ** 2).mean(dim=1)).mean()


def _point_terms(field: GaussianRiskField, targets: FieldTargets, turn_scale: float):
    """``(gt, res)`` of Eq. (6) and (7) from one query of the expert's poses and the rollout.

    One query instead of two: the window gathers and the backward's dense gradients of the
    parameters are made once for both point sets.
    """
    _check_trajectory(field, targets.trajectory)
    poses = targets.trajectory[..., :2].to(field.dtype)  # (B, K, 2)
    p_kin, target, weight = _residual_inputs(
        field, targets.trajectory, targets.velocity, targets.residual_scale, turn_scale
    )
    B, K = poses.shape[:2]
    index = torch.arange(K, device=poses.device).expand(B, K)
    risk = field.query(torch.cat((poses, p_kin), dim=1), torch.cat((index, index), dim=1))  # (B, 2K)
    return _expert_path_term(risk[:, :K]), _residual_term(risk[:, K:], target, weight)


def _check_trajectory(field: GaussianRiskField, trajectory: torch.Tensor) -> None:
    B, T = field.batch_size, field.grid.num_slices
    if (
        trajectory.dim() != 3
        or trajectory.shape[0] != B
        or trajectory.shape[1] != T
        or trajectory.shape[2] < 2
    ):
        raise ValueError(
            f"trajectory must have shape (B={B}, K={T}, 3) matching the field's batch and slices, "
            f"got {tuple(trajectory.shape)}"
        )


# ---------------------------------------------------------------------------- the sum
@dataclass(frozen=True)
class FieldLossWeights:
    """Weights of the five constraints (Eq. 8); a weight of 0 removes its term (ablation rows)."""

    ndr: float = 1.0  # lambda_n, static (non-drivable) constraint
    agent: float = 1.0  # lambda_a, dynamic (future agent boxes) constraint
    reg: float = 0.5  # lambda_r, global sparsity prior (the paper's best)
    gt: float = 1.0  # lambda_g, demonstrated-path constraint
    res: float = 1.0  # lambda_k, kinematic-residual constraint
    r0: float = 1.0  # target risk on non-drivable and agent cells
    turn_scale: float = 0.5  # radians, heading change that scales the residual weight by 1/e
    dense: float = 0.0  # lambda_d, dense rule-based target (Table 5's control; 0 for READ)
    border_cells: int = 1  # outer rings of the grid left out of ndr, agent and dense (interior_mask)

    def __post_init__(self) -> None:
        if (
            isinstance(self.border_cells, bool)
            or not isinstance(self.border_cells, int)
            or self.border_cells < 0
        ):
            raise ValueError(
                f"FieldLossWeights.border_cells must be an integer >= 0, got {self.border_cells!r}"
            )
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"FieldLossWeights.{f.name} must be a finite number, got {value!r}")
            if value < 0:
                raise ValueError(f"FieldLossWeights.{f.name} must be >= 0, got {value}")
        if self.turn_scale <= 0:
            raise ValueError(f"FieldLossWeights.turn_scale must be positive, got {self.turn_scale}")


@dataclass
class FieldTargets:
    """What the constraints are measured against, for a batch of ``B`` scenes."""

    trajectory: torch.Tensor  # (B, K, 3) expert poses
    velocity: torch.Tensor  # (B, 2) ego velocity, m/s
    residual_scale: torch.Tensor  # (K,) or (B, K) training-set 90th-percentile residuals, m
    non_drivable: torch.Tensor | None = None  # (B, H, W) bool
    agent_occupancy: torch.Tensor | None = None  # (B, T, H, W) bool
    dense_target: torch.Tensor | None = None  # (B, T, H, W) rule-based grid values (``dense`` term)


PART_NAMES = ("ndr", "agent", "reg", "gt", "res", "dense")


def field_loss(
    field: GaussianRiskField, targets: FieldTargets, weights: FieldLossWeights | None = None
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``L_field = sum_name lambda_name * L_name`` (Eq. 8).

    Terms whose weight is 0 are left out of the total; they are still reported in ``parts``
    (computed without gradient) when the grid samples are needed anyway or they are cheap,
    and as 0 otherwise.

    Returns:
        ``(total, parts)``: scalar total and a dict with every term by name
        (``ndr``, ``agent``, ``reg``, ``gt``, ``res``, ``dense``).
    """
    weights = weights or FieldLossWeights()
    grid_terms_on = any(getattr(weights, n) > 0 for n in ("ndr", "agent", "reg", "dense"))
    parts: dict[str, torch.Tensor] = {}
    if grid_terms_on:
        values = field.sample_grid()
        b = weights.border_cells
        parts["ndr"] = non_drivable_loss(values, targets.non_drivable, weights.r0, b)
        parts["agent"] = agent_loss(values, targets.agent_occupancy, weights.r0, b)
        parts["reg"] = sparsity_loss(values)
        parts["dense"] = dense_target_loss(values, targets.dense_target, b)
    else:
        zero = field.weight.sum() * 0.0
        parts.update(ndr=zero, agent=zero, reg=zero, dense=zero)

    # A term of weight 0 is reported, detached below; without gradient when neither counts.
    with torch.set_grad_enabled(torch.is_grad_enabled() and (weights.gt > 0 or weights.res > 0)):
        parts["gt"], parts["res"] = _point_terms(field, targets, weights.turn_scale)
    total = field.weight.sum() * 0.0
    for name in PART_NAMES:
        w = getattr(weights, name)
        if w > 0:
            total = total + w * parts[name]
    parts = {
        name: (parts[name] if getattr(weights, name) > 0 else parts[name].detach()) for name in PART_NAMES
    }
    return total, parts
