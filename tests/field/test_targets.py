import math

import numpy as np
import pytest
import torch

from read_vla.field import (
    FieldGrid,
    constant_velocity_rollout,
    points_in_polygon,
    rasterize_boxes,
    rasterize_polygons,
    residual_scales,
)
from read_vla.field.targets import points_in_boxes


def box_corners(x, y, heading, length, width):
    c, s = math.cos(heading), math.sin(heading)
    local = [
        (length / 2, width / 2),
        (-length / 2, width / 2),
        (-length / 2, -width / 2),
        (length / 2, -width / 2),
    ]
    return torch.tensor([[x + c * u - s * v, y + s * u + c * v] for u, v in local], dtype=torch.float64)


def test_axis_aligned_box_covers_expected_cells():
    grid = FieldGrid()
    # Centres x in {10.5, 11.5, 12.5}, y in {-0.5, 0.5}: a 3 x 2 block.
    mask = rasterize_boxes([[[11.5, 0.0, 0.0, 3.2, 2.2]]], grid)
    assert mask.shape == (1, 80, 64)
    cells = mask[0].nonzero().tolist()
    assert cells == [[10, 31], [10, 32], [11, 31], [11, 32], [12, 31], [12, 32]]


@pytest.mark.parametrize("heading", [0.3, -1.1, 2.5, math.pi / 4])
def test_rotated_box_matches_point_in_polygon(heading):
    grid = FieldGrid()
    box = (20.3, -4.2, heading, 4.8, 1.9)
    mask = rasterize_boxes(torch.tensor([[box]]), grid)[0]
    centers = grid.cell_centers(dtype=torch.float64).reshape(-1, 2)
    expected = points_in_polygon(centers, box_corners(*box)).reshape(80, 64)
    assert mask.sum() > 5
    assert torch.equal(mask, expected)


def test_invalid_boxes_are_ignored_and_slices_independent():
    grid = FieldGrid()
    boxes = torch.tensor([[[10.0, 0.0, 0.0, 2.0, 2.0], [30.0, 5.0, 0.0, 2.0, 2.0]]]).repeat(2, 1, 1)
    valid = torch.tensor([[True, False], [False, True]])
    mask = rasterize_boxes(boxes, grid, valid)
    assert mask[0, 9:11, 31:33].all() and not mask[0, 29:31].any()
    assert mask[1, 29:31, 36:38].all() and not mask[1, 9:11].any()
    assert rasterize_boxes(torch.zeros(3, 0, 5), grid).shape == (3, 80, 64)


def test_windowed_rasterisation_equals_testing_every_cell():
    # Boxes of every size and heading, on, across and off the grid's edge, including one larger
    # than the grid (the every-cell path) and a bus straddling the corner.
    grid = FieldGrid()
    gen = torch.Generator().manual_seed(3)
    T, N = 4, 40
    xy = torch.rand(T, N, 2, generator=gen) * torch.tensor([100.0, 84.0]) - torch.tensor([30.0, 42.0])
    heading = (torch.rand(T, N, 1, generator=gen) - 0.5) * 2 * math.pi
    size = torch.rand(T, N, 2, generator=gen) * torch.tensor([14.0, 3.0]) + 0.3
    boxes = torch.cat([xy, heading, size], dim=-1)
    boxes[0, 0] = torch.tensor([grid.x_max, grid.y_max, 0.7, 12.0, 2.6])
    boxes[1, 0] = torch.tensor([20.0, 0.0, 0.3, 150.0, 4.0])
    valid = torch.rand(T, N, generator=gen) > 0.2
    valid[:2, 0] = True
    centers = grid.cell_centers().reshape(-1, 2)
    for with_centre in (False, True):
        fast = rasterize_boxes(boxes, grid, valid=valid, include_center_cell=with_centre)
        for t in range(T):
            b = boxes[t][valid[t]]
            slow = points_in_boxes(centers, b).any(dim=0).reshape(grid.height, grid.width)
            if with_centre:
                cells = grid.world_to_cell(b[grid.contains(b[:, :2]), :2])
                slow[cells[:, 0], cells[:, 1]] = True
            assert torch.equal(fast[t], slow)
    assert rasterize_boxes(boxes[1:2, :1], grid).sum() >= 4 * 80


def test_small_agents_keep_the_cell_of_their_centre():
    grid = FieldGrid()
    # A 0.6 m pedestrian between cell centres covers none of them.
    pedestrian = torch.tensor([[[10.0, 2.0, 0.3, 0.6, 0.6]]])
    assert not rasterize_boxes(pedestrian, grid, include_center_cell=False).any()
    mask = rasterize_boxes(pedestrian, grid)
    assert mask[0].nonzero().tolist() == [[10, 34]]
    # Off the grid, nothing is marked.
    assert not rasterize_boxes(torch.tensor([[[-3.0, 0.0, 0.0, 0.6, 0.6]]]), grid).any()


def test_invalid_boxes_may_hold_nan():
    boxes = torch.tensor([[[10.0, 0.0, 0.0, 2.0, 2.0], [float("nan")] * 5]])
    mask = rasterize_boxes(boxes, FieldGrid(), valid=torch.tensor([[True, False]]))
    assert mask[0, 9:11, 31:33].all() and mask.sum() == 4


def test_bad_boxes_raise():
    with pytest.raises(ValueError, match=r"boxes must have shape \(T, N, 5\)"):
        rasterize_boxes(torch.zeros(2, 3, 4), FieldGrid())
    with pytest.raises(ValueError, match="NaN or Inf in valid entries"):
        rasterize_boxes([[[float("nan"), 0, 0, 1, 1]]], FieldGrid())
    with pytest.raises(ValueError, match=r"valid must have shape \(1, 1\)"):
        rasterize_boxes([[[1.0, 0, 0, 1, 1]]], FieldGrid(), valid=[[True, False]])


def test_polygon_rasterisation():
    grid = FieldGrid()
    square = [[0.0, -2.0], [3.0, -2.0], [3.0, 2.0], [0.0, 2.0]]
    mask = rasterize_polygons([square], grid)
    assert mask.sum() == 3 * 4
    assert mask[0:3, 30:34].all()
    # A triangle: the centre (5.5, 0.5) lies inside, (5.5, 3.5) outside.
    tri = np.array([[4.0, -1.0], [8.0, -1.0], [4.0, 3.0]])
    tmask = rasterize_polygons([tri], grid)
    assert tmask[5, 32] and not tmask[5, 35]
    centers = grid.cell_centers(dtype=torch.float64).reshape(-1, 2)
    assert torch.equal(tmask.reshape(-1), points_in_polygon(centers, torch.tensor(tri)))
    assert not rasterize_polygons([], grid).any()
    with pytest.raises(ValueError, match=r"polygons\[0\] must have shape"):
        rasterize_polygons([[[0.0, 0.0], [1.0, 1.0]]], grid)


def test_point_on_polygon_edge_counts_inside():
    square = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    points = torch.tensor([[1.0, 0.5], [0.5, 0.0], [1.0001, 0.5]], dtype=torch.float64)
    assert points_in_polygon(points, square).tolist() == [True, True, False]


def test_constant_velocity_rollout():
    velocity = torch.tensor([[2.0, 0.0], [1.0, -1.0]])
    times = torch.tensor([0.5, 1.0])
    rollout = constant_velocity_rollout(velocity, times)
    assert torch.equal(rollout, torch.tensor([[[1.0, 0.0], [2.0, 0.0]], [[0.5, -0.5], [1.0, -1.0]]]))


def test_residual_scales_is_per_slice_quantile():
    times = 0.5 * (np.arange(8) + 1)
    velocities = np.array([[4.0, 0.0]] * 11)
    trajectories = np.zeros((11, 8, 3))
    trajectories[:, :, 0] = 4.0 * times
    # Lateral deviation of sample n at slice k: n * (k + 1) * 0.1 metres.
    for n in range(11):
        trajectories[n, :, 1] = n * (np.arange(8) + 1) * 0.1
    scales = residual_scales(trajectories, velocities, q=0.9)
    expected = np.quantile(np.arange(11)[:, None] * (np.arange(8) + 1) * 0.1, 0.9, axis=0)
    assert np.allclose(scales.numpy(), np.maximum(expected, 0.1), atol=1e-6)
    with pytest.raises(ValueError, match="q must lie in"):
        residual_scales(trajectories, velocities, q=0.0)
    with pytest.raises(ValueError, match=r"velocities must have shape \(11, 2\)"):
        residual_scales(trajectories, velocities[:3])


def test_the_residual_loss_and_the_residual_scales_measure_one_residual():
    from read_vla.field import GaussianRiskField, kinematic_residual_loss

    grid = FieldGrid()
    times = grid.slice_times(dtype=torch.float64)
    assert times.tolist() == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]  # the one horizon
    velocity = torch.tensor([[4.0, 1.0]])
    # The expert drifts 0.3 (k + 1) m to the right of v t and keeps its heading (turn weight 1).
    expert = torch.zeros(1, 8, 3, dtype=torch.float64)
    expert[0, :, :2] = constant_velocity_rollout(velocity.double(), times)[0]
    expert[0, :, 1] -= 0.3 * torch.arange(1, 9)
    scale = residual_scales(expert, velocity, q=1.0)  # one sample: its own residual, with default times
    torch.testing.assert_close(scale, (0.3 * torch.arange(1, 9)).float())
    # On an empty field the loss is the mean squared target clamp(r / s): exactly 1 when both
    # sides compute the same r_t at the same times.
    shape = (1, *grid.shape)
    field = GaussianRiskField(grid, torch.zeros(shape), torch.ones(shape), torch.ones(shape))
    loss = kinematic_residual_loss(field, expert.float(), velocity, scale)
    torch.testing.assert_close(loss, torch.tensor(1.0))
    half = kinematic_residual_loss(field, expert.float(), velocity, 2 * scale)
    torch.testing.assert_close(half, torch.tensor(0.25))
