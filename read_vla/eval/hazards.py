"""How often a world makes the expert avoid something: hazards near the constant-velocity path.

A planner can only gain from a risk field where driving on blindly would meet something. For
each scene, ``hazard_exposure`` rolls out the constant-velocity baseline (``p = v t``) and asks
whether the ego's footprint at any of the ``K`` poses comes within ``distance`` metres of

* an agent's box at the same slice (``agent``), or
* the edge of the drivable area, or leaves it (``edge``): the drivable polygons when the row
  has them, else the centres of its non-drivable raster cells.

The share of such scenes says how much room an ablation of the field has to show anything.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
import torch

from read_vla.field.grid import FieldGrid
from read_vla.geometry import as_polygon, box_corners, boxes_overlap

from .baselines import constant_velocity
from .evaluate import EvalScene
from .metrics import ego_boxes


def _edge_near(footprints: np.ndarray, scene: EvalScene, distance: float, grid: FieldGrid) -> bool:
    boxes = [shapely.Polygon(c) for c in box_corners(footprints)]
    if scene.drivable_area:
        area = shapely.union_all([as_polygon(np.asarray(p, dtype=np.float64)) for p in scene.drivable_area])
        edge = area.boundary
        return any((not area.contains(b)) or b.distance(edge) <= distance for b in boxes)
    if scene.non_drivable is None or not np.asarray(scene.non_drivable).any():
        return False
    centres = grid.cell_centers().numpy()[np.asarray(scene.non_drivable, dtype=bool)]
    cells = shapely.MultiPoint(centres)
    return any(b.distance(cells) <= distance for b in boxes)


def hazard_flags(scenes: Sequence[EvalScene], distance: float = 2.0) -> dict[str, np.ndarray]:
    """Per scene: ``agent``, ``edge`` and ``either`` (bool arrays), as the module docstring says."""
    if distance < 0:
        raise ValueError(f"distance must be >= 0, got {distance}")
    grid = FieldGrid()
    velocity = torch.from_numpy(np.stack([s.velocity for s in scenes]).astype(np.float64))
    plans = constant_velocity(velocity)  # (N, K, 3)
    footprints = ego_boxes(plans).numpy()  # (N, K, 5)
    agent = np.zeros(len(scenes), dtype=bool)
    edge = np.zeros(len(scenes), dtype=bool)
    for n, scene in enumerate(scenes):
        boxes = np.asarray(scene.agent_boxes, dtype=np.float64)  # (A, K, 5)
        if boxes.size:
            valid = np.asarray(scene.agent_valid, dtype=bool)
            near = boxes_overlap(footprints[n][None], boxes, margin=distance / 2.0)  # (A, K)
            agent[n] = bool((near & valid).any())
        edge[n] = _edge_near(footprints[n], scene, distance, grid)
    return {"agent": agent, "edge": edge, "either": agent | edge}


def hazard_exposure(scenes: Sequence[EvalScene], distance: float = 2.0) -> dict[str, float | int]:
    """Shares of ``scenes`` with an agent, a road edge, or either within ``distance`` m of the
    constant-velocity path (``hazard_flags``)."""
    flags = hazard_flags(scenes, distance)
    out: dict[str, float | int] = {"num_scenes": len(scenes), "distance": float(distance)}
    out.update(
        {name: float(values.mean()) if len(values) else float("nan") for name, values in flags.items()}
    )
    return out
