import math

import pytest
import torch

from read_vla.field import (
    FieldGrid,
    FieldLossWeights,
    FieldTargets,
    GaussianRiskField,
    agent_loss,
    dense_target_loss,
    expert_path_loss,
    field_loss,
    interior_mask,
    kinematic_residual_loss,
    non_drivable_loss,
    sparsity_loss,
    turn_weights,
)

GRID = FieldGrid(x_max=20.0, y_min=-8.0, y_max=8.0, num_slices=8)


def blank_field(batch=1, sigma=1.0):
    shape = (batch, GRID.num_slices, GRID.height, GRID.width)
    return torch.zeros(shape), torch.full(shape, sigma), torch.full(shape, sigma)


def straight(batch=1, speed=4.0):
    t = GRID.slice_times()
    traj = torch.zeros(batch, 8, 3)
    traj[..., 0] = speed * t
    return traj


def test_non_drivable_loss_uses_time_average():
    values = torch.zeros(1, 2, 3, 3)
    values[0, 0, 0, 0], values[0, 1, 0, 0] = 0.2, 0.6  # mean 0.4
    values[0, :, 1, 1] = 1.0
    mask = torch.zeros(1, 3, 3, dtype=torch.bool)
    mask[0, 0, 0] = mask[0, 1, 1] = True
    assert torch.isclose(
        non_drivable_loss(values, mask, border_cells=0), torch.tensor(((0.4 - 1) ** 2 + 0.0) / 2)
    )
    assert torch.isclose(
        non_drivable_loss(values, mask, r0=0.5, border_cells=0), torch.tensor((0.1**2 + 0.5**2) / 2)
    )


def test_masked_losses_are_per_scene_means_then_a_mean_over_scenes():
    # Scene 0 has one masked cell (cost 1), scene 1 three (cost 0.25 each), scene 2 none:
    # each scene with cells weighs the same, whatever its mask's size; scene 2 is left out.
    values = torch.zeros(3, 1, 2, 2)
    values[1] = 0.5
    mask = torch.zeros(3, 2, 2, dtype=torch.bool)
    mask[0, 0, 0] = True
    mask[1, 0, 0] = mask[1, 0, 1] = mask[1, 1, 0] = True
    per_scene = (1.0 + 0.25) / 2
    assert torch.isclose(non_drivable_loss(values, mask, border_cells=0), torch.tensor(per_scene))
    assert torch.isclose(agent_loss(values, mask[:, None], border_cells=0), torch.tensor(per_scene))


@pytest.mark.parametrize("loss", [non_drivable_loss, agent_loss])
def test_masked_losses_of_a_batch_are_the_mean_of_its_scenes(loss):
    # Accumulating two micro-batches of one scene each gives the loss of the batch of two.
    gen = torch.Generator().manual_seed(3)
    values = torch.rand(2, 8, 6, 5, generator=gen)
    mask = torch.rand(2, 8, 6, 5, generator=gen) < torch.tensor([0.1, 0.6]).view(2, 1, 1, 1)
    if loss is non_drivable_loss:
        mask = mask[:, 0]
    whole = loss(values, mask)
    halves = (loss(values[:1], mask[:1]) + loss(values[1:], mask[1:])) / 2
    assert torch.isclose(whole, halves)


def test_masked_losses_leave_the_grid_border_out():
    # Only the border ring is masked and wrong: with the default one-cell ring left out the
    # loss is 0; interior cells still count, and border_cells=2 drops the second ring too.
    values = torch.zeros(1, 2, 6, 6)
    ring = torch.ones(1, 6, 6, dtype=torch.bool)
    ring[0, 1:-1, 1:-1] = False
    assert non_drivable_loss(values, ring).item() == 0.0
    assert agent_loss(values, ring[:, None].expand(1, 2, 6, 6)).item() == 0.0
    assert non_drivable_loss(values, ring, border_cells=0).item() == 1.0
    second = torch.zeros(1, 6, 6, dtype=torch.bool)
    second[0, 1, 1:5] = True
    values[0, :, 2, 2] = 0.5
    second[0, 2, 2] = True
    assert non_drivable_loss(values, second).item() == pytest.approx((4 * 1.0 + 0.25) / 5)
    assert non_drivable_loss(values, second, border_cells=2).item() == pytest.approx(0.25)
    assert interior_mask(6, 6, 3).sum().item() == 0
    with pytest.raises(ValueError, match="border_cells must be an integer >= 0, got -1"):
        interior_mask(6, 6, -1)


def test_dense_target_loss_is_the_mean_squared_error_inside_the_border():
    values = torch.zeros(1, 2, 4, 4)
    target = torch.zeros(1, 2, 4, 4)
    target[0, 0, 1, 1] = 0.5  # interior: one of 2 * 4 interior pairs
    target[0, 1, 0, 0] = 1.0  # border: left out
    assert dense_target_loss(values, target).item() == pytest.approx(0.25 / 8)
    assert dense_target_loss(values, target, border_cells=0).item() == pytest.approx((0.25 + 1.0) / 32)
    assert dense_target_loss(values, None).item() == 0.0
    with pytest.raises(ValueError, match=r"dense_target must have shape \(1, 2, 4, 4\), got \(1, 4, 4\)"):
        dense_target_loss(values, target[:, 0])


def test_field_loss_dense_term_replaces_the_constraints():
    # The rule-based control: the five constraints off, the dense term on.
    field, w = _field(requires_grad=True)
    targets = _targets()
    targets.dense_target = torch.full_like(field.weight, 0.3).detach()
    weights = FieldLossWeights(ndr=0, agent=0, reg=0, gt=0, res=0, dense=2.0)
    total, parts = field_loss(field, targets, weights)
    expected = dense_target_loss(field.sample_grid(), targets.dense_target)
    assert torch.isclose(parts["dense"], expected)
    assert torch.isclose(total, 2.0 * expected)
    assert FieldLossWeights().dense == 0.0
    (grad,) = torch.autograd.grad(total, w)
    assert grad.abs().sum() > 0
    with pytest.raises(ValueError, match="FieldLossWeights.border_cells must be an integer >= 0"):
        FieldLossWeights(border_cells=1.5)


def test_agent_loss_is_mean_over_masked_cells_and_slices():
    values = torch.tensor([[[[0.5, 0.0]], [[0.0, 0.9]]]])  # (1, 2, 1, 2)
    mask = torch.tensor([[[[True, False]], [[False, True]]]])
    assert torch.isclose(agent_loss(values, mask, border_cells=0), torch.tensor((0.25 + 0.01) / 2))


def test_empty_masks_give_zero_not_nan():
    values = torch.rand(2, 8, 4, 4, requires_grad=True)
    for loss in (
        non_drivable_loss(values, torch.zeros(2, 4, 4, dtype=torch.bool)),
        agent_loss(values, torch.zeros(2, 8, 4, 4, dtype=torch.bool)),
        non_drivable_loss(values, None),
        agent_loss(values, None),
    ):
        assert loss.item() == 0.0
        (grad,) = torch.autograd.grad(loss, values)
        assert torch.equal(grad, torch.zeros_like(values))


def test_sparsity_is_the_mean():
    values = torch.arange(16.0).reshape(1, 1, 4, 4)
    assert sparsity_loss(values).item() == 7.5


def test_expert_path_loss_single_gaussian():
    w, sx, sy = blank_field()
    traj = straight()
    # A unit Gaussian centred on cell (4, 8) = (4.5, 0.5) at slice 1; pose 1 is at (4.0, 0.0).
    w[0, 1, 4, 8] = 1.0
    field = GaussianRiskField(GRID, w, sx, sy)
    r = math.exp(-(0.5**2 + 0.5**2) / 2) / (2 * math.pi)
    assert torch.isclose(expert_path_loss(field, traj), torch.tensor(r**2 / 8), rtol=1e-5)


def test_kinematic_residual_on_zero_field_is_weighted_target_energy():
    w, sx, sy = blank_field(batch=2)
    field = GaussianRiskField(GRID, w, sx, sy)
    t = GRID.slice_times()
    velocity = torch.tensor([[4.0, 0.0], [4.0, 0.0]])
    traj = straight(2)
    traj[0, :, 1] = 0.5 * t  # lateral drift: residual 0.5 t
    traj[1, :, 1] = 0.5 * t
    traj[1, :, 2] = torch.linspace(0.0, 0.5, 8)  # the same drift with a heading change of 0.5 rad
    scale = torch.full((8,), 1.5)
    expected_0 = ((0.5 * t / 1.5).clamp(0, 1) ** 2).mean()
    expected = (expected_0 * 1.0 + expected_0 * math.exp(-1.0)) / 2
    loss = kinematic_residual_loss(field, traj, velocity, scale, turn_scale=0.5)
    assert torch.isclose(loss, expected, rtol=1e-6)


def test_kinematic_residual_matches_field_value_on_rollout():
    w, sx, sy = blank_field()
    w[0, 0, 1, 8] = 1.0  # centre (1.5, 0.5); the rollout's pose 0 is (1.0, 0.0)
    field = GaussianRiskField(GRID, w, sx, sy)
    velocity = torch.tensor([[2.0, 0.0]])
    traj = straight(speed=2.0)
    r = math.exp(-0.25) / (2 * math.pi)
    loss = kinematic_residual_loss(field, traj, velocity, torch.ones(8))
    assert torch.isclose(loss, torch.tensor(r**2 / 8), rtol=1e-5)


def test_turn_weights_closed_form():
    traj = torch.zeros(3, 8, 3)
    traj[1, -1, 2] = 0.5
    traj[2, -1, 2] = -1.0
    expected = torch.tensor([1.0, math.exp(-1.0), math.exp(-4.0)])
    assert torch.allclose(turn_weights(traj, 0.5), expected)


def _targets(batch=2):
    gen = torch.Generator().manual_seed(0)
    non_drivable = torch.zeros(batch, GRID.height, GRID.width, dtype=torch.bool)
    non_drivable[:, :, :3] = True
    occupancy = torch.zeros(batch, 8, GRID.height, GRID.width, dtype=torch.bool)
    occupancy[:, :, 10:12, 7:9] = True
    traj = straight(batch)
    traj[:, :, 1] = 0.1 * torch.randn(batch, 8, generator=gen)
    return FieldTargets(
        traj, torch.tensor([[4.0, 0.2]] * batch), torch.full((8,), 1.0), non_drivable, occupancy
    )


def _field(batch=2, requires_grad=False):
    gen = torch.Generator().manual_seed(1)
    shape = (batch, 8, GRID.height, GRID.width)
    w = torch.rand(shape, generator=gen).requires_grad_(requires_grad)
    s = (0.5 + torch.rand(shape, generator=gen)).requires_grad_(requires_grad)
    return GaussianRiskField(GRID, w, s, s), w


def test_field_loss_is_weighted_sum_of_named_parts():
    field, w = _field(requires_grad=True)
    targets = _targets()
    weights = FieldLossWeights(ndr=2.0, agent=0.5, reg=0.25, gt=3.0, res=1.5)
    total, parts = field_loss(field, targets, weights)
    assert set(parts) == {"ndr", "agent", "reg", "gt", "res", "dense"}
    expected = (
        2.0 * parts["ndr"]
        + 0.5 * parts["agent"]
        + 0.25 * parts["reg"]
        + 3.0 * parts["gt"]
        + 1.5 * parts["res"]
    )
    assert torch.isclose(total, expected)
    values = field.sample_grid()
    assert torch.isclose(parts["ndr"], non_drivable_loss(values, targets.non_drivable))
    assert torch.isclose(parts["gt"], expert_path_loss(field, targets.trajectory))
    total.backward()
    assert torch.isfinite(w.grad).all() and w.grad.abs().sum() > 0


def test_field_loss_point_terms_equal_their_own_functions_in_value_and_gradient():
    # field_loss queries the expert's poses and the rollout together; each term must still be
    # the one its own function gives, and so must the gradient (the two point sets differ).
    field, w = _field(requires_grad=True)
    targets = _targets()
    weights = FieldLossWeights(ndr=0.0, agent=0.0, reg=0.0, gt=2.0, res=0.5)
    total, parts = field_loss(field, targets, weights)
    gt = expert_path_loss(field, targets.trajectory)
    res = kinematic_residual_loss(field, targets.trajectory, targets.velocity, targets.residual_scale)
    assert torch.equal(parts["gt"], gt.detach()) and torch.equal(parts["res"], res.detach())
    assert gt.item() != res.item()
    (joint,) = torch.autograd.grad(total, w)
    (separate,) = torch.autograd.grad(2.0 * gt + 0.5 * res, w)
    assert torch.allclose(joint, separate, rtol=1e-5, atol=1e-8) and separate.abs().sum() > 0


@pytest.mark.parametrize("name", ["ndr", "agent", "reg", "gt", "res"])
def test_zeroing_a_weight_removes_its_term(name):
    field, _ = _field(requires_grad=True)
    targets = _targets()
    full_total, full_parts = field_loss(field, targets, FieldLossWeights())
    weights = FieldLossWeights(**{name: 0.0})
    total, parts = field_loss(field, targets, weights)
    removed = getattr(FieldLossWeights(), name) * full_parts[name]
    assert torch.isclose(total, full_total - removed, atol=1e-6)
    assert not parts[name].requires_grad


def test_field_loss_without_grid_terms_skips_grid_sampling():
    field, _ = _field()
    total, parts = field_loss(field, _targets(), FieldLossWeights(ndr=0, agent=0, reg=0))
    assert parts["ndr"].item() == parts["agent"].item() == parts["reg"].item() == 0.0
    assert torch.isclose(total, parts["gt"] + parts["res"])


def test_loss_weight_validation_and_shape_errors():
    with pytest.raises(ValueError, match="FieldLossWeights.reg must be >= 0"):
        FieldLossWeights(reg=-1.0)
    field, _ = _field()
    with pytest.raises(ValueError, match=r"trajectory must have shape \(B=2, K=8, 3\)"):
        expert_path_loss(field, torch.zeros(2, 6, 3))
    with pytest.raises(ValueError, match=r"non_drivable must have shape \(2, 20, 16\)"):
        non_drivable_loss(field.sample_grid(), torch.zeros(2, 80, 64, dtype=torch.bool))
    with pytest.raises(ValueError, match="residual_scale must be positive"):
        kinematic_residual_loss(field, straight(2), torch.zeros(2, 2), torch.zeros(8))


def test_field_loss_passes_the_configured_r0_to_both_grid_terms():
    # A blank field is 0 everywhere, so each masked cell costs exactly r0^2 and the expert's
    # straight constant-speed path costs nothing: total = (lambda_n + lambda_a) r0^2.
    weight, sx, sy = blank_field(batch=2)
    field = GaussianRiskField(GRID, weight, sx, sy)
    non_drivable = torch.zeros(2, GRID.height, GRID.width, dtype=torch.bool)
    non_drivable[:, :3] = True
    occupancy = torch.zeros(2, GRID.num_slices, GRID.height, GRID.width, dtype=torch.bool)
    occupancy[1, 4:, 10:12, 6:9] = True
    targets = FieldTargets(
        trajectory=straight(batch=2, speed=4.0),
        velocity=torch.tensor([[4.0, 0.0], [4.0, 0.0]]),
        residual_scale=torch.ones(8),
        non_drivable=non_drivable,
        agent_occupancy=occupancy,
    )
    for r0 in (0.5, 0.8):
        weights = FieldLossWeights(ndr=2.0, agent=3.0, r0=r0)
        total, parts = field_loss(field, targets, weights)
        assert parts["ndr"].item() == pytest.approx(r0**2)
        assert parts["agent"].item() == pytest.approx(r0**2)
        assert parts["reg"].item() == parts["gt"].item() == parts["res"].item() == 0.0
        assert total.item() == pytest.approx(5.0 * r0**2)


def test_field_loss_passes_the_configured_turn_scale_to_the_residual_term():
    # The drifting, turning expert of the closed-form residual test above: on a blank field
    # L_res = mean_b w_b * mean_k target_k^2 with w = exp(-(0.5 / turn_scale)^2) for the turn.
    weight, sx, sy = blank_field(batch=2)
    field = GaussianRiskField(GRID, weight, sx, sy)
    t = GRID.slice_times()
    trajectory = straight(2)
    trajectory[:, :, 1] = 0.5 * t
    trajectory[1, :, 2] = torch.linspace(0.0, 0.5, 8)
    targets = FieldTargets(trajectory, torch.tensor([[4.0, 0.0]] * 2), torch.full((8,), 1.5))
    energy = float(((0.5 * t / 1.5).clamp(0, 1) ** 2).mean())
    for turn_scale in (0.25, 1.0):
        weights = FieldLossWeights(ndr=0.0, agent=0.0, reg=0.0, gt=0.0, res=2.0, turn_scale=turn_scale)
        total, parts = field_loss(field, targets, weights)
        expected = energy * (1.0 + math.exp(-((0.5 / turn_scale) ** 2))) / 2
        assert parts["res"].item() == pytest.approx(expected, rel=1e-6)
        assert total.item() == pytest.approx(2.0 * expected, rel=1e-6)


def test_turn_weights_default_scale_is_half_a_radian():
    trajectory = torch.zeros(1, 8, 3)
    trajectory[0, -1, 2] = 0.5
    assert turn_weights(trajectory).item() == pytest.approx(math.exp(-1.0))
    assert FieldLossWeights().turn_scale == 0.5


def test_weighted_parts_keep_their_gradient_and_zero_weighted_ones_do_not():
    field, w = _field(requires_grad=True)
    _, parts = field_loss(field, _targets(), FieldLossWeights(reg=0.0, res=0.0))
    for name in ("ndr", "agent", "gt"):
        (grad,) = torch.autograd.grad(parts[name], w, retain_graph=True)
        assert grad.abs().sum() > 0, name
    assert not parts["reg"].requires_grad and not parts["res"].requires_grad


def test_agent_mask_shape_error_names_the_mask():
    field, _ = _field()
    with pytest.raises(ValueError, match=r"agent_occupancy must have shape \(2, 8, 20, 16\)"):
        agent_loss(field.sample_grid(), torch.zeros(2, 8, 80, 64, dtype=torch.bool))


def test_kinematic_residual_compares_field_and_target_where_both_are_nonzero():
    # The Gaussian of the test above meets the rollout's pose 0 (risk r); the expert runs 0.3 m
    # beside the rollout, so every target is 0.3: L = ((r - 0.3)^2 + 7 * 0.3^2) / 8.
    w, sx, sy = blank_field()
    w[0, 0, 1, 8] = 1.0
    field = GaussianRiskField(GRID, w, sx, sy)
    traj = straight(speed=2.0)
    traj[..., 1] = 0.3
    r = math.exp(-0.25) / (2 * math.pi)
    loss = kinematic_residual_loss(field, traj, torch.tensor([[2.0, 0.0]]), torch.ones(8))
    assert loss.item() == pytest.approx(((r - 0.3) ** 2 + 7 * 0.09) / 8, rel=1e-5)
    # The default turn scale is half a radian: a 0.5 rad turn weighs the sample by 1/e.
    traj[0, -1, 2] = 0.5
    turned = kinematic_residual_loss(field, traj, torch.tensor([[2.0, 0.0]]), torch.ones(8))
    assert turned.item() == pytest.approx(loss.item() * math.exp(-1.0), rel=1e-5)


def test_kinematic_residual_shape_errors_name_the_argument():
    field, _ = _field()
    with pytest.raises(ValueError, match=r"velocity must have shape \(2, 2\), got \(2, 3\)"):
        kinematic_residual_loss(field, straight(2), torch.zeros(2, 3), torch.ones(8))
    with pytest.raises(ValueError, match=r"residual_scale must have shape \(8,\) or \(2, 8\), got \(7,\)"):
        kinematic_residual_loss(field, straight(2), torch.zeros(2, 2), torch.ones(7))
    with pytest.raises(ValueError, match=r"trajectory must have shape \(B=2, K=8, 3\)"):
        kinematic_residual_loss(field, straight(3), torch.zeros(3, 2), torch.ones(8))
    with pytest.raises(ValueError, match=r"FieldLossWeights.gt must be a finite number, got nan"):
        FieldLossWeights(gt=float("nan"))


def test_turn_weights_apply_per_sample_and_the_scale_must_be_positive():
    # Sample 0 follows the rollout exactly (energy 0), sample 1 drifts and turns: the loss is
    # sample 1's weighted energy over 2, not the mean weight times the mean energy.
    weight, sx, sy = blank_field(batch=2)
    field = GaussianRiskField(GRID, weight, sx, sy)
    t = GRID.slice_times()
    trajectory = straight(2)
    trajectory[1, :, 1] = 0.5 * t
    trajectory[1, :, 2] = torch.linspace(0.0, 0.5, 8)
    energy = float(((0.5 * t / 1.5).clamp(0, 1) ** 2).mean())
    loss = kinematic_residual_loss(field, trajectory, torch.tensor([[4.0, 0.0]] * 2), torch.full((8,), 1.5))
    assert loss.item() == pytest.approx(math.exp(-1.0) * energy / 2, rel=1e-6)
    with pytest.raises(ValueError, match="turn_scale must be positive, got 0"):
        turn_weights(trajectory, 0.0)
    with pytest.raises(ValueError, match="FieldLossWeights.turn_scale must be positive, got 0"):
        FieldLossWeights(turn_scale=0.0)
