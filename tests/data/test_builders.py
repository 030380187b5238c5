"""Builders: all-or-nothing output, first-bad-record errors, rejects, splits, statistics, the scripts."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from read_vla.data.builders import (
    assign_splits,
    build_from_records,
    hashed_split,
    scene_seed,
    split_sizes,
)
from read_vla.data.io import load_scenes
from read_vla.data.records import RecordError
from tests.data.test_records import good_record, straight_trajectory

REPO = Path(__file__).resolve().parents[2]


def write_records(path: Path, records: list, raw_lines: dict | None = None) -> Path:
    """Write ``records`` as JSONL; ``raw_lines`` maps 1-based line numbers to verbatim text."""
    lines = [json.dumps(r) for r in records]
    for number, text in (raw_lines or {}).items():
        lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def workspace(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for i in range(3):
        Image.fromarray(np.full((32, 48, 3), 60 * i, dtype=np.uint8)).save(images / f"{i}.png")
    return tmp_path


def records_for(count: int, **overrides) -> list:
    return [
        good_record(token=f"t{i}", image=f"{i % 3}.png", trajectory=straight_trajectory(1.0 + i), **overrides)
        for i in range(count)
    ]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_records_build_round_trips_rows_and_writes_statistics(workspace):
    records = records_for(5)
    records[1]["command"] = "RIGHT"
    write_records(workspace / "r.jsonl", records)
    report = build_from_records(
        workspace / "r.jsonl",
        workspace / "images",
        workspace / "out",
        val_fraction=0.0,
        test_fraction=0.0,
        progress=False,
    )
    assert report.split_sizes == {"train": 5} and report.num_rejected == 0
    train, stats = load_scenes(workspace / "out", "train")
    assert train["token"] == [f"t{i}" for i in range(5)]
    assert train[1]["command"] == "turn right"
    np.testing.assert_allclose(train[4]["trajectory"], straight_trajectory(5.0), rtol=1e-6)
    image = np.asarray(train[2]["image"])
    assert image.shape == (32, 48, 3) and (image == 120).all()
    assert stats.num_scenes == 5 and stats.command_counts["turn right"] == 1
    build = json.loads((workspace / "out" / "build.json").read_text())
    assert build["builder"] == "records" and build["split_sizes"] == {"train": 5}
    assert leftovers(workspace) == []


def test_first_bad_record_stops_the_build_and_writes_nothing(workspace):
    records = records_for(6)
    records[4]["image"] = "missing.png"
    write_records(workspace / "r.jsonl", records, raw_lines={3: "{not json"})
    with pytest.raises(RecordError) as info:
        build_from_records(workspace / "r.jsonl", workspace / "images", workspace / "out", progress=False)
    assert info.value.line == 3 and info.value.field is None
    assert str(info.value).startswith(f"{workspace / 'r.jsonl'} line 3: not valid JSON")
    assert "--skip-invalid" in str(info.value)
    assert not (workspace / "out").exists() and leftovers(workspace) == []


def test_skip_invalid_writes_rejects_with_reasons(workspace):
    records = records_for(6)
    records[1]["command"] = "north"
    records[4]["trajectory"] = straight_trajectory()[:5]
    records[5]["token"] = "t0"  # duplicate of line 1
    write_records(workspace / "r.jsonl", records)
    write_records(workspace / "r.jsonl", records)
    with (workspace / "r.jsonl").open("a") as handle:  # a truncated line: no field to blame
        handle.write('{"token": "t9", "image": "0.png"\n')
    report = build_from_records(
        workspace / "r.jsonl",
        workspace / "images",
        workspace / "out",
        skip_invalid=True,
        val_fraction=0.0,
        test_fraction=0.0,
        progress=False,
    )
    assert report.split_sizes == {"train": 3} and report.num_rejected == 4
    assert report.reject_reasons == {"command": 1, "trajectory": 1, "token": 1, "record": 1}
    assert "None" not in report.summary() and "record: 1" in report.summary()
    rejects = [json.loads(line) for line in (workspace / "out" / "rejects.jsonl").read_text().splitlines()]
    assert [(r["line"], r["field"]) for r in rejects] == [
        (2, "command"),
        (5, "trajectory"),
        (6, "token"),
        (7, None),
    ]
    assert "column 33 of 32" in rejects[3]["reason"] and "truncated" in rejects[3]["reason"]
    assert "first on line 1" in rejects[2]["reason"] and rejects[0]["record"]["command"] == "north"
    assert "rejected 4 record(s)" in report.summary()


def test_existing_output_is_kept_unless_overwrite(workspace):
    write_records(workspace / "r.jsonl", records_for(2))
    args = (workspace / "r.jsonl", workspace / "images", workspace / "out")
    build_from_records(*args, progress=False)
    write_records(workspace / "r.jsonl", records_for(3))
    with pytest.raises(FileExistsError, match="--overwrite"):
        build_from_records(*args, progress=False)
    assert len(load_scenes(workspace / "out", "train")[0]) == 2  # 2 logs: too few to hold out one
    build_from_records(*args, overwrite=True, progress=False)
    assert sum(len(d) for d in load_scenes(workspace / "out")[0].values()) == 3
    assert leftovers(workspace) == []


def test_failed_overwrite_keeps_the_old_output(workspace):
    write_records(workspace / "r.jsonl", records_for(2))
    args = (workspace / "r.jsonl", workspace / "images", workspace / "out")
    build_from_records(*args, progress=False)
    write_records(workspace / "r.jsonl", records_for(2, command="sideways"))
    with pytest.raises(RecordError):
        build_from_records(*args, overwrite=True, progress=False)
    assert len(load_scenes(workspace / "out", "train")[0]) == 2


def test_splits_follow_the_split_field_else_a_hash_of_the_log(workspace):
    records = records_for(12)
    for i, record in enumerate(records):
        record["log_name"] = f"log{i % 4}"
    records[0]["split"] = "test"
    write_records(workspace / "r.jsonl", records)
    report = build_from_records(
        workspace / "r.jsonl",
        workspace / "images",
        workspace / "out",
        val_fraction=0.3,
        test_fraction=0.3,
        split_method="hash",
        progress=False,
    )
    splits, _ = load_scenes(workspace / "out")
    logs = {name: set(ds["log_name"]) for name, ds in splits.items()}
    expected = {f"log{k}": hashed_split(f"log{k}", 0.3, 0.3) for k in range(4)}
    for name, names in logs.items():
        for log in names:
            assert expected[log] == name or (log == "log0" and name == "test")
    assert "t0" in splits["test"]["token"]
    assert sum(report.split_sizes.values()) == 12


def test_default_split_holds_out_whole_logs_and_warns_when_logs_are_few(workspace):
    records = records_for(12)
    for i, record in enumerate(records):
        record["log_name"] = f"log{i % 4}"
    write_records(workspace / "r.jsonl", records)
    report = build_from_records(
        workspace / "r.jsonl", workspace / "images", workspace / "out", progress=False
    )
    # 4 logs at the default 0.1 / 0.1: one log each for validation and test, two for train.
    assert report.split_sizes == {"train": 6, "validation": 3, "test": 3}
    splits, _ = load_scenes(workspace / "out")
    logs = {name: set(ds["log_name"]) for name, ds in splits.items()}
    assert len(logs["test"]) == 1 and len(logs["validation"]) == 1 and len(logs["train"]) == 2
    assert not set.intersection(*logs.values())
    assert len(report.warnings) == 2 and all("4 log(s)" in w for w in report.warnings)
    assert "25% of the scenes, 10% was asked for" in report.warnings[0]
    build = json.loads((workspace / "out" / "build.json").read_text())
    assert build["warnings"] == report.warnings and build["num_logs"] == 4


def test_assign_splits_quotas():
    keys = [f"log{i}" for i in range(50)]
    split = assign_splits(keys, 0.1, 0.2)
    assert Counter(split.values()) == {"train": 35, "validation": 5, "test": 10}
    assert split == assign_splits(list(reversed(keys)), 0.1, 0.2)  # order of appearance does not matter
    assert Counter(assign_splits(keys[:2], 0.1, 0.1).values()) == {"train": 2}  # too few to hold out
    assert Counter(assign_splits(keys[:3], 0.1, 0.1).values()) == {"train": 1, "validation": 1, "test": 1}
    assert Counter(assign_splits(keys[:10], 0.0, 0.0).values()) == {"train": 10}
    with pytest.raises(ValueError, match="quota, hash"):
        assign_splits(keys, 0.1, 0.1, method="random")


def test_reversing_records_are_kept_and_counted(workspace):
    records = records_for(3)
    backwards = [[-0.5 * (k + 1), 0.0, 0.0] for k in range(8)]
    records[1].update(trajectory=backwards, ego_velocity=[-1.0, 0.0], ego_acceleration=[0.0, 0.0])
    write_records(workspace / "r.jsonl", records)
    report = build_from_records(
        workspace / "r.jsonl", workspace / "images", workspace / "out", test_fraction=0.0, progress=False
    )
    assert sum(report.split_sizes.values()) == 3 and report.num_reversing == 1
    assert "1 drive backwards (kept)" in report.summary()


def test_experts_leaving_their_drivable_area_are_counted_and_warned_about(workspace):
    road = [[-20.0, -4.0], [100.0, -4.0], [100.0, 4.0], [-20.0, 4.0]]
    elsewhere = [[-20.0, 10.0], [100.0, 10.0], [100.0, 18.0], [-20.0, 18.0]]  # another frame's road
    records = records_for(6, drivable_area=[road])
    records[0]["drivable_area"] = [elsewhere]
    write_records(workspace / "r.jsonl", records)
    report = build_from_records(
        workspace / "r.jsonl", workspace / "images", workspace / "one", progress=False
    )
    assert report.num_expert_offroad == 1 and "1 experts leave their drivable_area (kept)" in report.summary()
    assert any(note.startswith("1 of 6 experts (17%) leave their drivable_area") for note in report.warnings)
    build = json.loads((workspace / "one" / "build.json").read_text())
    assert build["num_expert_offroad"] == 1
    write_records(workspace / "r2.jsonl", records_for(6, drivable_area=[road]))
    report = build_from_records(
        workspace / "r2.jsonl", workspace / "images", workspace / "none", progress=False
    )
    assert report.num_expert_offroad == 0 and not any("drivable_area" in note for note in report.warnings)


def test_num_proc_gives_the_same_dataset(workspace):
    write_records(workspace / "r.jsonl", records_for(9))
    one = build_from_records(workspace / "r.jsonl", workspace / "images", workspace / "a", progress=False)
    two = build_from_records(
        workspace / "r.jsonl", workspace / "images", workspace / "b", num_proc=2, progress=False
    )
    a, b = load_scenes(one.out, "train")[0], load_scenes(two.out, "train")[0]
    assert a.to_dict() == b.to_dict()
    assert one.statistics == two.statistics


def test_parquet_output_loads_the_same(workspace):
    write_records(workspace / "r.jsonl", records_for(4))
    build_from_records(workspace / "r.jsonl", workspace / "images", workspace / "a", progress=False)
    build_from_records(
        workspace / "r.jsonl", workspace / "images", workspace / "p", format="parquet", progress=False
    )
    assert sorted(p.name for p in (workspace / "p" / "train").iterdir()) == ["train-00000-of-00001.parquet"]
    arrow, _ = load_scenes(workspace / "a", "train")
    parquet, _ = load_scenes(workspace / "p", "train", cache_dir=workspace / "cache")
    assert arrow.to_dict() == parquet.to_dict()


def test_split_sizes_and_seeds():
    assert split_sizes(100, 0.1, 0.05) == {"train": 85, "validation": 10, "test": 5}
    with pytest.raises(ValueError, match="leave no training scene"):
        split_sizes(2, 0.5, 0.5)
    seeds = {
        split: {scene_seed(0, split, i) for i in range(500)} for split in ("train", "validation", "test")
    }
    assert all(len(s) == 500 for s in seeds.values())
    assert not (seeds["train"] & seeds["validation"]) and not (seeds["train"] & seeds["test"])
    assert scene_seed(0, "train", 3) == scene_seed(0, "train", 3) != scene_seed(1, "train", 3)
    assert scene_seed(1, "train", 0) != scene_seed(0, "train", 1)  # nearby seeds do not share scenes


def run_script(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=120
    )


def load_script(path: Path):
    """Import a data_prep script as a module, to call its ``main(argv)`` in this process."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_build_from_records_script(workspace, capsys):
    write_records(workspace / "r.jsonl", records_for(3))
    script = REPO / "data_prep" / "build_from_records.py"
    common = [
        "--records",
        workspace / "r.jsonl",
        "--image-root",
        workspace / "images",
        "--out",
        workspace / "out",
    ]
    done = run_script(script, *common)
    assert done.returncode == 0, done.stderr
    assert "wrote 3 scenes" in done.stdout
    write_records(
        workspace / "bad.jsonl", records_for(3), raw_lines={2: json.dumps(good_record(command="up"))}
    )
    code = load_script(script).main(
        ["--records", str(workspace / "bad.jsonl"), "--image-root", str(workspace / "images"),
         "--out", str(workspace / "bad"), "--no-progress"]
    )  # fmt: skip
    assert code == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "line 2, field 'command': unknown command 'up'" in error[0]
    assert not (workspace / "bad").exists()


# ---------------------------------------------------------------------------- synthetic
def test_synthetic_build_has_disjoint_reproducible_splits(tmp_path):
    from read_vla.data.builders import build_synthetic
    from read_vla.data.dataset_statistics import compute_statistics
    from read_vla.data.schema import decode_row
    from read_vla.data.synthetic import SyntheticConfig

    single = SyntheticConfig(counterfactual_prob=0.0)  # one row per scene; groups are tested below
    report = build_synthetic(
        tmp_path / "a", 10, seed=3, val_fraction=0.2, test_fraction=0.2, config=single, progress=False
    )
    assert report.split_sizes == {"train": 6, "validation": 2, "test": 2}
    splits, stats = load_scenes(tmp_path / "a")
    tokens = {name: list(ds["token"]) for name, ds in splits.items()}
    for name, names in tokens.items():
        assert names == [f"synthetic-{scene_seed(3, name, i)}" for i in range(len(names))]
    assert not set(tokens["train"]) & (set(tokens["validation"]) | set(tokens["test"]))
    rows = [decode_row(row) for row in splits["train"]]
    expected = compute_statistics(
        np.stack([r["trajectory"] for r in rows]),
        np.stack([r["ego_velocity"] for r in rows]),
        np.stack([r["ego_acceleration"] for r in rows]),
        [r["command"] for r in rows],
        split_sizes=report.split_sizes,
    )
    assert stats == expected
    build_synthetic(
        tmp_path / "b",
        10,
        seed=3,
        val_fraction=0.2,
        test_fraction=0.2,
        config=single,
        num_proc=2,
        progress=False,
    )
    again, _ = load_scenes(tmp_path / "b")
    assert again["test"].to_dict() == splits["test"].to_dict()  # same seed, same bytes, any num_proc


def test_synthetic_counterfactual_groups_stay_in_one_split(tmp_path):
    from read_vla.data.builders import build_synthetic
    from read_vla.data.synthetic import SyntheticConfig

    junctions = SyntheticConfig(layout_weights=(0, 0, 0.5, 0.5), counterfactual_prob=1.0)
    report = build_synthetic(
        tmp_path / "g", 12, seed=1, val_fraction=0.25, test_fraction=0.25, config=junctions, progress=False
    )
    splits, _ = load_scenes(tmp_path / "g")
    build = json.loads((tmp_path / "g" / "build.json").read_text())
    assert build["scene_split_sizes"] == {"train": 6, "validation": 3, "test": 3}
    assert report.split_sizes == {name: len(ds) for name, ds in splits.items()}
    assert sum(report.split_sizes.values()) > 12 and sum(build["counterfactual_groups"].values()) >= 1
    where = {}
    for name, dataset in splits.items():
        for group in dataset["group_id"]:
            if group:
                assert where.setdefault(group, name) == name  # never split across train and test
    assert where


def test_build_synthetic_script(tmp_path, capsys):
    script = REPO / "data_prep" / "build_synthetic.py"
    done = run_script(script, "--num-scenes", 4, "--seed", 1, "--val-fraction", 0.25, "--test-fraction", 0,
                      "--out", tmp_path / "out", "--no-progress")  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "wrote 4 scenes" in done.stdout and "train 3, validation 1, test 0" in done.stdout
    code = load_script(script).main(
        [
            "--num-scenes",
            "2",
            "--val-fraction",
            "0.5",
            "--test-fraction",
            "0.5",
            "--out",
            str(tmp_path / "bad"),
        ]
    )
    assert code == 2 and "leave no training scene" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_workers_start_fresh_never_forked_from_a_process_that_loaded_torch():
    from read_vla.data.builders import worker_context

    assert "torch" in sys.modules  # as in the training recipe and under pytest
    method = worker_context().get_start_method()
    assert method in ("forkserver", "spawn") and method != "fork"


def test_a_training_process_builds_with_workers(tmp_path):
    # The recipe builds its synthetic data in-process after torch (and its threads) started:
    # the same bytes as a one-process build.
    code = (
        "import sys, torch\n"
        "torch.ones(64, 64) @ torch.ones(64, 64)  # start torch's thread pool\n"
        "from read_vla.data.builders import build_synthetic\n"
        "from read_vla.data.synthetic import SyntheticConfig\n"
        "single = SyntheticConfig(counterfactual_prob=0.0)\n"
        "build_synthetic(sys.argv[1], 6, seed=2, config=single, num_proc=2, progress=False)\n"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "two")], check=True, timeout=300)
    from read_vla.data.builders import build_synthetic
    from read_vla.data.synthetic import SyntheticConfig

    build_synthetic(
        tmp_path / "one", 6, seed=2, config=SyntheticConfig(counterfactual_prob=0.0), progress=False
    )
    one, two = load_scenes(tmp_path / "one")[0], load_scenes(tmp_path / "two")[0]
    assert {name: ds.to_dict() for name, ds in one.items()} == {
        name: ds.to_dict() for name, ds in two.items()
    }
