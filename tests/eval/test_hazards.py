"""Hazards near the constant-velocity path: closed-form scenes."""

from __future__ import annotations

import numpy as np
import pytest

from read_vla.eval.evaluate import EvalScene
from read_vla.eval.hazards import hazard_exposure, hazard_flags
from read_vla.eval.metrics import NAVSIM_EGO

K = 8
SPEED = 5.0  # m/s: the ego's front reaches 5 * 4 + overhang metres


def _scene(agents=(), drivable=None, raster=None) -> EvalScene:
    boxes = np.asarray([[box] * K for box in agents], dtype=np.float64).reshape(len(agents), K, 5)
    wide = [np.array([[-50.0, -50.0], [150.0, -50.0], [150.0, 50.0], [-50.0, 50.0]])]
    return EvalScene(
        token="t",
        trajectory=np.zeros((K, 3)),
        velocity=np.array([SPEED, 0.0]),
        acceleration=np.zeros(2),
        command="go straight",
        agent_boxes=boxes,
        agent_valid=np.ones(boxes.shape[:2], dtype=bool),
        drivable_area=wide if drivable is None and raster is None else (drivable or []),
        non_drivable=raster,
    )


def _side_gap_box(gap: float) -> list[float]:
    """A parked 4 x 2 m car beside the path, ``gap`` metres from the ego's left side."""
    y = NAVSIM_EGO.width / 2 + gap + 1.0
    return [10.0, y, 0.0, 4.0, 2.0]


def test_agents_count_within_the_distance_only():
    scenes = [
        _scene([[12.0, 0.0, 0.0, 4.5, 2.0]]),  # on the path
        _scene([_side_gap_box(1.5)]),  # 1.5 m beside it
        _scene([_side_gap_box(2.5)]),  # 2.5 m beside it
        _scene([[60.0, 0.0, 0.0, 4.5, 2.0]]),  # ahead of where the ego gets in 4 s
        _scene(),
    ]
    flags = hazard_flags(scenes, distance=2.0)
    assert flags["agent"].tolist() == [True, True, False, False, False]
    assert not flags["edge"].any()
    assert hazard_flags(scenes, distance=3.0)["agent"].tolist() == [True, True, True, False, False]
    summary = hazard_exposure(scenes)
    assert summary == {"num_scenes": 5, "distance": 2.0, "agent": 0.4, "edge": 0.0, "either": 0.4}


def test_road_edges_from_polygons_and_from_the_raster():
    def corridor(half_width):
        return [
            np.array([[-10.0, -half_width], [100.0, -half_width], [100.0, half_width], [-10.0, half_width]])
        ]

    # The ego is 2.3 m wide (NAVSIM's): a 9 m corridor leaves 3.35 m a side, a 6 m one 1.85 m.
    scenes = [_scene(drivable=corridor(4.5)), _scene(drivable=corridor(3.0))]
    assert hazard_flags(scenes)["edge"].tolist() == [False, True]
    # a short road: the constant-velocity path drives off its end
    short = [np.array([[-10.0, -10.0], [12.0, -10.0], [12.0, 10.0], [-10.0, 10.0]])]
    assert hazard_flags([_scene(drivable=short)])["edge"].tolist() == [True]
    # no polygons: non-drivable cells of the raster (cell centres at y = -31.5 + j)
    raster = np.zeros((80, 64), dtype=bool)
    raster[:, 36:] = True  # y >= 4.5: 3.35 m from the ego's side
    assert hazard_flags([_scene(raster=raster)])["edge"].tolist() == [False]
    raster[:, 34:] = True  # y >= 2.5: 1.35 m
    assert hazard_flags([_scene(raster=raster)])["edge"].tolist() == [True]
    with pytest.raises(ValueError, match="distance must be >= 0, got -1"):
        hazard_flags(scenes, distance=-1)
