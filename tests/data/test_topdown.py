"""The top-down raster (``SyntheticConfig(image="bev")``): what it draws, where, and the rows it leaves alone."""

from __future__ import annotations

import numpy as np
import pytest

from read_vla.data.synthetic import SyntheticConfig, make_scene_group
from read_vla.data.synthetic.topdown import (
    AGENT,
    DRIVABLE,
    EGO,
    NON_DRIVABLE,
    RED_LIGHT_ZONE,
    render_top_down,
    top_down_size,
)
from read_vla.field.grid import FieldGrid

PPM = 2.5  # pixels per metre


def _pixel(image, x: float, y: float) -> tuple[int, int, int]:
    """The colour at ego-frame point ``(x, y)`` of a raster of the default grid."""
    u = int((32.0 - y) * PPM)
    v = int((80.0 - x) * PPM)
    return tuple(int(c) for c in np.asarray(image)[v, u])


def _rectangle(x0, x1, y0, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float32)


@pytest.fixture(scope="module")
def hand_made():
    boxes = np.zeros((1, 9, 5), dtype=np.float32)
    boxes[0, 0] = (30.0, 8.0, 0.0, 4.0, 2.0)  # now: 30 m ahead, 8 m to the left
    boxes[0, 1:] = (60.0, -20.0, 0.0, 4.0, 2.0)  # later slices are not drawn
    row = {
        "drivable_area": [_rectangle(-5.0, 85.0, -4.0, 12.0)],
        "red_lights": [_rectangle(50.0, 53.0, -4.0, 0.0)],
        "agents": {"boxes": boxes, "valid": np.ones((1, 9), dtype=bool)},
    }
    return render_top_down(row, FieldGrid(), PPM)


def test_size_covers_the_field_grid():
    assert top_down_size(FieldGrid(), PPM) == (160, 200)
    assert top_down_size(FieldGrid(), 1.0) == (64, 80)


def test_drivable_area_is_grey_and_the_rest_green(hand_made):
    assert _pixel(hand_made, 20.0, 10.0) == DRIVABLE
    assert _pixel(hand_made, 20.0, 14.0) == NON_DRIVABLE  # beyond the road's left edge
    assert _pixel(hand_made, 20.0, -6.0) == NON_DRIVABLE  # beyond its right edge


def test_left_is_left_and_ahead_is_up(hand_made):
    # The road spans y in [-4, 12): more of it lies left of the ego, i.e. towards column 0.
    columns = (np.asarray(hand_made)[100] == DRIVABLE).all(axis=1).nonzero()[0]
    assert columns.min() == pytest.approx((32 - 12) * PPM, abs=1)
    assert columns.max() == pytest.approx((32 + 4) * PPM - 1, abs=1)


def test_agents_now_red_ego_blue_red_light_magenta(hand_made):
    assert _pixel(hand_made, 30.0, 8.0) == AGENT
    assert _pixel(hand_made, 60.0, -20.0) == NON_DRIVABLE  # a future box is not drawn
    assert _pixel(hand_made, 1.5, 0.0) == EGO  # rear axle to centre 1.46 m
    assert _pixel(hand_made, 51.5, -2.0) == RED_LIGHT_ZONE


def test_bev_scene_keeps_the_row_and_draws_its_mask():
    camera = make_scene_group(7, SyntheticConfig())
    bev = make_scene_group(7, SyntheticConfig(image="bev"))
    assert len(camera) == len(bev)
    for a, b in zip(camera, bev):
        np.testing.assert_array_equal(a["trajectory"], b["trajectory"])
        np.testing.assert_array_equal(a["non_drivable"], b["non_drivable"])
    image = np.asarray(bev[0]["image"])
    assert image.shape == (200, 160, 3)
    # Cell (i, j) has centre (0.5 + i, -31.5 + j): its pixel is green exactly where the mask says
    # non-drivable, except where an agent, the ego or a red-light zone is drawn over the road.
    mask = bev[0]["non_drivable"]
    i, j = np.meshgrid(np.arange(80), np.arange(64), indexing="ij")
    colours = image[((79.5 - i) * PPM).astype(int), ((31.5 - (-31.5 + j)) * PPM).astype(int)]
    green = (colours == NON_DRIVABLE).all(axis=-1)
    assert (green == mask).mean() > 0.98


def test_bad_image_kind_and_resolution_are_rejected():
    with pytest.raises(
        ValueError, match=r"SyntheticConfig.image must be one of \('camera', 'bev'\), got 'lidar'"
    ):
        SyntheticConfig(image="lidar")
    with pytest.raises(ValueError, match=r"SyntheticConfig.bev_pixels_per_metre must lie in \[0.5, 10\]"):
        SyntheticConfig(bev_pixels_per_metre=0.1)


def test_render_rejects_a_resolution_outside_its_range():
    with pytest.raises(ValueError, match=r"pixels_per_metre must lie in \[0.5, 10\], got 20"):
        render_top_down({"drivable_area": []}, FieldGrid(), 20)
