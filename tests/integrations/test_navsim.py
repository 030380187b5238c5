"""The NAVSIM bridge without NAVSIM: submission layout, the safe reader, conversions, the agent."""

from __future__ import annotations

import dataclasses
import pickle
import sys
import types

import numpy as np
import pytest

from read_vla.integrations import navsim
from read_vla.integrations.navsim import (
    SubmissionError,
    command_from_one_hot,
    planner_inputs,
    read_submission,
    write_submission,
)


def _poses(offset: float = 0.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 9)
    return np.stack([5.0 * t + offset, 0.1 * t, np.zeros(8)], axis=-1)


@pytest.fixture
def fake_navsim(monkeypatch):
    """Stand-ins for the NAVSIM and nuPlan classes a submission names, registered as modules."""

    @dataclasses.dataclass
    class TrajectorySampling:
        num_poses: int | None = None
        time_horizon: float | None = None
        interval_length: float | None = None

        def __post_init__(self):
            if self.num_poses and self.interval_length and not self.time_horizon:
                self.time_horizon = self.num_poses * self.interval_length

    @dataclasses.dataclass
    class Trajectory:
        poses: np.ndarray
        trajectory_sampling: TrajectorySampling = dataclasses.field(
            default_factory=lambda: TrajectorySampling(8, 4.0, 0.5)
        )

    @dataclasses.dataclass
    class SensorConfig:
        cam_f0: object
        cam_l0: object
        cam_l1: object
        cam_l2: object
        cam_r0: object
        cam_r1: object
        cam_r2: object
        cam_b0: object
        lidar_pc: object

    class AbstractAgent:
        def __init__(self, trajectory_sampling, requires_scene: bool = False):
            self._trajectory_sampling = trajectory_sampling
            self.requires_scene = requires_scene

    modules = {}
    for name in (
        "navsim",
        "navsim.common",
        "navsim.common.dataclasses",
        "navsim.agents",
        "navsim.agents.abstract_agent",
        "nuplan",
        "nuplan.planning",
        "nuplan.planning.simulation",
        "nuplan.planning.simulation.trajectory",
        "nuplan.planning.simulation.trajectory.trajectory_sampling",
    ):
        modules[name] = types.ModuleType(name)
        monkeypatch.setitem(sys.modules, name, modules[name])
    for cls, module in (
        (Trajectory, "navsim.common.dataclasses"),
        (SensorConfig, "navsim.common.dataclasses"),
        (AbstractAgent, "navsim.agents.abstract_agent"),
        (TrajectorySampling, "nuplan.planning.simulation.trajectory.trajectory_sampling"),
    ):
        cls.__module__ = module
        cls.__qualname__ = cls.__name__
        setattr(modules[module], cls.__name__, cls)
    monkeypatch.setattr(navsim, "_AGENT_CLASS", None)
    return types.SimpleNamespace(
        Trajectory=Trajectory, TrajectorySampling=TrajectorySampling, SensorConfig=SensorConfig
    )


def test_written_submission_loads_in_navsim_as_its_own_classes(tmp_path, fake_navsim):
    path = write_submission(
        tmp_path / "submission.pkl", {"tok-a": _poses(), "tok-b": _poses(1.0)}, team_name="us", email="a@b.c"
    )
    # NAVSIM's evaluator does a plain pickle.load: the file must name its classes.
    data = pickle.loads(path.read_bytes())
    assert set(data) == {"team_name", "authors", "email", "institution", "country / region", "predictions"}
    assert data["team_name"] == "us" and data["email"] == "a@b.c"
    assert len(data["predictions"]) == 1
    trajectory = data["predictions"][0]["tok-b"]
    assert isinstance(trajectory, fake_navsim.Trajectory)
    assert trajectory.poses.dtype == np.float32 and trajectory.poses.shape == (8, 3)
    np.testing.assert_allclose(trajectory.poses, _poses(1.0), rtol=1e-6)
    sampling = trajectory.trajectory_sampling
    assert isinstance(sampling, fake_navsim.TrajectorySampling)
    assert (sampling.num_poses, sampling.time_horizon, sampling.interval_length) == (8, 4.0, 0.5)


def test_two_stage_layout_and_round_trip(tmp_path):
    path = write_submission(tmp_path / "s.pkl", {"t": _poses()}, two_stage=True)
    submission = read_submission(path)
    assert set(submission.predictions) == {"first_stage_predictions", "second_stage_predictions"}
    np.testing.assert_allclose(submission.trajectories()["t"], _poses(), rtol=1e-6)
    moved = submission.replaced({"t": _poses(3.0)})
    again = read_submission(write_submission(tmp_path / "r.pkl", moved))
    assert set(again.predictions) == set(submission.predictions)
    np.testing.assert_allclose(again.trajectories()["t"], _poses(3.0), rtol=1e-6)
    with pytest.raises(FileExistsError, match="exists; pass overwrite=True"):
        write_submission(path, {"t": _poses()})


def test_reads_a_submission_that_navsim_pickled(tmp_path, fake_navsim):
    sampling = fake_navsim.TrajectorySampling(8, 4.0, 0.5)
    data = {
        "team_name": "x",
        "predictions": [{"tok": fake_navsim.Trajectory(_poses().astype(np.float32), sampling)}],
    }
    path = tmp_path / "navsim.pkl"
    path.write_bytes(pickle.dumps(data))
    submission = read_submission(path)
    assert submission.metadata == {"team_name": "x"}
    np.testing.assert_allclose(submission.trajectories()["tok"], _poses(), rtol=1e-6)


class _Payload:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_the_reader_runs_no_code_from_the_file(tmp_path, capsys):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"predictions": [{"t": _Payload()}]}))
    with pytest.raises(SubmissionError, match=r"references builtins\.print"):
        read_submission(path)
    assert "must never run" not in capsys.readouterr().out
    objects = tmp_path / "objects.pkl"
    objects.write_bytes(pickle.dumps({"predictions": [{"t": np.array([object()] * 3)}]}))
    with pytest.raises(SubmissionError, match="not a NAVSIM submission"):
        read_submission(objects)


@pytest.mark.parametrize(
    "content, message",
    [
        ([1, 2], "a NAVSIM submission is a dict"),
        ({"team_name": "x"}, "no 'predictions'"),
        ({"predictions": [{"t": np.zeros((6, 3))}]}, r"expected 8 poses .* got shape \(6, 3\)"),
        ({"predictions": [{"t": np.full((8, 3), np.nan)}]}, "NaN or Inf"),
        ({"predictions": "nope"}, "must be a list"),
    ],
)
def test_bad_submissions_name_file_and_entry(tmp_path, content, message):
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(content))
    with pytest.raises(SubmissionError, match=message):
        read_submission(path)
    (tmp_path / "text.pkl").write_text("not a pickle")
    with pytest.raises(SubmissionError, match="text.pkl: not a NAVSIM submission pickle"):
        read_submission(tmp_path / "text.pkl")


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
