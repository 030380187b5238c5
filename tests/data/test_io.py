"""Statistics (closed-form values, JSON round trip) and loading with schema and statistics checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from read_vla.data.builders import build_from_records
from read_vla.data.dataset_statistics import MIN_STD, DatasetStatistics, compute_statistics
from read_vla.data.io import load_scenes, write_dataset_statistics
from tests.data.test_builders import write_records
from tests.data.test_records import good_record, straight_trajectory


def test_statistics_of_constant_velocity_trajectories_have_zero_residual():
    speeds = np.array([2.0, 4.0, 6.0])
    trajectories = np.stack([straight_trajectory(s) for s in speeds])  # (3, 8, 3)
    velocities = np.stack([speeds, np.zeros(3)], axis=1)
    accelerations = np.zeros((3, 2))
    stats = compute_statistics(trajectories, velocities, accelerations, ["turn left", "turn left", "unknown"])
    times = 0.5 * (np.arange(8) + 1)
    np.testing.assert_allclose(np.array(stats.trajectory_mean)[:, 0], 4.0 * times)
    np.testing.assert_allclose(np.array(stats.trajectory_std)[:, 0], np.std(speeds) * times)
    np.testing.assert_allclose(stats.trajectory_std[0][1], MIN_STD)  # y never varies: floored
    np.testing.assert_allclose(stats.velocity_mean, [4.0, 0.0])
    np.testing.assert_allclose(stats.residual_mean, np.zeros((8, 2)), atol=1e-12)
    np.testing.assert_allclose(stats.residual_scale, 0.1)  # zero residuals meet residual_scales' floor
    assert stats.command_counts == {"turn left": 2, "go straight": 0, "turn right": 0, "unknown": 1}
    assert stats.num_scenes == 3


def test_residual_statistics_measure_the_offset_from_the_constant_velocity_rollout():
    trajectories = np.stack([straight_trajectory(5.0)] * 4)
    trajectories[:, :, 1] = np.array([0.0, 1.0, 2.0, 3.0])[:, None]  # lateral offsets 0..3 m
    velocities = np.tile([5.0, 0.0], (4, 1))
    stats = compute_statistics(trajectories, velocities, np.zeros((4, 2)), ["go straight"] * 4)
    np.testing.assert_allclose(np.array(stats.residual_mean)[:, 1], 1.5)
    np.testing.assert_allclose(np.array(stats.residual_std)[:, 1], np.std([0.0, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(stats.residual_scale, np.quantile([0.0, 1.0, 2.0, 3.0], 0.9), rtol=1e-6)


def test_statistics_json_round_trip_and_validation(tmp_path):
    stats = compute_statistics(
        np.stack([straight_trajectory(3.0)]), np.array([[3.0, 0.0]]), np.zeros((1, 2)), ["turn right"]
    )
    stats.to_json(tmp_path)
    assert DatasetStatistics.from_json(tmp_path / "statistics.json") == stats
    tensors = stats.tensors()
    assert tensors["residual_scale"].shape == (8,) and tensors["trajectory_mean"].shape == (8, 3)
    data = json.loads((tmp_path / "statistics.json").read_text())
    del data["residual_scale"]
    (tmp_path / "broken.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="broken.json: missing key 'residual_scale'"):
        DatasetStatistics.from_json(tmp_path / "broken.json")
    data = stats.to_dict()
    data["trajectory_std"] = [[1.0, 1.0]] * 8
    with pytest.raises(ValueError, match=r"'trajectory_std' must have shape \[8, 3\], got \[8, 2\]"):
        DatasetStatistics.from_dict(data)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from PIL import Image

    root = tmp_path_factory.mktemp("io")
    (root / "images").mkdir()
    Image.new("RGB", (64, 32), (10, 20, 30)).save(root / "images" / "a.png")
    records = [
        good_record(token=f"s{i}", image="a.png", split=split)
        for i, split in enumerate(["train", "train", "validation", "test"])
    ]
    write_records(root / "records.jsonl", records)
    build_from_records(root / "records.jsonl", root / "images", root / "data", progress=False)
    return root / "data"


def test_load_scenes_returns_every_split_or_one(built):
    splits, stats = load_scenes(built)
    assert {name: len(ds) for name, ds in splits.items()} == {"train": 2, "validation": 1, "test": 1}
    assert stats.num_scenes == 2 and stats.split_sizes == {"train": 2, "validation": 1, "test": 1}
    test, _ = load_scenes(built, "test")
    assert test[0]["token"] == "s3"
    with pytest.raises(KeyError, match="has no split 'dev'; it has train, validation, test"):
        load_scenes(built, "dev")


def test_missing_statistics_say_how_to_create_them(built, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    (copy / "statistics.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"has no statistics.json .* write_dataset_statistics\('"):
        load_scenes(copy)
    written = write_dataset_statistics(copy)
    assert written == load_scenes(built)[1].__class__.from_json(built / "statistics.json")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_dataset_statistics(copy)


def test_other_schema_version_fails_saying_what_differs(built, tmp_path):
    import shutil

    from read_vla.data.schema import SCHEMA_VERSION

    copy = tmp_path / "old"
    shutil.copytree(built, copy)
    data = json.loads((copy / "statistics.json").read_text())
    data["schema_version"] = "0.9"
    (copy / "statistics.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=f"schema version '0.9' found, '{SCHEMA_VERSION}' expected"):
        load_scenes(copy)


def test_folders_without_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_scenes(tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="holds no scene dataset"):
        load_scenes(tmp_path)


def test_single_dataset_folders_load_as_the_train_split(built, tmp_path):
    import shutil

    from datasets import load_from_disk

    single = tmp_path / "single"
    load_from_disk(str(built / "train")).save_to_disk(str(single))
    shutil.copy(built / "statistics.json", single / "statistics.json")
    splits, stats = load_scenes(single)
    assert list(splits) == ["train"] and splits["train"]["token"] == ["s0", "s1"]
    assert stats == load_scenes(built)[1]
