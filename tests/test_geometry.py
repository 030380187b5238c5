"""read_vla.geometry: closed-form answers for the shared geometric tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from read_vla.geometry import (
    as_polygon,
    box_corners,
    boxes_overlap,
    cell_centres_in_polygons,
    contains_points,
    from_frame,
    points_in_any,
    points_in_boxes,
    points_in_polygon,
    polygons_from_corners,
    poses_to_frame,
    to_frame,
    wrap_angle,
)


def test_wrap_angle_lands_in_half_open_interval():
    angles = np.array([np.pi, -np.pi, 3 * np.pi / 2, -3 * np.pi / 2, 0.25, 7.0])
    expected = np.array([np.pi, np.pi, -np.pi / 2, np.pi / 2, 0.25, 7.0 - 2 * np.pi])
    np.testing.assert_allclose(wrap_angle(angles), expected, atol=1e-12)


def test_wrap_angle_of_a_tensor_matches_the_array_and_keeps_its_gradient():
    angles = torch.tensor([np.pi, -np.pi, 3 * np.pi / 2, -3 * np.pi / 2, 0.25, 7.0], dtype=torch.float64)
    angles.requires_grad_(True)
    wrapped = wrap_angle(angles)
    np.testing.assert_array_equal(wrapped.detach().numpy(), wrap_angle(angles.detach().numpy()))
    wrapped.sum().backward()
    assert torch.equal(angles.grad, torch.ones_like(angles))  # the identity almost everywhere
    assert wrap_angle(torch.zeros(2, dtype=torch.float32)).dtype == torch.float32


def test_frames_closed_forms_and_round_trip():
    pose = (10.0, -2.0, math.pi / 2)  # at (10, -2), facing +y
    np.testing.assert_allclose(
        to_frame(np.array([[10.0, 3.0], [12.0, -2.0]]), pose), [[5.0, 0.0], [0.0, -2.0]], atol=1e-12
    )
    points = np.random.default_rng(0).normal(size=(7, 2)) * 20
    np.testing.assert_allclose(from_frame(to_frame(points, pose), pose), points, atol=1e-12)
    poses = np.array([[10.0, 3.0, math.pi], [10.0, -2.0, -math.pi / 2]])
    np.testing.assert_allclose(
        poses_to_frame(poses, pose), [[5.0, 0.0, math.pi / 2], [0.0, 0.0, math.pi]], atol=1e-12
    )


def test_box_corners_are_counter_clockwise_from_front_left():
    corners = box_corners(np.array([1.0, 2.0, np.pi / 2, 4.0, 2.0]))
    # Heading +y: the front is at y = 4, the left side at x = 0.
    np.testing.assert_allclose(corners, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
    assert shapely.Polygon(corners).exterior.is_ccw


def test_boxes_overlap_touching_counts_and_separating_axis_is_found():
    a = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    assert boxes_overlap(a, [3.9, 0.0, 0.0, 4.0, 2.0])
    assert boxes_overlap(a, [4.0, 0.0, 0.0, 4.0, 2.0])  # touching
    assert not boxes_overlap(a, [4.1, 0.0, 0.0, 4.0, 2.0])
    # Only the turned box's own axis separates these two.
    assert not boxes_overlap(a, [2.9, 1.9, math.pi / 4, 2.0, 2.0])
    assert boxes_overlap(a, [4.5, 0.0, 0.0, 4.0, 2.0], margin=0.3)
    assert not boxes_overlap(a, [np.nan, 0.0, 0.0, 4.0, 2.0])
    # Agrees with shapely on random pairs.
    rng = np.random.default_rng(0)
    boxes = np.column_stack(
        [rng.uniform(-5, 5, (200, 2)), rng.uniform(-4, 4, 200), rng.uniform(0.5, 5, (200, 2))]
    )
    ours = boxes_overlap(boxes[:100], boxes[100:])
    polys = polygons_from_corners(box_corners(boxes))
    np.testing.assert_array_equal(ours, shapely.intersects(polys[:100], polys[100:]))


def test_points_in_polygon_and_boxes_with_and_without_boundary():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    points = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    assert points_in_polygon(points, square).tolist() == [True, True, False]
    assert points_in_polygon(points, square, boundary=False).tolist() == [True, False, False]
    assert contains_points(as_polygon(square), points).tolist() == [True, False, False]  # shapely is strict
    assert points_in_any(points, [square, square + [2.0, 0.0]]).tolist() == [True, True, True]
    inside = points_in_boxes(points, np.array([[1.0, 1.0, 0.0, 2.0, 2.0]]))
    assert inside.tolist() == [[True, True, False]]


def test_points_in_boxes_is_one_test_for_numpy_and_torch():
    # A 4 x 2 m box at (10, 5) turned 90 degrees: its length runs along y, y in [3, 7], x in [9, 11].
    box = np.array([[10.0, 5.0, math.pi / 2, 4.0, 2.0], [0.0, 0.0, 0.0, 1.0, 1.0]])
    points = np.array([[10.0, 6.9], [10.0, 7.2], [10.9, 5.0], [11.2, 5.0], [0.5, 0.5], [9.0, 3.0]])
    expected = [[True, False, True, False, False, True], [False, False, False, False, True, False]]
    assert points_in_boxes(points, box).tolist() == expected  # corners count (the last point)
    inside = points_in_boxes(
        torch.tensor(points, dtype=torch.float32), torch.tensor(box, dtype=torch.float32)
    )
    assert isinstance(inside, torch.Tensor) and inside.tolist() == expected
    from read_vla.field.targets import points_in_boxes as field_points_in_boxes

    assert field_points_in_boxes is points_in_boxes  # the field's masks use the same test


def test_rasterisation_rule_counts_cell_centres_on_the_boundary():
    triangle = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    centres = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="ij"), axis=-1)
    mask = cell_centres_in_polygons([triangle], centres)
    np.testing.assert_array_equal(mask, (centres.sum(-1) <= 4))


def test_as_polygon_repairs_a_bow_tie():
    polygon = as_polygon(np.array([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]]))
    assert polygon.is_valid and polygon.area == pytest.approx(2.0)
