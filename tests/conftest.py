"""Settings shared by the whole suite."""

from __future__ import annotations

import dataclasses
import sys
import types

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    """Run on one intra-op thread: test tensors are small, and two OpenMP threads spin
    against any other process on a 2-core machine (measured: 7x slower under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def scene_data(tmp_path_factory):
    """A synthetic scene dataset whose test split has at least 3 scenes (the CLI tests' data)."""
    from read_vla.data.builders import build_synthetic

    root = tmp_path_factory.mktemp("scenes") / "data"
    report = build_synthetic(root, 10, val_fraction=0.2, test_fraction=0.3, progress=False)
    assert report.split_sizes["test"] >= 3
    return root


@pytest.fixture(scope="session")
def tiny_base(tmp_path_factory):
    """Directory of a tiny random Qwen3-VL checkpoint, built once and shared by every test."""
    from read_vla.testing import make_tiny_base

    return make_tiny_base(tmp_path_factory.mktemp("base") / "tiny-qwen3-vl")


@pytest.fixture(scope="session")
def tiny_planner(tmp_path_factory, tiny_base):
    """A saved planner checkpoint on the shared tiny base (the CLI tests' model)."""
    from read_vla.model import ReadVLAForPlanning
    from tests.model.conftest import tiny_config

    root = tmp_path_factory.mktemp("planner")
    model = ReadVLAForPlanning.from_base(tiny_base, tiny_config())
    model.save_pretrained(root / "planner")
    return root / "planner"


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
    from read_vla.integrations import navsim

    monkeypatch.setattr(navsim, "_AGENT_CLASS", None)  # the agent class is built on first use
    return types.SimpleNamespace(
        Trajectory=Trajectory, TrajectorySampling=TrajectorySampling, SensorConfig=SensorConfig
    )
