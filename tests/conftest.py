"""Settings shared by the whole suite."""

from __future__ import annotations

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
def tiny_planner(tmp_path_factory):
    """A saved planner checkpoint on a tiny random Qwen3-VL (the CLI tests' model)."""
    from read_vla.model import ReadVLAForPlanning
    from read_vla.testing import make_tiny_base
    from tests.model.conftest import tiny_config

    root = tmp_path_factory.mktemp("planner")
    model = ReadVLAForPlanning.from_base(make_tiny_base(root / "base"), tiny_config())
    model.save_pretrained(root / "planner")
    return root / "planner"
