"""Geometry of the synthetic world: the expert stays on the road and off every agent; the camera
projects where the pinhole model says."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from read_vla.data.synthetic import CameraConfig, PinholeCamera, make_scene
from read_vla.data.synthetic.paths import Path, boxes_overlap, rasterize_polygons_fast
from read_vla.data.synthetic.render import Renderer, Solid, View
from read_vla.field.grid import FieldGrid
from read_vla.field.targets import points_in_boxes, points_in_polygon, rasterize_polygons

EGO_LENGTH, EGO_WIDTH, EGO_REAR_TO_CENTER = 5.176, 2.297, 1.461
NUM_SEEDS = 40


@pytest.fixture(scope="module")
def scenes():
    return [make_scene(seed) for seed in range(100, 100 + NUM_SEEDS)]


def _ego_boxes(row) -> torch.Tensor:
    """``(9, 5)`` ego boxes at t = 0 and the 8 poses."""
    poses = np.concatenate([np.zeros((1, 3)), np.asarray(row["trajectory"], dtype=np.float64)])
    centre = poses[:, :2] + EGO_REAR_TO_CENTER * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1)
    size = np.tile([EGO_LENGTH, EGO_WIDTH], (len(poses), 1))
    return torch.as_tensor(np.concatenate([centre, poses[:, 2:3], size], axis=1))


def _outline(box: torch.Tensor, spacing: float = 0.2) -> torch.Tensor:
    """Points every ``spacing`` metres along the boundary of one box ``(5,)``."""
    x, y, heading, length, width = box.tolist()
    u = np.arange(-0.5, 0.5 + 1e-9, spacing / max(length, width))
    local = np.concatenate(
        [
            np.stack([u * length, np.full_like(u, width / 2)], 1),
            np.stack([u * length, np.full_like(u, -width / 2)], 1),
            np.stack([np.full_like(u, length / 2), u * width], 1),
            np.stack([np.full_like(u, -length / 2), u * width], 1),
        ]
    )
    c, s = math.cos(heading), math.sin(heading)
    return torch.as_tensor(
        np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], 1)
    )


def test_expert_stays_on_drivable_cells_and_polygons(scenes):
    grid = FieldGrid()
    for row in scenes:
        poses = torch.as_tensor(np.concatenate([np.zeros((1, 3)), row["trajectory"]]), dtype=torch.float32)
        cells = grid.world_to_cell(poses[:, :2])
        inside = grid.contains(poses[:, :2])
        non_drivable = torch.as_tensor(row["non_drivable"])
        assert not non_drivable[cells[inside, 0], cells[inside, 1]].any(), row["token"]
        # Every point of the ego's outline, at every pose, lies in some drivable polygon.
        drivable = [torch.as_tensor(np.asarray(p, dtype=np.float64)) for p in row["drivable_area"]]
        for box in _ego_boxes(row):
            outline = _outline(box)
            covered = torch.zeros(len(outline), dtype=torch.bool)
            for polygon in drivable:
                covered |= points_in_polygon(outline, polygon)
            assert covered.all(), (row["token"], outline[~covered][:3])


def test_expert_never_overlaps_an_agent(scenes):
    checked = 0
    for row in scenes:
        agents = torch.as_tensor(np.asarray(row["agents"]["boxes"], dtype=np.float64))  # (A, 9, 5)
        valid = torch.as_tensor(np.asarray(row["agents"]["valid"]))
        ego = _ego_boxes(row)
        for k in range(9):
            live = agents[valid[:, k], k]
            if not len(live):
                continue
            ego_points = _outline(ego[k])
            assert not points_in_boxes(ego_points, live).any(), (row["token"], k)
            for box in live:
                assert not points_in_boxes(_outline(box), ego[k : k + 1]).any(), (row["token"], k)
            checked += 1
    assert checked > 100


def test_agents_never_overlap_each_other(scenes):
    for row in scenes:
        boxes = np.asarray(row["agents"]["boxes"], dtype=np.float64)
        if len(boxes) < 2:
            continue
        clash = boxes_overlap(boxes[:, None], boxes[None, :]).any(axis=-1)
        np.fill_diagonal(clash, False)
        assert not clash.any(), row["token"]


def test_fast_raster_matches_the_reference():
    grid = FieldGrid()
    rng = np.random.default_rng(0)
    polygons = [rng.uniform([-10, -40], [90, 40], size=(7, 2)) for _ in range(3)]
    arc = Path.build((-5.0, -3.0, 0.3), [(30.0, 0.0), (40.0, 1 / 25.0)])
    polygons.append(np.concatenate([arc.offset(-2.0).points, arc.offset(2.0).points[::-1]]))
    expected = rasterize_polygons([torch.as_tensor(p) for p in polygons], grid).numpy()
    np.testing.assert_array_equal(rasterize_polygons_fast(polygons, grid), expected)


def test_path_arcs_are_exact():
    radius = 30.0
    path = Path.build((0.0, 0.0, 0.0), [(radius * math.pi / 2, 1.0 / radius)])
    end, heading = path.at(np.array([path.length]))
    np.testing.assert_allclose(end[0], [radius, radius], atol=1e-9)
    assert heading[0] == pytest.approx(math.pi / 2)
    mid, _ = path.at(np.array([path.length / 2]))
    assert np.hypot(mid[0, 0], mid[0, 1] - radius) == pytest.approx(radius, abs=5e-3)  # chord error bound
    # Heading change over chord length: the chord of a 2 degree step is 5e-5 shorter than its arc.
    assert path.curvature(np.array([10.0]))[0] == pytest.approx(1.0 / radius, rel=1e-4)


def test_camera_projection_closed_form():
    config = CameraConfig(
        width=256, height=128, horizontal_fov_deg=90.0, mount_x=1.8, mount_height=1.5, pitch_deg=0.0
    )
    camera = PinholeCamera(config)
    assert camera.focal == pytest.approx(128.0)
    points = np.array(
        [
            [11.8, 0.0, 1.5],  # on the optical axis
            [11.8, 10.0, 1.5],  # 45 degrees to the left: the image's left edge
            [11.8, -5.0, 1.5 - 2.5],  # right and below
        ]
    )
    uv, depth = camera.project(points)
    np.testing.assert_allclose(depth, [10.0, 10.0, 10.0])
    np.testing.assert_allclose(uv, [[128.0, 64.0], [0.0, 64.0], [128.0 + 64.0, 64.0 + 32.0]], atol=1e-9)
    # Pitched down by theta: the horizon rises by f tan(theta); a ground point follows the formula.
    pitched = PinholeCamera(CameraConfig(pitch_deg=5.0, mount_x=1.8, mount_height=1.5))
    theta = math.radians(5.0)
    assert pitched.horizon_row() == pytest.approx(64.0 - 128.0 * math.tan(theta))
    dx, dz = 20.0, -1.5
    depth = dx * math.cos(theta) - dz * math.sin(theta)
    v = 64.0 - 128.0 * (dx * math.sin(theta) + dz * math.cos(theta)) / depth
    uv, _ = pitched.project(np.array([[1.8 + dx, 0.0, 0.0]]))
    assert uv[0, 1] == pytest.approx(v)


def test_rendered_box_lands_at_its_projected_pixel():
    config = CameraConfig(width=128, height=64, horizontal_fov_deg=90.0, pitch_deg=0.0)
    view = View(sky_zenith=(0, 0, 255), sky_horizon=(0, 0, 255), ground=(0, 255, 0), ambient=1.0)
    # A red box standing 15 m ahead and 3 m to the left, from 0.5 to 2.5 m high.
    view.objects = [[Solid((15.0, 3.0, 0.0, 2.0, 2.0), 0.5, 2.5, (255, 0, 0))]]
    image = np.asarray(Renderer(config).render(view))
    camera = PinholeCamera(config)
    uv, _ = camera.project(np.array([[14.0, 3.0, 1.5]]))  # centre of the face turned to the camera
    u, v = uv[0]
    assert tuple(image[int(v), int(u)]) == (255, 0, 0)
    # The face spans 2 m at 12.2 m depth: f * 2 / 12.2 = 10.5 px; beyond it (and the sliver of
    # the box's right side, 1.5 px) is background.
    half = 64.0 * 1.0 / (14.0 - config.mount_x)
    assert tuple(image[int(v), int(u + half + 3)]) in {(0, 0, 255), (0, 255, 0)}
    assert tuple(image[int(v), int(u - half - 2)]) in {(0, 0, 255), (0, 255, 0)}
    assert tuple(image[int(v - half - 2), int(u)]) == (0, 0, 255)
    assert tuple(image[config.height - 1, 5]) == (0, 255, 0)  # ground below the horizon
