"""The reinforcement stage's objective: exact log-probabilities, advantages, the clipped loss and its anchors."""

from __future__ import annotations

import math

import pytest
import torch

from read_vla.training.rl import GaussianTrajectoryPolicy, bc_loss, group_advantages, policy_loss


def heads(B=2, M=3, K=8, seed=0, dtype=torch.float64):
    generator = torch.Generator().manual_seed(seed)
    proposals = torch.randn(B, M, K, 3, generator=generator, dtype=dtype)
    scores = torch.randn(B, M, generator=generator, dtype=dtype)
    return proposals, scores


def test_log_prob_is_the_categorical_plus_the_diagonal_gaussian():
    policy = GaussianTrajectoryPolicy(sigma_xy=0.7, sigma_heading=0.1)
    proposals, scores = heads()
    trajectories, index = policy.sample(proposals, scores, 5, torch.Generator().manual_seed(1))
    assert trajectories.shape == (2, 5, 8, 3) and index.shape == (2, 5)
    expected = torch.distributions.Categorical(logits=scores).log_prob(index.T).T
    sigma = torch.tensor([0.7, 0.7, 0.1], dtype=torch.float64)
    for b in range(2):
        for g in range(5):
            mean = proposals[b, index[b, g]]
            expected[b, g] += torch.distributions.Normal(mean, sigma).log_prob(trajectories[b, g]).sum()
    torch.testing.assert_close(policy.log_prob(proposals, scores, trajectories, index), expected)
    # around the best proposal only: no categorical term, every index the argmax
    best = GaussianTrajectoryPolicy(sigma_xy=0.7, sigma_heading=0.1, sample_proposal=False)
    trajectories, index = best.sample(proposals, scores, 4)
    assert (index == scores.argmax(-1, keepdim=True)).all()
    gaussian = torch.distributions.Normal(proposals[torch.arange(2)[:, None], index], sigma)
    torch.testing.assert_close(
        best.log_prob(proposals, scores, trajectories, index), gaussian.log_prob(trajectories).sum((-1, -2))
    )


def test_samples_spread_as_configured_around_the_chosen_proposal():
    policy = GaussianTrajectoryPolicy(sigma_xy=0.5, sigma_heading=0.05)
    proposals, scores = heads(B=1, M=2)
    trajectories, index = policy.sample(proposals, scores, 20000, torch.Generator().manual_seed(0))
    share = (index == 1).double().mean()
    assert share == pytest.approx(torch.softmax(scores, -1)[0, 1].item(), abs=0.02)
    around = trajectories[index == 0] - proposals[0, 0]
    torch.testing.assert_close(
        around.std(0).mean(0), torch.tensor([0.5, 0.5, 0.05], dtype=torch.float64), rtol=0.03, atol=0
    )
    torch.testing.assert_close(around.mean(0), torch.zeros(8, 3, dtype=torch.float64), atol=0.03, rtol=0)


def test_group_advantages_are_standardised_within_each_group():
    rewards = torch.tensor([[1.0, 2.0, 3.0], [0.7, 0.7, 0.7]], dtype=torch.float64)
    advantages = group_advantages(rewards, eps=0.0 + 1e-12)
    std = math.sqrt(2 / 3)  # population deviation of (1, 2, 3)
    torch.testing.assert_close(advantages[0], torch.tensor([-1 / std, 0.0, 1 / std], dtype=torch.float64))
    assert torch.equal(advantages[1], torch.zeros(3, dtype=torch.float64))  # nothing to prefer
    with pytest.raises(ValueError, match=r"rewards must have shape \(B, G\) with G >= 2, got \(2, 1\)"):
        group_advantages(torch.ones(2, 1))
    with pytest.raises(ValueError, match="rewards contain NaN or Inf"):
        group_advantages(torch.tensor([[0.5, float("nan")]]))
    with pytest.raises(ValueError, match="group_size must be at least 2"):
        GaussianTrajectoryPolicy().sample(*heads(), group_size=1)


def test_a_constant_reward_gives_a_zero_policy_gradient():
    policy = GaussianTrajectoryPolicy()
    proposals, scores = heads()
    proposals.requires_grad_(True)
    scores.requires_grad_(True)
    trajectories, index = policy.sample(proposals, scores, 6)
    log_prob = policy.log_prob(proposals, scores, trajectories, index)
    loss, _ = policy_loss(log_prob, log_prob.detach(), group_advantages(torch.full((2, 6), 0.9)))
    loss.backward()
    assert torch.count_nonzero(proposals.grad) == 0 and torch.count_nonzero(scores.grad) == 0


def test_the_surrogate_gradient_is_the_advantage_weighted_score_and_stops_beyond_the_clip():
    policy = GaussianTrajectoryPolicy(sigma_xy=0.5, sigma_heading=0.05)
    proposals, scores = heads(B=1, M=1)
    proposals.requires_grad_(True)
    trajectories, index = policy.sample(proposals, scores, 4, torch.Generator().manual_seed(3))
    advantages = torch.tensor([[1.0, -1.0, 0.5, -0.5]], dtype=torch.float64)
    log_prob = policy.log_prob(proposals, scores, trajectories, index)
    loss, stats = policy_loss(log_prob, log_prob.detach(), advantages)
    (grad,) = torch.autograd.grad(loss, proposals)
    # at ratio 1: d/dmu of -mean(A log pi) = -mean(A (tau - mu) / sigma^2)
    sigma = torch.tensor([0.5, 0.5, 0.05], dtype=torch.float64)
    expected = -(advantages[0, :, None, None] * (trajectories[0] - proposals[0, 0].detach()) / sigma**2).mean(
        0
    )
    torch.testing.assert_close(grad[0, 0], expected)
    assert stats["ratio_mean"] == 1.0 and stats["clipped_fraction"] == 0.0
    # a sample already 50% more likely than when drawn, with a positive advantage, pulls no further
    log_prob = policy.log_prob(proposals, scores, trajectories, index)
    shifted = log_prob.detach() - math.log(1.5)
    loss, stats = policy_loss(log_prob, shifted, torch.tensor([[1.0, 1.0, 1.0, 1.0]], dtype=torch.float64))
    (grad,) = torch.autograd.grad(loss, proposals)
    assert torch.count_nonzero(grad) == 0 and stats["clipped_fraction"] == 1.0
    with pytest.raises(ValueError, match=r"clip must lie in \(0, 1\), got 1.5"):
        policy_loss(log_prob, log_prob, advantages, clip=1.5)


def test_kl_to_the_reference_is_closed_form():
    policy = GaussianTrajectoryPolicy(sigma_xy=0.5, sigma_heading=0.1)
    proposals, scores = heads(B=2, M=1)
    moved = proposals + torch.tensor([0.5, -0.25, 0.1], dtype=torch.float64)
    # one proposal: sum over the 8 poses of (d / sigma)^2 / 2
    expected = 8 * ((0.5 / 0.5) ** 2 + (0.25 / 0.5) ** 2 + (0.1 / 0.1) ** 2) / 2
    torch.testing.assert_close(
        policy.kl(moved, scores, proposals, scores), torch.full((2,), expected, dtype=torch.float64)
    )
    assert torch.equal(policy.kl(proposals, scores, proposals, scores), torch.zeros(2, dtype=torch.float64))
    # several proposals with equal means: the categoricals' KL alone
    proposals, scores = heads(B=1, M=3)
    reference = torch.zeros_like(scores)
    p = torch.softmax(scores, -1)
    categorical = (p * (torch.log(p) - math.log(1 / 3))).sum(-1)
    torch.testing.assert_close(policy.kl(proposals, scores, proposals, reference), categorical)


def test_bc_anchor_wraps_headings():
    plan = torch.zeros(1, 8, 3, dtype=torch.float64)
    expert = plan.clone()
    expert[..., 0] = 1.0
    expert[..., 2] = 2 * math.pi - 0.1  # 0.1 rad the other way, not 6.18
    assert bc_loss(plan, expert).item() == pytest.approx((1.0 + 0.0 + 0.1) / 3)


def test_a_reward_for_leftward_plans_moves_the_plans_left_in_a_few_steps():
    """The whole loop on a learnable mean: sample, reward, advantages, clipped loss, step."""
    torch.manual_seed(0)
    policy = GaussianTrajectoryPolicy(sigma_xy=0.3, sigma_heading=0.02)
    proposals = torch.zeros(4, 1, 8, 3, dtype=torch.float64, requires_grad=True)
    scores = torch.zeros(4, 1, dtype=torch.float64)
    optimizer = torch.optim.Adam([proposals], lr=0.05)
    for _ in range(25):
        trajectories, index = policy.sample(proposals, scores, 8)
        rewards = trajectories[..., 1].mean(-1)  # mean y: left is positive
        with torch.no_grad():
            old = policy.log_prob(proposals, scores, trajectories, index)
        for _ in range(2):  # two updates on the same samples: the ratio leaves 1
            loss, _ = policy_loss(
                policy.log_prob(proposals, scores, trajectories, index), old, group_advantages(rewards)
            )
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    lateral = proposals.detach()[..., 1]
    assert (lateral.mean(-1) > 0.5).all() and (lateral > 0.2).all()  # every pose of every scene moved left
    # the unrewarded direction only drifts with the sampling noise, far less than the rewarded one moves
    assert proposals.detach()[..., 0].abs().mean() < lateral.mean() / 3


def test_random_walk_noise_has_the_density_and_kl_of_its_covariance():
    """``increments``: pose k's noise sums k steps, covariance sigma^2 L L^T (L: lower-triangular ones)."""
    policy = GaussianTrajectoryPolicy(sigma_xy=0.3, sigma_heading=0.02, increments=True)
    proposals, scores = heads(B=1, M=1)
    trajectories, index = policy.sample(proposals, scores, 3, torch.Generator().manual_seed(2))
    ones = torch.tril(torch.ones(8, 8, dtype=torch.float64))
    expected = torch.zeros(1, 3, dtype=torch.float64)
    for c, sigma in enumerate((0.3, 0.3, 0.02)):
        walk = torch.distributions.MultivariateNormal(proposals[0, 0, :, c], sigma**2 * ones @ ones.T)
        expected[0] += walk.log_prob(trajectories[0, :, :, c])
    torch.testing.assert_close(policy.log_prob(proposals, scores, trajectories, index), expected)
    # the spread grows with the pose: sqrt(k) steps
    many, _ = policy.sample(proposals, scores, 20000, torch.Generator().manual_seed(0))
    spread = (many[0] - proposals[0, 0]).std(0)[:, 0]
    torch.testing.assert_close(
        spread, 0.3 * torch.arange(1, 9, dtype=torch.float64).sqrt(), rtol=0.03, atol=0
    )
    # KL of two walks around means that differ by a constant offset: only the first step differs
    moved = proposals + torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(
        policy.kl(moved, scores, proposals, scores), torch.tensor([0.5], dtype=torch.float64)
    )


def test_a_reward_for_leftward_plans_moves_the_tiny_planner_left(tiny_base):
    """The objective through a real planner: its proposals' log-probabilities carry the gradient."""
    from read_vla.data.collator import ReadVLACollator
    from read_vla.data.synthetic import make_scene
    from read_vla.model import ReadVLAForPlanning
    from tests.model.conftest import tiny_config

    torch.manual_seed(0)
    model = ReadVLAForPlanning.from_base(tiny_base, tiny_config())
    config = model.config
    collate = ReadVLACollator(
        model.processor, config.num_risk_tokens, config.num_queries, grid=config.grid, padding_side="left"
    )
    batch = collate([make_scene(seed) for seed in range(4)])
    policy = GaussianTrajectoryPolicy(sigma_xy=0.25, sigma_heading=0.02, increments=True)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=5e-3)
    model.train()
    lateral = []
    for _ in range(8):
        with torch.no_grad():
            old = model(**batch)
            samples, index = policy.sample(old.proposals.double(), old.scores.double(), 6)
            old_log_prob = policy.log_prob(old.proposals.double(), old.scores.double(), samples, index)
        lateral.append(float(old.trajectory[:, -1, 1].mean()))
        advantages = group_advantages(samples[..., 1].mean(-1))  # reward: the mean y, left is positive
        output = model(**batch)
        log_prob = policy.log_prob(output.proposals.double(), output.scores.double(), samples, index)
        loss, _ = policy_loss(log_prob, old_log_prob, advantages)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert lateral[-1] - lateral[0] > 0.1, lateral  # the final pose moved left (a wrong sign moves it right)
