"""A top-down raster of a scene row: the field's targets drawn as an image.

The raster covers the field grid (``x`` in [0, 80) m up the image, ``y`` in [-32, 32) m from
the image's right edge to its left, as a map seen from above with the ego driving up). It
draws the drivable area grey on green, the red light's stop zone magenta, the agents'
current boxes red and the ego blue, so the non-drivable mask and the agents' positions at
``t = 0`` are literally in the pixels. It is the plumbing check of the image path (a model
that cannot learn the field from this image has a defect, not a hard input) and a stand-in
for a BEV camera when a user wants to separate perception from planning.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from read_vla.conventions import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH
from read_vla.data.schema import red_lights_at
from read_vla.field import FieldGrid
from read_vla.geometry import box_corners

NON_DRIVABLE = (60, 140, 60)
DRIVABLE = (128, 128, 128)
RED_LIGHT_ZONE = (200, 0, 200)
AGENT = (220, 30, 30)
EGO = (30, 60, 220)
PIXELS_PER_METRE_RANGE = (0.5, 10.0)  # resolutions the raster accepts


def top_down_size(grid: FieldGrid, pixels_per_metre: float) -> tuple[int, int]:
    """``(width, height)`` in pixels of the raster of ``grid`` at ``pixels_per_metre``."""
    return (
        round((grid.y_max - grid.y_min) * pixels_per_metre),
        round((grid.x_max - grid.x_min) * pixels_per_metre),
    )


def _to_pixels(points: np.ndarray, grid: FieldGrid, pixels_per_metre: float) -> list[float]:
    """``(N, 2)`` ego-frame ``(x, y)`` -> a flat PIL point list ``u0, v0, u1, v1, ...``."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    u = (grid.y_max - points[:, 1]) * pixels_per_metre  # y left -> columns from the left edge
    v = (grid.x_max - points[:, 0]) * pixels_per_metre  # x forward -> rows from the top edge
    # PIL puts pixel centres on integer coordinates; ours are at +0.5.
    return np.stack([u - 0.5, v - 0.5], axis=1).ravel().tolist()


def render_top_down(row: dict, grid: FieldGrid | None = None, pixels_per_metre: float = 2.5) -> Image.Image:
    """The top-down raster of a schema row (``read_vla.data.schema``), a PIL RGB image.

    Args:
        row: a scene row with ``drivable_area`` (ego-frame polygons), ``red_lights`` and
            ``agents`` (``boxes`` ``(N, T + 1, 5)`` with slice 0 at ``t = 0``, ``valid``).
        grid: the area drawn; the field grid by default.
        pixels_per_metre: resolution (2.5 gives 160 x 200 pixels for the 64 x 80 m grid).

    Returns:
        The image, ``top_down_size(grid, pixels_per_metre)`` pixels.
    """
    grid = grid or FieldGrid()
    low, high = PIXELS_PER_METRE_RANGE
    if not low <= pixels_per_metre <= high:
        raise ValueError(f"pixels_per_metre must lie in [{low:g}, {high:g}], got {pixels_per_metre}")
    image = Image.new("RGB", top_down_size(grid, pixels_per_metre), NON_DRIVABLE)
    draw = ImageDraw.Draw(image)
    for polygon in row.get("drivable_area") or []:
        if len(polygon) >= 3:
            draw.polygon(_to_pixels(polygon, grid, pixels_per_metre), fill=DRIVABLE)
    for zone in red_lights_at(row, 0):  # the lights of the current frame
        if len(zone) >= 3:
            draw.polygon(_to_pixels(zone, grid, pixels_per_metre), fill=RED_LIGHT_ZONE)
    agents = row.get("agents") or {}
    boxes = np.asarray(agents.get("boxes", np.zeros((0, 1, 5))), dtype=np.float64)
    if boxes.size:
        valid = np.asarray(agents.get("valid", np.ones(boxes.shape[:2], dtype=bool)), dtype=bool)
        for corners in box_corners(boxes[valid[:, 0], 0]):
            draw.polygon(_to_pixels(corners, grid, pixels_per_metre), fill=AGENT)
    ego = np.array([[EGO_REAR_TO_CENTER, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH]])
    draw.polygon(_to_pixels(box_corners(ego)[0], grid, pixels_per_metre), fill=EGO)
    return image
