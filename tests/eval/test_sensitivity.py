"""Input sensitivity: shuffled images, flipped commands, risk-state spread; command following."""

from __future__ import annotations

import numpy as np
import pytest

from read_vla.eval.command_following import CommandScorer, command_following
from read_vla.eval.evaluate import EvalScene
from read_vla.eval.sensitivity import (
    command_flip,
    image_sensitivity,
    shuffled_image_indices,
    state_spread,
    turning_mask,
)


def _straight(speed: float, lateral: float = 0.0, heading: float = 0.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 9)
    return np.stack([speed * t, lateral * (t / 4.0) ** 2, heading * t / 4.0], axis=1)


def test_shuffled_images_never_come_from_the_scene_or_its_group():
    groups = ["a", "a", "a", "", "", "b", "b"]
    for seed in range(5):
        other = shuffled_image_indices(len(groups), groups, seed)
        for n, m in enumerate(other):
            assert m != n and (not groups[n] or groups[m] != groups[n])
    with pytest.raises(ValueError, match="two distinct images"):
        shuffled_image_indices(3, ["g", "g", "g"])


def test_image_sensitivity_of_a_planner_that_reads_its_image_and_one_that_does_not():
    experts = np.stack([_straight(v) for v in (2.0, 5.0, 8.0, 11.0)])
    # The image "holds" the expert: a reading planner copies it, plus a small error.
    reads = image_sensitivity(lambda scenes, images: experts[list(images)] + 0.1, experts)
    assert reads["ade_own_image"] == pytest.approx(np.hypot(0.1, 0.1))
    assert reads["ade_ratio"] > 10
    blind = image_sensitivity(lambda scenes, images: experts[list(scenes)] + 0.1, experts)
    assert blind["ade_ratio"] == pytest.approx(1.0)


def test_command_flip_measures_the_final_pose_gap():
    experts = np.stack([_straight(5.0), _straight(5.0, 6.0, 1.2)])  # the second one turns
    assert turning_mask(experts).tolist() == [False, True]

    def plan(scenes, commands):
        side = {"turn left": 3.0, "turn right": -3.0}
        return np.stack([_straight(5.0, side[c]) for c in commands])

    flip = command_flip(plan, experts)
    assert flip["num_turning"] == 1
    assert flip["final_gap"] == pytest.approx(6.0) and flip["lateral_gap_turning"] == pytest.approx(6.0)
    deaf = command_flip(lambda scenes, commands: experts[list(scenes)], experts)
    assert deaf["final_gap"] == 0.0


def test_state_spread():
    assert state_spread(np.ones((5, 3, 4))) == 0.0
    states = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert state_spread(states) == pytest.approx(1.0)


def _scene(token: str, trajectory: np.ndarray, command: str, group: str = "") -> EvalScene:
    return EvalScene(
        token=token,
        trajectory=trajectory,
        velocity=np.array([5.0, 0.0]),
        acceleration=np.zeros(2),
        command=command,
        agent_boxes=np.zeros((0, 8, 5)),
        agent_valid=np.zeros((0, 8), dtype=bool),
        group_id=group,
    )


def _group():
    experts = np.stack([_straight(5.0, 8.0, 1.5), _straight(5.0), _straight(5.0, -8.0, -1.5)])
    commands = ["turn left", "go straight", "turn right"]
    return experts, commands


def test_command_following_is_one_for_the_experts_and_chance_for_a_command_blind_plan():
    experts, commands = _group()
    groups = ["g"] * 3
    assert command_following(experts, experts, groups)["command_following"] == 1.0
    blind = np.repeat(experts[1:2], 3, axis=0)  # one plan for all three commands
    result = command_following(blind, experts, groups)
    assert result["command_following"] == pytest.approx(1 / 3)
    assert result["command_following_chance"] == pytest.approx(1 / 3)
    assert result["num_groups"] == 1 and result["num_members"] == 3
    swapped = experts[[2, 1, 0]]  # left and right exchanged
    assert command_following(swapped, experts, groups)["command_following"] == pytest.approx(1 / 3)
    assert np.isnan(command_following(experts, experts, ["", "", ""])["command_following"])


def test_command_scorer_splits_by_command_and_turning():
    experts, commands = _group()
    scenes = [_scene(str(i), experts[i], commands[i], "g") for i in range(3)]
    scenes.append(_scene("solo", _straight(9.0), "go straight"))
    plans = np.stack([s.trajectory for s in scenes]) + np.array([1.0, 0.0, 0.0])  # 1 m ahead everywhere
    per_scene = CommandScorer()(plans, scenes)
    assert np.isnan(per_scene["ade_turning"]).tolist() == [False, True, False, True]
    assert np.nanmean(per_scene["ade_turning"]) == pytest.approx(1.0)
    assert np.isnan(per_scene["ade_turn_left"]).tolist() == [False, True, True, True]
    assert np.isnan(per_scene["ade_go_straight"]).tolist() == [True, False, True, False]
    assert per_scene["command_following"][:3].tolist() == [1.0, 1.0, 1.0]
    assert np.isnan(per_scene["command_following"][3])


def test_the_final_lateral_error_is_the_offset_across_the_experts_final_heading():
    experts, commands = _group()
    scenes = [_scene(str(i), experts[i], commands[i], "g") for i in range(3)]
    scenes.append(_scene("solo", _straight(9.0), "go straight"))
    plans = np.stack([s.trajectory for s in scenes]).copy()
    heading = plans[:, -1, 2]
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)  # (N, 2) left of the final heading
    along = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    plans[:, -1, :2] += 0.7 * normal - 2.0 * along  # 0.7 m beside the road, 2 m short of the end
    per_scene = CommandScorer()(plans, scenes)
    np.testing.assert_allclose(per_scene["fde_lateral"], 0.7)
    np.testing.assert_allclose(np.nanmean(per_scene["fde_turning"]), np.hypot(0.7, 2.0))
    assert np.isnan(per_scene["fde_lateral_turning"]).tolist() == [False, True, False, True]
