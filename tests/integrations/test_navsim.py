"""The NAVSIM bridge without NAVSIM: conversions and the agent (its file format: tests/eval/test_submission.py)."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from read_vla.integrations import navsim
from read_vla.integrations.navsim import command_from_one_hot, planner_inputs


def _poses(offset: float = 0.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 9)
    return np.stack([5.0 * t + offset, 0.1 * t, np.zeros(8)], axis=-1)


def test_command_from_navsim_one_hot():
    assert command_from_one_hot([1, 0, 0, 0]) == "turn left"
    assert command_from_one_hot(np.array([0, 1, 0, 0])) == "go straight"
    assert command_from_one_hot([0, 0, 1, 0]) == "turn right"
    assert command_from_one_hot([0, 0, 0, 1]) == "unknown"
    assert command_from_one_hot([0, 0, 0, 0]) == "unknown"
    with pytest.raises(ValueError, match="one-hot vector of 4"):
        command_from_one_hot([0, 1, 0])


def _agent_input(image):
    status = types.SimpleNamespace(
        ego_pose=np.zeros(3),
        ego_velocity=np.array([6.0, 0.5], np.float32),
        ego_acceleration=np.array([-0.5, 0.0], np.float32),
        driving_command=np.array([0, 0, 1, 0]),
    )
    old = types.SimpleNamespace(
        **{**vars(status), "ego_velocity": np.array([1.0, 0.0]), "driving_command": [1, 0, 0, 0]}
    )
    cameras = types.SimpleNamespace(cam_f0=types.SimpleNamespace(image=image))
    return types.SimpleNamespace(ego_statuses=[old, status], cameras=[None, cameras], lidars=[])


def test_planner_inputs_take_the_current_frame():
    image = np.zeros((48, 64, 3), np.uint8)
    inputs = planner_inputs(_agent_input(image))
    assert inputs["command"] == "turn right"
    np.testing.assert_allclose(inputs["velocity"], [6.0, 0.5])
    np.testing.assert_allclose(inputs["acceleration"], [-0.5, 0.0])
    assert inputs["image"].shape == (48, 64, 3)
    with pytest.raises(ValueError, match="must ask for cam_f0"):
        planner_inputs(_agent_input(None))


def test_agent_needs_navsim_with_a_clear_message(monkeypatch):
    monkeypatch.setattr(navsim, "_AGENT_CLASS", None)
    monkeypatch.setitem(sys.modules, "navsim", None)  # import navsim -> ImportError
    with pytest.raises(ImportError, match="needs the NAVSIM devkit"):
        navsim.ReadVLAAgent  # noqa: B018


def test_agent_plans_through_the_planner(fake_navsim, monkeypatch):
    seen = {}

    class FakePlan:
        def __init__(self, trajectory):
            import torch

            self.trajectory = torch.as_tensor(trajectory, dtype=torch.float32)

    class FakePlanner:
        def plan(self, image, command, velocity, acceleration, refine=False):
            seen.update(command=command, velocity=velocity, refine=refine, shape=image.shape)
            return FakePlan(_poses())

    agent = navsim.ReadVLAAgent(checkpoint="unused", refine=True)
    assert agent.name() == "ReadVLAAgent"
    config = agent.get_sensor_config()
    assert config.cam_f0 is True and config.lidar_pc is False and config.cam_b0 is False
    agent._planner = FakePlanner()
    trajectory = agent.compute_trajectory(_agent_input(np.zeros((48, 64, 3), np.uint8)))
    assert isinstance(trajectory, fake_navsim.Trajectory)
    assert trajectory.poses.dtype == np.float32 and trajectory.poses.shape == (8, 3)
    assert seen["command"] == "turn right" and seen["refine"] is True and seen["shape"] == (48, 64, 3)
    with pytest.raises(ValueError, match="plans 8 poses at 0.5 s"):
        navsim.ReadVLAAgent(
            checkpoint="unused", trajectory_sampling=fake_navsim.TrajectorySampling(10, 5.0, 0.5)
        )
