"""The rule-based field: closed-form agent and boundary terms, and its Gaussian representation."""

import math

import pytest
import torch

from read_vla.field import FieldGrid, GaussianRiskField
from read_vla.field.rule_based import (
    RuleBasedFieldConfig,
    agent_potential,
    boundary_potential,
    boundary_reach,
    distance_to_mask,
    fit_weights,
    rule_based_field,
    rule_based_parameters,
    rule_based_values,
)

CFG = RuleBasedFieldConfig()


def one_agent(box, velocity=(0.0, 0.0), slices=1):
    boxes = torch.tensor(box, dtype=torch.float32).expand(1, slices, 1, 5).clone()
    return boxes, torch.tensor([[velocity]], dtype=torch.float32)


def potential_at(points, box, velocity=(0.0, 0.0), config=CFG):
    boxes, velocities = one_agent(box, velocity)
    pts = torch.tensor(points, dtype=torch.float32).reshape(1, 1, -1, 2)
    return agent_potential(pts, boxes, None, velocities, config)[0, 0]


# ---------------------------------------------------------------------------- agents
def test_static_agent_matches_the_closed_form_in_its_own_frame():
    x0, y0, heading, length, width = 20.0, 3.0, 0.6, 4.5, 2.0
    sigma_a = length / 2 + CFG.long_margin  # 2.75
    sigma_c = width / 2 + CFG.lat_margin  # 1.5
    cases = [(0.0, 0.0), (2.0, 0.0), (0.0, 1.5), (-3.0, 1.0), (4.0, -2.5)]
    points = []
    for a, c in cases:
        points.append(
            (
                x0 + a * math.cos(heading) - c * math.sin(heading),
                y0 + a * math.sin(heading) + c * math.cos(heading),
            )
        )
    values = potential_at(points, (x0, y0, heading, length, width))
    expected = torch.tensor([math.exp(-0.5 * ((a / sigma_a) ** 2 + (c / sigma_c) ** 2)) for a, c in cases])
    torch.testing.assert_close(values, expected, rtol=1e-5, atol=1e-6)


def test_moving_agent_is_shifted_and_stretched_ahead_in_closed_form():
    speed = 10.0
    sigma_a = 2.25 + CFG.long_margin + CFG.stretch_per_speed * speed  # 5.75
    shift = CFG.shift_per_speed * speed  # 3.0
    values = potential_at([(30.0 + 6.0, 0.0), (30.0 - 6.0, 0.0)], (30.0, 0.0, 0.0, 4.5, 2.0), (speed, 0.0))
    expected = torch.tensor(
        [math.exp(-0.5 * ((6.0 - shift) / sigma_a) ** 2), math.exp(-0.5 * ((-6.0 - shift) / sigma_a) ** 2)]
    )
    torch.testing.assert_close(values, expected, rtol=1e-5, atol=1e-6)


def test_faster_agent_reaches_further_ahead():
    box = (20.0, 0.0, 0.0, 4.5, 2.0)
    ahead = [(20.0 + d, 0.0) for d in torch.arange(0.0, 40.0, 0.25).tolist()]

    def reach(velocity):  # distance ahead of the centre where the repulsion falls below 0.1
        values = potential_at(ahead, box, velocity)
        return float(torch.arange(0.0, 40.0, 0.25)[values >= 0.1].max())

    slow, fast = reach((2.0, 0.0)), reach((12.0, 0.0))
    assert fast > slow + 6.0
    # Leaning ahead: at equal distance the fast agent's front is riskier than its rear.
    front_back = potential_at([(28.0, 0.0), (12.0, 0.0)], box, (12.0, 0.0))
    assert front_back[0] > 2.0 * front_back[1]


def test_reversing_agent_leans_backwards():
    # Heading +x but moving -x: the repulsion leans toward -x.
    values = potential_at([(26.0, 0.0), (14.0, 0.0)], (20.0, 0.0, 0.0, 4.5, 2.0), (-8.0, 0.0))
    assert values[1] > 2.0 * values[0]


def test_sources_combine_as_independent_hazards_and_invalid_boxes_vanish():
    box = [25.0, -4.0, 0.3, 4.5, 2.0]
    boxes = torch.tensor([box, box]).reshape(1, 1, 2, 5)
    point = torch.tensor([[[[26.0, -3.0]]]])
    single = potential_at([(26.0, -3.0)], tuple(box))
    both = agent_potential(point, boxes)[0, 0]
    torch.testing.assert_close(both, 1 - (1 - single) ** 2)
    masked = agent_potential(point, boxes, valid=torch.tensor([[[True, False]]]))[0, 0]
    torch.testing.assert_close(masked, single)
    empty = agent_potential(point, torch.zeros(1, 1, 0, 5))
    assert torch.equal(empty, torch.zeros(1, 1, 1))


def test_small_agent_spread_is_floored():
    # A 0.6 m pedestrian gets min_spread across, not 0.3 + 0.5 = 0.8 m.
    values = potential_at([(10.0, 1.0)], (10.0, 0.0, 0.0, 0.6, 0.6))
    torch.testing.assert_close(values, torch.tensor([math.exp(-0.5 * (1.0 / CFG.min_spread) ** 2)]))


# ---------------------------------------------------------------------------- boundary
def test_distance_to_mask_matches_brute_force():
    grid = FieldGrid(x_max=20.0, y_min=-8.0, y_max=8.0)
    torch.manual_seed(0)
    mask = torch.rand(2, grid.height, grid.width) > 0.97
    distance = distance_to_mask(mask, grid, max_distance=4.0)
    centers = grid.cell_centers().reshape(-1, 2)
    for b in range(2):
        sources = centers[mask[b].reshape(-1)]
        brute = torch.cdist(centers, sources).min(dim=1).values.reshape(grid.height, grid.width)
        brute = torch.where(brute <= 4.0 + 1e-6, brute, torch.full_like(brute, math.inf))
        torch.testing.assert_close(distance[b], brute)


def test_boundary_rises_toward_non_drivable_cells_in_closed_form():
    grid = FieldGrid(x_max=10.0, y_min=-8.0, y_max=8.0)
    mask = torch.zeros(1, grid.height, grid.width, dtype=torch.bool)
    mask[:, :, :3] = True  # columns 0-2 (y < -5) off-road
    value = boundary_potential(mask, grid)[0, 5]  # one row, across y
    expected = torch.tensor([1.0, 1.0, 1.0] + [math.exp(-0.5 * d**2) for d in range(1, 4)] + [0.0] * 10)
    torch.testing.assert_close(value, expected)
    assert (value[2:7].diff() < 0).all()  # strictly rising toward the off-road cells
    # exp(-d^2 / 2) falls below the 1e-3 cutoff at 3.72 m: d = 3 m is kept, d = 4 m is cut.
    assert boundary_reach(CFG) == pytest.approx(math.sqrt(2 * math.log(1e3)))
    assert torch.equal(
        boundary_potential(torch.zeros_like(mask), grid), torch.zeros(1, grid.height, grid.width)
    )


def test_values_union_the_boundary_and_agents_and_stay_in_unit_range():
    grid = FieldGrid(x_max=30.0, y_min=-10.0, y_max=10.0, num_slices=2)
    boxes, velocities = one_agent((15.0, -5.0, 0.2, 4.5, 2.0), (6.0, 0.0), slices=2)
    mask = torch.zeros(1, grid.height, grid.width, dtype=torch.bool)
    mask[:, :, :4] = True
    values = rule_based_values(grid, boxes, None, velocities, mask)
    agents = rule_based_values(grid, boxes, None, velocities, None)
    boundary = boundary_potential(mask, grid)
    torch.testing.assert_close(values, 1 - (1 - agents) * (1 - boundary[:, None]))
    assert values.shape == (1, 2, grid.height, grid.width)
    assert float(values.min()) >= 0.0 and float(values.max()) <= 1.0


# ---------------------------------------------------------------------------- Gaussian representation
def random_scene(seed, grid, batch=2, agents=6):
    generator = torch.Generator().manual_seed(seed)
    T = grid.num_slices
    base = torch.rand(batch, agents, 5, generator=generator) * torch.tensor([60.0, 40.0, 6.28, 3.0, 1.0])
    base = base + torch.tensor([grid.x_min + 10.0, grid.y_min + 12.0, -3.14, 3.5, 1.6])
    velocities = torch.randn(batch, agents, 2, generator=generator) * 6.0
    boxes = base[:, None].repeat(1, T, 1, 1)
    boxes[..., :2] += velocities[:, None] * grid.slice_times()[None, :, None, None]
    return boxes, velocities


def test_gaussian_field_matches_the_analytic_agents_within_the_stated_error():
    grid = FieldGrid(num_slices=2)
    worst, worst_off_peak, mean = 0.0, 0.0, []
    worst_plain = 0.0
    for seed in range(2):
        boxes, velocities = random_scene(seed, grid)
        field = rule_based_field(grid, boxes, None, velocities)
        plain = rule_based_field(grid, boxes, None, velocities, config=RuleBasedFieldConfig(fit_steps=0))
        generator = torch.Generator().manual_seed(100 + seed)
        # Points at least 2 m inside the grid, on and between cell centres.
        points = torch.rand(2, 2, 1500, 2, generator=generator) * torch.tensor([76.0, 60.0]) + torch.tensor(
            [2.0, -30.0]
        )
        index = torch.arange(2)[None, :, None].expand(2, 2, 1500).reshape(2, -1)
        analytic = agent_potential(points, boxes, None, velocities)
        error = (field.query(points.reshape(2, -1, 2), index).reshape(analytic.shape) - analytic).abs()
        error_plain = (plain.query(points.reshape(2, -1, 2), index).reshape(analytic.shape) - analytic).abs()
        worst = max(worst, float(error.max()))
        worst_off_peak = max(worst_off_peak, float(error[analytic < 0.8].max()))
        worst_plain = max(worst_plain, float(error_plain.max()))
        mean.append(float(error.mean()))
    # The bounds stated in the module docstring.
    assert worst <= 0.065
    assert worst_off_peak <= 0.02
    assert sum(mean) / len(mean) <= 5e-4
    assert worst_plain > 0.1  # the sharpening is what brings the error down


def test_gaussian_field_matches_the_boundary_at_cell_centres_within_the_stated_error():
    grid = FieldGrid(x_max=40.0, y_min=-16.0, y_max=16.0, num_slices=1)
    mask = torch.zeros(1, grid.height, grid.width, dtype=torch.bool)
    mask[:, :, :5] = True  # a straight road edge
    mask[:, 15:25, 14:19] = True  # a block with convex corners
    field = rule_based_field(grid, torch.zeros(1, 1, 0, 5), non_drivable=mask)
    error = (field.sample_grid() - rule_based_values(grid, torch.zeros(1, 1, 0, 5), non_drivable=mask))[
        0, 0
    ].abs()
    inner = torch.zeros_like(mask[0])
    inner[2:-2, 2:-2] = True  # at least 2 cells inside the grid's outer border
    near_drivable = torch.nn.functional.max_pool2d((~mask).float()[None], 3, 1, 1)[0, 0].bool()
    edge_cells = mask[0] & near_drivable  # non-drivable cells touching a drivable one
    straight = torch.zeros_like(inner)
    straight[30:, 4] = True  # the road edge, away from the block
    assert float(error[inner & edge_cells].max()) <= 0.12  # convex corners
    assert float(error[inner & straight].max()) <= 0.08
    assert float(error[inner & ~edge_cells].max()) <= 0.02


def test_parameters_respect_the_field_bounds():
    grid = FieldGrid(num_slices=2)
    boxes, velocities = random_scene(3, grid)
    mask = torch.zeros(2, grid.height, grid.width, dtype=torch.bool)
    mask[:, :, :6] = True
    weight, sigma_x, sigma_y = rule_based_parameters(grid, boxes, None, velocities, mask)
    assert weight.shape == sigma_x.shape == sigma_y.shape == (2, 2, grid.height, grid.width)
    assert float(weight.min()) >= 0.0 and float(weight.max()) <= 1.0
    assert torch.equal(sigma_x, torch.full_like(sigma_x, 0.7)) and torch.equal(sigma_y, sigma_x)
    # The representation scale is clamped into the field's range.
    _, sigma_x, _ = rule_based_parameters(grid, boxes, None, velocities, mask, sigma_min=1.0, sigma_max=3.0)
    assert torch.equal(sigma_x, torch.full_like(sigma_x, 1.0))
    field = rule_based_field(grid, boxes, None, velocities, mask)
    assert isinstance(field, GaussianRiskField) and field.batch_size == 2


def test_fit_weights_reproduces_a_smooth_field_at_cell_centres():
    grid = FieldGrid(x_max=30.0, y_min=-15.0, y_max=15.0, num_slices=1)
    centers = grid.cell_centers()
    values = 0.8 * torch.exp(-((centers - torch.tensor([15.0, 0.0])) ** 2).sum(-1) / (2 * 2.0**2))[None, None]
    weight = fit_weights(values, grid, sigma=0.7, steps=20)
    sigma = torch.full_like(weight, 0.7)
    sampled = GaussianRiskField(grid, weight, sigma, sigma).sample_grid()
    assert float((sampled - values).abs().max()) < 2e-3


# ---------------------------------------------------------------------------- bad input
def test_bad_inputs_name_the_argument():
    grid = FieldGrid(num_slices=2)
    boxes = torch.zeros(1, 2, 1, 5)
    with pytest.raises(ValueError, match=r"boxes must be a tensor of shape \(B, T, N, 5\)"):
        rule_based_values(grid, torch.zeros(1, 2, 5))
    with pytest.raises(ValueError, match="boxes has 3 slices"):
        rule_based_values(grid, torch.zeros(1, 3, 1, 5))
    with pytest.raises(ValueError, match=r"valid must have shape \(B, T, N\) = \(1, 2, 1\)"):
        rule_based_values(grid, boxes, valid=torch.ones(1, 2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"velocities must have shape \(B, N, 2\) = \(1, 1, 2\)"):
        rule_based_values(grid, boxes, velocities=torch.zeros(1, 2))
    with pytest.raises(ValueError, match=r"non_drivable must have shape \(B, 80, 64\)"):
        rule_based_values(grid, boxes, non_drivable=torch.zeros(1, 64, 80, dtype=torch.bool))
    with pytest.raises(TypeError, match="non_drivable must be a bool mask"):
        rule_based_values(grid, boxes, non_drivable=torch.zeros(1, 80, 64))
    with pytest.raises(ValueError, match="negative length or width"):
        rule_based_values(grid, torch.tensor([0.0, 0.0, 0.0, -1.0, 2.0]).expand(1, 2, 1, 5))
    with pytest.raises(ValueError, match="RuleBasedFieldConfig.agent_amplitude must lie in"):
        RuleBasedFieldConfig(agent_amplitude=1.5)
    with pytest.raises(ValueError, match="RuleBasedFieldConfig.boundary_spread must be > 0"):
        RuleBasedFieldConfig(boundary_spread=0.0)
    with pytest.raises(ValueError, match="RuleBasedFieldConfig.fit_steps must be an integer"):
        RuleBasedFieldConfig(fit_steps=2.5)
