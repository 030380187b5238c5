"""Baselines in closed form, and ``score_planners`` / ``eval_results.json`` on hand-made scenes."""

import json
import math

import numpy as np
import pytest
import torch

from read_vla.eval import (
    EvalScene,
    PlannerRun,
    constant_acceleration,
    constant_velocity,
    format_table,
    scene_from_row,
    score_planners,
    write_eval_results,
)
from read_vla.eval.run import baseline_runs

TIMES = 0.5 * (np.arange(8) + 1)


def test_constant_velocity_closed_form():
    plans = constant_velocity(torch.tensor([[10.0, 0.0], [3.0, 4.0], [0.0, 0.0]]))
    assert plans.shape == (3, 8, 3)
    np.testing.assert_allclose(plans[0, :, 0], 10 * TIMES)
    np.testing.assert_allclose(plans[1, :, :2], np.stack([3 * TIMES, 4 * TIMES], -1))
    assert plans[1, 0, 2].item() == pytest.approx(math.atan2(4, 3))
    assert torch.all(plans[2] == 0)


def test_constant_acceleration_stops_instead_of_reversing():
    velocity = torch.tensor([[10.0, 0.0], [10.0, 0.0], [0.0, 0.0]])
    acceleration = torch.tensor([[1.0, 0.0], [-5.0, 0.0], [-2.0, 0.0]])
    plans = constant_acceleration(velocity, acceleration)
    np.testing.assert_allclose(plans[0, :, 0], 10 * TIMES + 0.5 * TIMES**2)
    # Braking at 5 m/s^2 from 10 m/s stops after 2 s and 10 m.
    expected = np.where(TIMES < 2, 10 * TIMES - 2.5 * TIMES**2, 10.0)
    np.testing.assert_allclose(plans[1, :, 0], expected)
    assert torch.all(plans[2] == 0)
    with pytest.raises(ValueError, match="acceleration must have shape"):
        constant_acceleration(velocity, torch.zeros(3))


ROAD = np.array([[-10.0, -4.0], [150.0, -4.0], [150.0, 4.0], [-10.0, 4.0]])


def make_scene(token: str, speed: float, expert_speed: float, blocker_x: float | None) -> EvalScene:
    expert = np.stack([expert_speed * TIMES, np.zeros(8), np.zeros(8)], -1)
    boxes = np.zeros((0, 8, 5))
    if blocker_x is not None:
        boxes = np.tile(np.array([blocker_x, 0.0, 0.0, 4.5, 1.9]), (1, 8, 1))
    return EvalScene(
        token=token,
        trajectory=expert,
        velocity=np.array([speed, 0.0]),
        acceleration=np.zeros(2),
        command="go straight",
        agent_boxes=boxes,
        agent_valid=np.ones(boxes.shape[:2], dtype=bool),
        drivable_area=[ROAD],
    )


def test_score_planners_counts_and_rates(tmp_path):
    # Scene a: the ego drives 10 m/s toward a parked car at 30 m while the expert stops
    # short of it at 2 m/s; scene b: free road, the expert keeps 10 m/s.
    scenes = [make_scene("a", 10.0, 2.0, 30.0), make_scene("b", 10.0, 10.0, None)]
    offroad_plan = np.stack([s.trajectory for s in scenes]).copy()
    offroad_plan[:, :, 1] = 5.0  # both scenes driven 5 m to the left, off the 8 m road
    runs = [
        PlannerRun("left", offroad_plan),
        *baseline_runs(["constant_velocity", "expert"], scenes).values(),
    ]
    results = score_planners(runs, scenes, version=None).results()
    planners = results["planners"]
    assert list(results) == ["num_scenes", "planners"]  # no headline score: the scorers' means alone
    assert list(planners) == ["left", "constant_velocity", "expert"]
    assert list(planners["left"]) == ["num_scenes", "ade", "fde", "collision_rate", "offroad_rate"]
    cv = planners["constant_velocity"]
    assert cv["num_scenes"] == 2
    assert cv["collision_rate"] == 0.5 and cv["offroad_rate"] == 0.0
    # Scene a: CV is 8 (k + 1) * 0.5 m ahead of the expert at pose k; scene b: 0.
    assert cv["ade"] == pytest.approx(np.mean(8 * TIMES) / 2)
    assert cv["fde"] == pytest.approx(8 * 4.0 / 2)
    assert planners["expert"]["ade"] == 0.0 and planners["expert"]["collision_rate"] == 0.0
    assert planners["left"]["offroad_rate"] == 1.0 and planners["left"]["ade"] == pytest.approx(5.0)
    path = write_eval_results(results, tmp_path / "eval_results.json", split="test", step=7)
    data = json.loads(path.read_text())
    assert data["split"] == "test" and data["step"] == 7 and data["num_scenes"] == 2
    assert data["planners"]["constant_velocity"]["collision_rate"] == 0.5
    table = format_table(results)
    assert "| constant_velocity | 2 |" in table and "0.500" in table


def test_score_planners_rejects_wrong_shapes_nan_and_repeated_names():
    scenes = [make_scene("a", 10.0, 10.0, None)]
    with pytest.raises(
        ValueError, match=r"planner 'bad': expected trajectories of shape \(1, 8, 3\), got \(1, 4, 3\)"
    ):
        score_planners([PlannerRun("bad", np.zeros((1, 4, 3)))], scenes, version=None)
    with pytest.raises(ValueError, match="planner 'nan' produced NaN or Inf poses"):
        score_planners([PlannerRun("nan", np.full((1, 8, 3), np.nan))], scenes, version=None)
    twice = [PlannerRun("a", np.zeros((1, 8, 3))), PlannerRun("a", np.zeros((1, 8, 3)))]
    with pytest.raises(ValueError, match="planner names must be unique; repeated: a"):
        score_planners(twice, scenes, version=None)
    with pytest.raises(ValueError, match="score_planners needs at least one scene"):
        score_planners([], [], version=None)
    with pytest.raises(ValueError, match="version must be one of v1, v2, got 'v3'"):
        score_planners([], scenes, version="v3")


def test_offroad_without_map_is_not_judged():
    scene = make_scene("a", 10.0, 10.0, None)
    scene.drivable_area = []
    results = score_planners(
        list(baseline_runs(["constant_velocity"], [scene]).values()), [scene], version=None
    )
    results = results.results()
    entry = results["planners"]["constant_velocity"]
    assert math.isnan(entry["offroad_rate"]) and entry["offroad_rate_num_scenes"] == 0


def test_scene_from_row_drops_the_current_slice():
    boxes = np.zeros((1, 9, 5), dtype=np.float32)
    boxes[0, :, 0] = np.arange(9)
    row = {
        "token": "t",
        "trajectory": np.zeros((8, 3)),
        "ego_velocity": [1.0, 0.0],
        "ego_acceleration": [0.0, 0.0],
        "command": "turn left",
        "agents": {"boxes": boxes, "valid": np.ones((1, 9), bool), "type": ["vehicle"], "velocity": [[0, 0]]},
        "drivable_area": [ROAD.tolist()],
        "non_drivable": np.zeros((80, 64), bool),
    }
    scene = scene_from_row(row)
    assert scene.agent_boxes.shape == (1, 8, 5)
    np.testing.assert_array_equal(scene.agent_boxes[0, :, 0], np.arange(1, 9))
