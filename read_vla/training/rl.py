"""The reinforcement stage's objective: a stochastic policy over the action head, group-relative
advantages and a clipped policy-gradient loss (group-relative policy optimisation, GRPO).

The planner's proposals ``(B, M, K, 3)`` and score logits ``(B, M)`` define the policy:

    m ~ Categorical(softmax(scores))                      which proposal (``M > 1`` only)
    tau | m ~ N(proposals[m], diag(sigma^2))              the poses around it

with one standard deviation per pose coordinate, ``sigma = (sigma_xy, sigma_xy,
sigma_heading)`` for every pose (``GaussianTrajectoryPolicy``). With ``increments`` the noise
of pose ``k`` is instead the sum of ``k`` independent steps of that deviation (a random walk
along the plan, covariance ``sigma^2 L L^T`` with ``L`` the lower-triangular ones): samples
drift smoothly away from the proposal, as a driver's plan does, instead of jittering pose by
pose; the density is that of the steps, ``N(tau_k - tau_(k-1) - (mu_k - mu_(k-1)); 0, sigma)``. A trajectory's
log-probability is ``log softmax(scores)[m] + sum_k,c log N(tau_kc; mu_mkc, sigma_c)``; the
deterministic plan (the mean of the best-scored proposal) is what ``Planner.plan`` returns
and stays the policy's mode.

For each scene, ``G`` trajectories are sampled and scored (the PDM score, by the recipe:
``training`` never imports ``eval``); ``group_advantages`` turns each scene's rewards into
``(r - mean) / (std + eps)`` over its group, and ``policy_loss`` is the clipped surrogate

    L = -mean( min(rho A, clip(rho, 1 - eps, 1 + eps) A) ) + kl_weight * KL(pi || pi_ref)

with ``rho = exp(log pi(tau) - log pi_old(tau))``. The anchor to the stage-2 policy is the KL
divergence between the two Gaussians of the same proposal (closed form, equal scales:
``sum (mu - mu_ref)^2 / (2 sigma^2)``) plus the two categoricals' KL, or the expert's L1
term (``bc_loss``) where no frozen reference is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from read_vla.geometry import wrap_angle

LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class GaussianTrajectoryPolicy:
    """A diagonal Gaussian around each proposal's poses, and the score head's categorical.

    Args:
        sigma_xy: standard deviation of every pose's x and y, metres.
        sigma_heading: standard deviation of every pose's heading, radians.
        sample_proposal: draw the proposal from the score head's softmax; otherwise every
            sample is drawn around the best-scored proposal and its log-probability has no
            categorical term (one proposal: the same either way).
        increments: the noise is a random walk of independent steps along the poses (above).
    """

    sigma_xy: float = 0.5
    sigma_heading: float = 0.05
    sample_proposal: bool = True
    increments: bool = False

    def __post_init__(self) -> None:
        for name in ("sigma_xy", "sigma_heading"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < math.inf:
                raise ValueError(
                    f"GaussianTrajectoryPolicy.{name} must be a positive finite number, got {value!r}"
                )

    def sigma(self, like: torch.Tensor) -> torch.Tensor:
        """``(3,)`` standard deviations of ``(x, y, heading)`` on ``like``'s device and dtype."""
        return torch.tensor(
            [self.sigma_xy, self.sigma_xy, self.sigma_heading], dtype=like.dtype, device=like.device
        )

    def sample(
        self,
        proposals: torch.Tensor,
        scores: torch.Tensor,
        group_size: int,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``group_size`` trajectories per scene: ``(B, G, K, 3)`` poses and ``(B, G)`` proposal indices.

        Sampling does not build a graph; score the samples with ``log_prob``.
        """
        if group_size < 2:
            raise ValueError(
                f"group_size must be at least 2 (advantages are relative to the group), got {group_size}"
            )
        proposals, scores = proposals.detach(), scores.detach()
        B, M, K, _ = proposals.shape
        if self.sample_proposal and M > 1:
            probabilities = torch.softmax(scores.float(), dim=-1)
            index = torch.multinomial(probabilities, group_size, replacement=True, generator=generator)
        else:
            index = scores.argmax(dim=-1, keepdim=True).expand(B, group_size)
        means = torch.gather(proposals, 1, index[..., None, None].expand(B, group_size, K, 3))
        noise = torch.randn(means.shape, dtype=means.dtype, device=means.device, generator=generator)
        noise = noise * self.sigma(means)
        if self.increments:
            noise = noise.cumsum(dim=-2)  # pose k: the sum of the first k steps
        return means + noise, index

    def _steps(self, offsets: torch.Tensor) -> torch.Tensor:
        """Offsets from the mean ``(..., K, 3)`` as the independent draws behind them."""
        if not self.increments:
            return offsets
        return torch.diff(offsets, dim=-2, prepend=torch.zeros_like(offsets[..., :1, :]))

    def log_prob(
        self, proposals: torch.Tensor, scores: torch.Tensor, trajectories: torch.Tensor, index: torch.Tensor
    ) -> torch.Tensor:
        """``(B, G)`` log-probability of each sampled trajectory under the policy of ``proposals, scores``.

        Args:
            proposals: ``(B, M, K, 3)`` means (differentiable).
            scores: ``(B, M)`` logits (differentiable).
            trajectories: ``(B, G, K, 3)`` samples.
            index: ``(B, G)`` the proposal each sample was drawn around.
        """
        B, M, K, _ = proposals.shape
        G = trajectories.shape[1]
        means = torch.gather(proposals, 1, index[..., None, None].expand(B, G, K, 3))
        sigma = self.sigma(means)
        z = self._steps(trajectories.to(means.dtype) - means) / sigma
        gaussian = (-0.5 * z.square() - torch.log(sigma) - 0.5 * LOG_2PI).sum(dim=(-1, -2))
        if self.sample_proposal and M > 1:
            gaussian = gaussian + torch.gather(torch.log_softmax(scores.float(), dim=-1), 1, index).to(
                gaussian.dtype
            )
        return gaussian

    def kl(
        self,
        proposals: torch.Tensor,
        scores: torch.Tensor,
        reference_proposals: torch.Tensor,
        reference_scores: torch.Tensor,
    ) -> torch.Tensor:
        """``(B,)`` KL(pi || pi_ref) between this policy and a reference's, in closed form.

        The mixture's KL is bounded by the categoricals' KL plus the expected Gaussian KL of
        the chosen proposal (the chain rule on ``(m, tau)``), which is what is returned: exact
        for one proposal, an upper bound otherwise.
        """
        sigma = self.sigma(proposals)
        shift = self._steps(proposals - reference_proposals.to(proposals.dtype))
        gaussian = (shift / sigma).square().sum(dim=(-1, -2)) / 2
        if not (self.sample_proposal and proposals.shape[1] > 1):
            index = scores.argmax(dim=-1, keepdim=True)
            return torch.gather(gaussian, 1, index)[:, 0]
        log_p = torch.log_softmax(scores.float(), dim=-1)
        log_q = torch.log_softmax(reference_scores.float(), dim=-1)
        p = log_p.exp()
        return (p * (log_p - log_q)).sum(-1).to(gaussian.dtype) + (p.to(gaussian.dtype) * gaussian).sum(-1)


def group_advantages(rewards: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``(B, G)`` advantages: each reward minus its group's mean, over the group's standard deviation.

    The standard deviation is the population one (``unbiased=False``). A group whose rewards
    are all equal (to within ``1e-9`` of their scale: rounding) gets advantage 0 for every
    sample, not rounding noise blown up by a zero deviation. NaN rewards are refused.
    """
    rewards = torch.as_tensor(rewards)
    if rewards.ndim != 2 or rewards.shape[1] < 2:
        raise ValueError(f"rewards must have shape (B, G) with G >= 2, got {tuple(rewards.shape)}")
    if not torch.isfinite(rewards).all():
        raise ValueError("rewards contain NaN or Inf; drop the scenes the scorer could not judge")
    mean = rewards.mean(dim=1, keepdim=True)
    spread = rewards.std(dim=1, unbiased=False, keepdim=True)
    constant = spread <= 1e-9 * (1.0 + mean.abs())
    advantages = (rewards - mean) / (spread + eps)
    return torch.where(constant, torch.zeros_like(advantages), advantages)


def policy_loss(
    log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    clip: float = 0.2,
    kl: torch.Tensor | None = None,
    kl_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The clipped surrogate loss of ``(B, G)`` samples, and what to log.

    Args:
        log_prob: ``(B, G)`` under the policy being trained (differentiable).
        old_log_prob: ``(B, G)`` under the policy that drew the samples (no gradient).
        advantages: ``(B, G)`` from ``group_advantages``.
        clip: the ratio's clip range ``[1 - clip, 1 + clip]``.
        kl: optional ``(B,)`` KL to the reference policy, weighted by ``kl_weight``.

    Returns:
        ``(loss, stats)`` with ``stats``: ``surrogate``, ``kl``, ``clipped_fraction``, ``ratio_mean``.
    """
    if not 0.0 < clip < 1.0:
        raise ValueError(f"clip must lie in (0, 1), got {clip}")
    ratio = torch.exp(log_prob - old_log_prob.detach())
    advantages = advantages.detach().to(ratio.dtype)
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages
    surrogate = -torch.minimum(unclipped, clipped).mean()
    loss = surrogate
    kl_value = torch.zeros((), dtype=ratio.dtype, device=ratio.device)
    if kl is not None:
        kl_value = kl.mean()
        loss = loss + kl_weight * kl_value
    with torch.no_grad():
        outside = ((ratio < 1.0 - clip) | (ratio > 1.0 + clip)).float().mean()
    stats = {
        "surrogate": float(surrogate.detach()),
        "kl": float(kl_value.detach()),
        "clipped_fraction": float(outside),
        "ratio_mean": float(ratio.detach().mean()),
    }
    return loss, stats


def bc_loss(trajectory: torch.Tensor, expert: torch.Tensor) -> torch.Tensor:
    """The expert's L1 anchor: mean absolute error of the planned ``(B, K, 3)`` poses (headings wrapped)."""
    error = trajectory - expert.to(trajectory.dtype)
    return torch.cat([error[..., :2], wrap_angle(error[..., 2:])], dim=-1).abs().mean()
