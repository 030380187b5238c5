"""The one statistics schema: the builders' file, the model's reader and writer, old files."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
import torch

from read_vla.data.dataset_statistics import compute_statistics
from read_vla.statistics import (
    STATISTICS_FILE,
    DatasetStatistics,
    check_statistics,
    read_statistics,
    statistics_shapes,
    write_statistics,
)
from tests.data.test_records import straight_trajectory


def _statistics() -> DatasetStatistics:
    trajectories = np.stack([straight_trajectory(s) for s in (2.0, 5.0, 8.0)])
    trajectories[:, :, 1] += np.array([0.0, 1.0, 3.0])[:, None]  # lateral offsets: residuals 0, 1, 3 m
    velocities = np.array([[2.0, 0.0], [5.0, 0.0], [8.0, 0.0]])
    return compute_statistics(
        trajectories, velocities, np.zeros((3, 2)), ["turn left", "go straight", "go straight"], {"train": 3}
    )


def test_a_builders_file_reads_as_model_statistics_and_writes_back_unchanged(tmp_path):
    stats = _statistics()
    written = stats.to_json(tmp_path)
    assert written == tmp_path / STATISTICS_FILE
    arrays, extra = read_statistics(tmp_path, 8)
    assert set(arrays) == set(statistics_shapes(8))
    for name, value in stats.tensors().items():
        assert torch.equal(arrays[name], value), name
    # s_t of the three constant-velocity experts offset by 0, 1 and 3 m: the 90th percentile.
    torch.testing.assert_close(arrays["residual_scale"], torch.full((8,), float(np.quantile([0, 1, 3], 0.9))))
    assert extra == {
        "schema_version": stats.schema_version,
        "num_scenes": 3,
        "command_counts": {"turn left": 1, "go straight": 2, "turn right": 0, "unknown": 0},
        "split_sizes": {"train": 3},
        "residual_quantile": 0.9,
    }
    # What a checkpoint writes (float32 arrays and the kept keys) is the same record again.
    write_statistics(tmp_path / "checkpoint.json", arrays, extra)
    again = DatasetStatistics.from_json(tmp_path / "checkpoint.json")
    assert again.num_scenes == 3 and again.command_counts == stats.command_counts
    for name, value in arrays.items():
        assert torch.equal(torch.tensor(getattr(again, name), dtype=torch.float32), value), name
    arrays_again, extra_again = read_statistics(tmp_path / "checkpoint.json", 8)
    assert extra_again == extra
    assert all(torch.equal(arrays_again[k], arrays[k]) for k in arrays)  # float32 bits survive the text


def test_files_written_before_the_schema_moved_still_load(tmp_path):
    stats = _statistics()
    # The builders used to write the dataclass unsorted with json.dumps(asdict(...), indent=2).
    (tmp_path / STATISTICS_FILE).write_text(json.dumps(asdict(stats), indent=2) + "\n")
    assert DatasetStatistics.from_json(tmp_path) == stats
    arrays, extra = read_statistics(tmp_path / STATISTICS_FILE, 8)
    assert torch.equal(arrays["trajectory_std"], stats.tensors()["trajectory_std"])
    assert extra["num_scenes"] == 3


def test_one_check_for_both_sides_names_the_file_and_the_key(tmp_path):
    data = _statistics().to_dict()
    data["velocity_std"] = [1.0, 0.0]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    message = r"bad.json: 'velocity_std' must be positive everywhere, got min 0"
    with pytest.raises(ValueError, match=message):
        DatasetStatistics.from_json(tmp_path / "bad.json")
    with pytest.raises(ValueError, match=message):
        read_statistics(tmp_path / "bad.json", 8)
    with pytest.raises(
        ValueError, match=r"DatasetStatistics: 'residual_mean' must have shape \[8, 2\], got \[7, 2\]"
    ):
        DatasetStatistics(**{**_statistics().to_dict(), "residual_mean": [[0.0, 0.0]] * 7})
    del data["num_scenes"]
    with pytest.raises(ValueError, match="statistics: missing key 'num_scenes'"):
        DatasetStatistics.from_dict(data)
    with pytest.raises(FileNotFoundError, match="nothing.json: statistics file does not exist"):
        read_statistics(tmp_path / "nothing.json", 8)
    with pytest.raises(ValueError, match=r"'residual_scale' must have shape \[4\], got \[8\]"):
        check_statistics(_statistics().tensors(), 4)


def test_writing_refuses_non_finite_values(tmp_path):
    arrays = _statistics().tensors()
    arrays["velocity_mean"] = torch.tensor([float("nan"), 0.0])
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        write_statistics(tmp_path / "s.json", arrays)
