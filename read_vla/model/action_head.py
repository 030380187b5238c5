"""The action head: trajectory-query states -> ``M`` proposals and their scores, and its losses.

Sec. 3.3.2: the trajectory queries attend to the context and the risk states (causal
attention, risk tokens first) and are decoded into waypoints and a score per proposal. Each
query's state goes through a small MLP, optionally joined by the numeric ego state
(normalised velocity and acceleration, and the command one-hot). With ``predict_residual``
the head predicts the offset of each pose from the constant-velocity rollout ``v * t_k``:
a new head then starts at that kinematic baseline and only has to learn the deviations.

Outputs are normalised with dataset statistics (``read_vla.statistics``): the head's
raw outputs are in units of the per-pose spread, so the loss weighs ``x``, ``y`` and heading
and near and far poses alike.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from read_vla.conventions import COMMANDS
from read_vla.field.targets import constant_velocity_rollout
from read_vla.geometry import wrap_angle
from read_vla.statistics import check_statistics, default_statistics

from .precision import Float32LayerNorm, Float32Linear
from .standardizer import TokenStandardizer

EGO_FEATURES = 4 + len(COMMANDS)  # vx, vy, ax, ay (normalised) + command one-hot


class TrajectoryHead(nn.Module):
    """Per-query MLP predicting ``K`` poses and a score logit for each of ``M`` proposals.

    Args:
        input_dim: width ``d`` of the query hidden states.
        num_poses: ``K``.
        pose_times: ``K`` times in seconds of the poses (the field grid's ``slice_times``).
        hidden_size: MLP width.
        num_layers: hidden layers of the MLP (at least 1).
        uses_ego_state: join the normalised ego state and command to each query's state.
        predict_residual: predict offsets from the constant-velocity rollout (x, y); headings
            are predicted directly.
        standardize_states: standardise each query's state per feature by running statistics
            over training batches before the MLP (``TokenStandardizer``); needs ``num_queries``.
        num_queries: ``M``, the number of query states (only with ``standardize_states``).
        cell_features: ``(channels, cells)`` to also read the field decoder's coarse map
            ``(B, channels, h, w)`` with ``h * w = cells``: each cell's features are reduced to
            ``cell_channels`` and the flattened map is projected into every query's hidden
            layer, so the plan reads the scene where the field reads it (the paper's trajectory
            queries attend to ``H_r``; a BEV planner's query to the shared BEV state).
        cell_channels: features kept per cell.
    """

    def __init__(
        self,
        input_dim: int,
        num_poses: int,
        pose_times: list[float],
        hidden_size: int = 512,
        num_layers: int = 2,
        uses_ego_state: bool = True,
        predict_residual: bool = True,
        standardize_states: bool = False,
        num_queries: int | None = None,
        cell_features: tuple[int, int] | None = None,
        cell_channels: int = 8,
    ) -> None:
        super().__init__()
        if standardize_states and not num_queries:
            raise ValueError("standardize_states needs num_queries, the number of query states")
        if len(pose_times) != num_poses:
            raise ValueError(f"pose_times must hold num_poses={num_poses} times, got {len(pose_times)}")
        if num_layers < 1:
            raise ValueError(f"num_layers must be at least 1, got {num_layers}")
        self.num_poses = int(num_poses)
        self.uses_ego_state = bool(uses_ego_state)
        self.predict_residual = bool(predict_residual)
        # Float32 layers: float32 math even when an engine stores the weights in bf16.
        self.standardizer = TokenStandardizer(num_queries, input_dim) if standardize_states else None
        self.input_norm = Float32LayerNorm(input_dim)
        self.input_proj = Float32Linear(input_dim, hidden_size)
        self.ego_proj = Float32Linear(EGO_FEATURES, hidden_size) if uses_ego_state else None
        if cell_features is not None:
            channels, cells = (int(n) for n in cell_features)
            self.cell_norm = Float32LayerNorm(channels)
            self.cell_reduce = Float32Linear(channels, cell_channels)
            self.cell_proj = Float32Linear(cells * cell_channels, hidden_size)
        else:
            self.cell_norm = self.cell_reduce = self.cell_proj = None
        self.hidden = nn.ModuleList(Float32Linear(hidden_size, hidden_size) for _ in range(num_layers - 1))
        self.pose_out = Float32Linear(hidden_size, num_poses * 3)
        # No bias: a bias shared by all proposals cancels in the softmax and never learns.
        self.score_out = Float32Linear(hidden_size, 1, bias=False)
        self.register_buffer("pose_times", torch.tensor(pose_times, dtype=torch.float32), persistent=False)
        # Statistics are plain (non-persistent) buffers: they are saved as statistics.json.
        for key, value in default_statistics(num_poses).items():
            self.register_buffer(key, value, persistent=False)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Default init; the pose layer starts near zero so proposals start at the baseline."""
        for module in (
            self.input_norm,
            self.input_proj,
            self.ego_proj,
            self.cell_norm,
            self.cell_reduce,
            self.cell_proj,
            *self.hidden,
            self.pose_out,
            self.score_out,
        ):
            if module is not None:
                module.reset_parameters()
        if self.standardizer is not None:
            self.standardizer.reset_parameters()
        # Small but non-zero: proposals start within a few hundredths of a spread of the
        # baseline and still differ, so winner-takes-all has distinct candidates to choose.
        self.pose_out.weight.mul_(0.1)
        self.pose_out.bias.zero_()
        self.score_out.weight.zero_()

    # ------------------------------------------------------------------ statistics
    def set_statistics(self, statistics: dict, source: str = "statistics") -> None:
        """Load dataset statistics (see ``read_vla.statistics``) into the buffers."""
        for key, value in check_statistics(statistics, self.num_poses, source).items():
            getattr(self, key).copy_(value)

    def statistics(self) -> dict[str, torch.Tensor]:
        """The current statistics as CPU float32 tensors."""
        keys = default_statistics(self.num_poses).keys()
        return {key: getattr(self, key).detach().float().cpu().clone() for key in keys}

    def error_scale(self) -> torch.Tensor:
        """``(K, 3)`` spread each coordinate's error is divided by in the trajectory loss."""
        scale = self.trajectory_std.clone()
        if self.predict_residual:
            scale[:, :2] = self.residual_std
        return scale

    def baseline(self, velocity: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """``(B, K, 3)`` what a zero raw output decodes to (mean pose, or rollout + mean offset)."""
        base = self.trajectory_mean.expand(batch_size, -1, -1).clone()
        if self.predict_residual:
            base[..., :2] = constant_velocity_rollout(velocity.float(), self.pose_times) + self.residual_mean
        return base

    # ------------------------------------------------------------------ forward
    def ego_features(
        self, velocity: torch.Tensor, acceleration: torch.Tensor, command_index: torch.Tensor
    ) -> torch.Tensor:
        """``(B, 8)``: normalised ``(vx, vy, ax, ay)`` and the command one-hot."""
        v = (velocity.float() - self.velocity_mean) / self.velocity_std
        a = (acceleration.float() - self.acceleration_mean) / self.acceleration_std
        if (
            command_index.dtype.is_floating_point
            or (command_index < 0).any()
            or (command_index >= len(COMMANDS)).any()
        ):
            raise ValueError(
                f"command_index must hold integers in [0, {len(COMMANDS)}) (order {', '.join(COMMANDS)}), "
                f"got {command_index.tolist()}"
            )
        one_hot = F.one_hot(command_index.long(), len(COMMANDS)).float()
        return torch.cat([v, a, one_hot], dim=-1)

    def forward(
        self,
        query_states: torch.Tensor,
        velocity: torch.Tensor | None = None,
        acceleration: torch.Tensor | None = None,
        command_index: torch.Tensor | None = None,
        cell_map: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode proposals and scores.

        Args:
            query_states: ``(B, M, d)`` hidden states of the trajectory queries.
            velocity: ``(B, 2)`` m/s; required with ``predict_residual`` or ``uses_ego_state``.
            acceleration: ``(B, 2)`` m/s^2; required with ``uses_ego_state``.
            command_index: ``(B,)`` long, NAVSIM order; required with ``uses_ego_state``.
            cell_map: ``(B, channels, h, w)`` the field decoder's coarse map; required with
                ``cell_features``.

        Returns:
            ``proposals (B, M, K, 3)`` of ``(x, y, heading)`` in the ego frame, headings in
            ``(-pi, pi]``, and ``scores (B, M)`` logits.
        """
        B, M, _ = query_states.shape
        K = self.num_poses
        if self.predict_residual and velocity is None:
            raise ValueError("this head predicts offsets from v * t: pass velocity (B, 2)")
        with torch.autocast(device_type=query_states.device.type, enabled=False):
            states = query_states.float()
            if self.standardizer is not None:
                states = self.standardizer(states)
            h = self.input_proj(self.input_norm(states))  # (B, M, W)
            if self.uses_ego_state:
                if velocity is None or acceleration is None or command_index is None:
                    raise ValueError(
                        "this head uses the ego state: pass velocity, acceleration and command_index"
                    )
                ego = self.ego_proj(self.ego_features(velocity, acceleration, command_index))  # (B, W)
                h = h + ego[:, None, :]
            if self.cell_proj is not None:
                if cell_map is None:
                    raise ValueError("this head reads the field decoder's cells: pass cell_map (B, C, h, w)")
                cells = self.cell_reduce(self.cell_norm(cell_map.float().flatten(2).transpose(1, 2)))
                h = h + self.cell_proj(cells.flatten(1))[:, None, :]  # (B, Nr * c) -> every query
            h = F.gelu(h)
            for layer in self.hidden:
                h = F.gelu(layer(h))
            raw = self.pose_out(h).view(B, M, K, 3)  # in units of the per-pose spread
            scores = self.score_out(h).squeeze(-1)  # (B, M)
            base = self.baseline(velocity, B)  # (B, K, 3)
            poses = base[:, None] + raw * self.error_scale()
            proposals = torch.cat([poses[..., :2], wrap_angle(poses[..., 2:])], dim=-1)
        return proposals, scores


# ---------------------------------------------------------------------------- losses
def match_proposals(proposals: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
    """Index of the proposal closest to the expert: smallest mean L2 over the poses' (x, y).

    Args:
        proposals: ``(B, M, K, 3)``.
        trajectory: ``(B, K, 3)`` expert poses.

    Returns:
        ``(B,)`` long.
    """
    distance = torch.linalg.vector_norm(proposals[..., :2] - trajectory[:, None, :, :2], dim=-1)  # (B, M, K)
    return distance.mean(dim=-1).argmin(dim=-1)


def planning_losses(
    proposals: torch.Tensor, scores: torch.Tensor, trajectory: torch.Tensor, error_scale: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Winner-takes-all trajectory loss and the score cross-entropy toward the winner.

    ``L_traj = mean_{k,c} |p*_kc - g_kc| / s_kc`` on the closest proposal ``p*`` (heading
    errors wrapped to ``(-pi, pi]``), ``L_score = CE(scores, index of p*)``.

    Args:
        proposals: ``(B, M, K, 3)``.
        scores: ``(B, M)`` logits.
        trajectory: ``(B, K, 3)`` expert poses.
        error_scale: ``(K, 3)`` spreads (``TrajectoryHead.error_scale``).

    Returns:
        ``(trajectory_loss, score_loss, winner (B,))``.
    """
    B, M, K, _ = proposals.shape
    if trajectory.shape != (B, K, 3):
        raise ValueError(f"trajectory must have shape ({B}, {K}, 3), got {tuple(trajectory.shape)}")
    proposals = proposals.float()
    trajectory = trajectory.to(proposals)
    winner = match_proposals(proposals.detach(), trajectory)  # (B,)
    best = proposals[torch.arange(B, device=proposals.device), winner]  # (B, K, 3)
    error = torch.cat(
        [best[..., :2] - trajectory[..., :2], wrap_angle(best[..., 2:] - trajectory[..., 2:])], -1
    )
    trajectory_loss = (error.abs() / error_scale.to(error)).mean()
    score_loss = F.cross_entropy(scores.float(), winner)
    return trajectory_loss, score_loss, winner
