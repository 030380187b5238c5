"""Open-loop metrics against closed-form answers and hand-placed boxes and polygons."""

import math

import pytest
import torch

from read_vla.eval.metrics import (
    NAVSIM_EGO,
    EgoShape,
    average_displacement_error,
    box_corners,
    boxes_overlap,
    collides,
    collision_steps,
    ego_boxes,
    final_displacement_error,
    offroad_polygons,
    offroad_raster,
)
from read_vla.field.grid import FieldGrid

K = 8


def straight(speed: float, y: float = 0.0) -> torch.Tensor:
    """(1, K, 3) poses along +x at ``speed`` m/s, lateral offset ``y``."""
    t = 0.5 * (torch.arange(K, dtype=torch.float64) + 1)
    return torch.stack([speed * t, torch.full_like(t, y), torch.zeros_like(t)], dim=-1)[None]


def test_ade_fde_closed_form():
    target = straight(10.0)
    # A constant lateral offset of 3 m and a longitudinal 4 m: every pose is 5 m away.
    prediction = target.clone()
    prediction[..., 0] += 4.0
    prediction[..., 1] += 3.0
    assert average_displacement_error(prediction, target).item() == pytest.approx(5.0)
    assert final_displacement_error(prediction, target).item() == pytest.approx(5.0)
    # Error growing linearly, e_k = k + 1 along y: ADE = mean(1..8) = 4.5, FDE = 8.
    growing = target.clone()
    growing[0, :, 1] += torch.arange(1, K + 1, dtype=torch.float64)
    assert average_displacement_error(growing, target).item() == pytest.approx(4.5)
    assert final_displacement_error(growing, target).item() == pytest.approx(8.0)


def test_displacement_ignores_heading_and_checks_shapes():
    target = straight(5.0)
    turned = target.clone()
    turned[..., 2] = 1.0
    assert average_displacement_error(turned, target).item() == 0.0
    with pytest.raises(ValueError, match="target must match"):
        average_displacement_error(target, target[:, :4])


def test_ego_box_centre_is_ahead_of_rear_axle():
    pose = torch.tensor([[2.0, 1.0, math.pi / 2]], dtype=torch.float64)
    box = ego_boxes(pose)[0]
    assert box[0].item() == pytest.approx(2.0, abs=1e-12)
    assert box[1].item() == pytest.approx(1.0 + 1.461)
    assert box[3].item() == 5.176 and box[4].item() == 2.297
    corners = box_corners(ego_boxes(torch.zeros(1, 3)))[0]
    # Front overhang 4.049 m and rear 1.127 m from the rear axle, half width 1.1485 m.
    assert corners[:, 0].max().item() == pytest.approx(4.049)
    assert corners[:, 0].min().item() == pytest.approx(-1.127)
    assert corners[:, 1].max().item() == pytest.approx(2.297 / 2)


def test_boxes_overlap_separating_axis():
    a = torch.tensor([0.0, 0.0, 0.0, 4.0, 2.0], dtype=torch.float64)
    assert boxes_overlap(a, torch.tensor([3.9, 0.0, 0.0, 4.0, 2.0])).item()
    assert boxes_overlap(a, torch.tensor([4.0, 0.0, 0.0, 4.0, 2.0])).item()  # touching
    assert not boxes_overlap(a, torch.tensor([4.1, 0.0, 0.0, 4.0, 2.0])).item()
    # A 2 x 2 box turned 45 degrees whose lower corner reaches 0.1 m into ``a`` from above,
    # and the same box 0.2 m higher, whose corner stops 0.1 m short.
    half_diag = math.sqrt(2.0)  # a 2 x 2 square turned 45 degrees reaches sqrt(2) from its centre
    assert boxes_overlap(a, torch.tensor([0.0, 1.0 + half_diag - 0.1, math.pi / 4, 2.0, 2.0])).item()
    assert not boxes_overlap(a, torch.tensor([0.0, 1.0 + half_diag + 0.1, math.pi / 4, 2.0, 2.0])).item()
    # Diagonal placement where the bounding boxes overlap and only the turned box's own axis
    # separates the two (a test on ``a``'s axes alone would report a collision).
    b = torch.tensor([2.0 + 0.9, 1.0 + 0.9, math.pi / 4, 2.0, 2.0])
    assert not boxes_overlap(a, b).item()


def test_collision_with_box_on_the_path():
    plan = straight(10.0)  # rear axle at 5, 10, ..., 40 m
    # A parked car centred at x = 21 m on the path: the ego reaches it at t = 1.5-2 s.
    parked = torch.tensor([21.0, 0.0, 0.0, 4.5, 1.9], dtype=torch.float64)
    boxes = parked.expand(1, 1, K, 5).clone()
    steps = collision_steps(plan, boxes)[0]
    # Ego front bumper at x_k + 4.049, rear at x_k - 1.127; car spans [18.75, 23.25].
    front = plan[0, :, 0] + 4.049
    rear = plan[0, :, 0] - 1.127
    expected = (front >= 18.75) & (rear <= 23.25)
    assert torch.equal(steps, expected)
    assert steps.any()
    assert collides(plan, boxes).item()
    # The same car 3 m to the left is cleared (half widths 1.1485 + 0.95 < 3).
    beside = boxes.clone()
    beside[..., 1] = 3.0
    assert not collides(plan, beside).item()
    # Marked invalid, the box on the path is ignored.
    assert not collides(plan, boxes, torch.zeros(1, 1, K, dtype=torch.bool)).item()


def test_collision_is_checked_per_time_slice():
    plan = straight(10.0)
    # A car that is at the ego's pose-0 position only at slice 7 (it arrives late): no collision.
    boxes = torch.zeros(1, 1, K, 5, dtype=torch.float64)
    boxes[..., 3:] = torch.tensor([4.5, 1.9], dtype=torch.float64)
    boxes[0, 0, :, 0] = 100.0
    boxes[0, 0, 7, 0] = plan[0, 0, 0] + 1.461
    assert not collides(plan, boxes).item()
    boxes[0, 0, 0, 0] = plan[0, 0, 0] + 1.461
    assert collision_steps(plan, boxes)[0].tolist() == [True] + [False] * 7


def test_nan_padded_boxes_never_collide():
    plan = straight(10.0)
    boxes = torch.full((1, 1, K, 5), float("nan"), dtype=torch.float64)
    assert not collides(plan, boxes).item()


def test_no_agents_means_no_collision():
    plan = straight(3.0)
    assert not collides(plan, torch.zeros(1, 0, K, 5)).item()


ROAD = torch.tensor([[-10.0, -4.0], [120.0, -4.0], [120.0, 4.0], [-10.0, 4.0]], dtype=torch.float64)


def test_offroad_for_a_trajectory_leaving_the_polygon():
    on_road = straight(10.0)[0]
    assert not offroad_polygons(on_road, [ROAD]).any()
    # Drifting left by 0.5 m per pose: the left corners (y + 1.1485) cross y = 4 once y > 2.85.
    drifting = on_road.clone()
    drifting[:, 1] = 0.5 * torch.arange(1, K + 1, dtype=torch.float64)
    drifting[:, 2] = 0.0
    flags = offroad_polygons(drifting, [ROAD])
    expected = drifting[:, 1] + NAVSIM_EGO.width / 2 > 4.0
    assert torch.equal(flags, expected)
    assert flags.any() and not flags.all()


def test_offroad_uses_the_union_of_polygons():
    # The road splits into two abutting polygons at x = 20: a plan across the seam stays on.
    first = torch.tensor([[-10.0, -4.0], [20.0, -4.0], [20.0, 4.0], [-10.0, 4.0]], dtype=torch.float64)
    second = torch.tensor([[20.0, -4.0], [120.0, -4.0], [120.0, 4.0], [20.0, 4.0]], dtype=torch.float64)
    plan = straight(10.0)[0]
    assert not offroad_polygons(plan, [first, second]).any()
    assert offroad_polygons(plan, [first]).any()
    assert offroad_polygons(plan, []).all()


def test_offroad_raster():
    grid = FieldGrid()
    non_drivable = torch.zeros(1, grid.height, grid.width, dtype=torch.bool)
    # Everything left of y = 4 m is non-drivable: columns whose cells lie at y >= 4.
    non_drivable[:, :, 36:] = True
    plan = straight(5.0)
    assert not offroad_raster(plan, non_drivable, grid).any()
    shifted = straight(5.0, y=3.0)  # left corners at y = 4.15
    assert offroad_raster(shifted, non_drivable, grid).all()


def test_custom_ego_shape():
    shape = EgoShape(length=2.0, width=1.0, rear_axle_to_center=0.0)
    corners = box_corners(ego_boxes(torch.zeros(1, 3), shape))[0]
    assert corners[:, 0].max().item() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="positive length"):
        EgoShape(length=0.0)


def test_every_ego_footprint_is_navsims_pacifica_from_one_owner():
    from read_vla import conventions
    from read_vla.eval.metrics import NAVSIM_EGO
    from read_vla.eval.pdm.config import PACIFICA

    # nuplan-devkit vehicle_parameters.py get_pacifica_parameters
    assert (conventions.EGO_LENGTH, conventions.EGO_WIDTH) == (5.176, 2.297)
    assert (conventions.EGO_REAR_TO_CENTER, conventions.EGO_WHEEL_BASE) == (1.461, 3.089)
    assert (NAVSIM_EGO.length, NAVSIM_EGO.width, NAVSIM_EGO.rear_axle_to_center) == (
        PACIFICA.length,
        PACIFICA.width,
        PACIFICA.rear_axle_to_center,
    )
