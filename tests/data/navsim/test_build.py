"""data_prep/build_navsim.py: bad inputs, --skip-invalid, resuming, shards, merging, --tokens, defaults."""

from __future__ import annotations

import importlib.util
import json

import pytest

from read_vla.data.io import load_scenes
from read_vla.data.navsim import build as navsim_build
from read_vla.data.navsim.rows import FRONT_CAMERA

from .conftest import LOG, REPO, SECOND_LOG, add_log, read_frames

SCRIPT = REPO / "data_prep" / "build_navsim.py"
SCENES_PER_LOG = 19  # 4 history + 8 future frames, interval 1, over the sample's 30 frames


def load_script():
    spec = importlib.util.spec_from_file_location("build_navsim", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(root, out, *extra) -> int:
    argv = ["--data-root", str(root), "--split", "mini", "--maps-root", str(root / "maps"), "--out", str(out),
            "--image-size", "64x36", "--no-progress", *map(str, extra)]  # fmt: skip
    return load_script().main(argv)


def one_error_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def rejects(out) -> list[dict]:
    return [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]


def test_help_shows_every_default(capsys):
    with pytest.raises(SystemExit):
        load_script().parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("--data-root", "--split", "--maps-root", "--out", "--num-history", "--num-future", "--frame-interval",
                 "--tokens", "--num-proc", "--shard", "--skip-invalid", "--overwrite"):  # fmt: skip
        assert flag in text
    for default in ("$OPENSCENE_DATA_ROOT", "$NUPLAN_MAPS_ROOT", "default: 4", "default: 8", "default: 1,",
                    "default: 1)", "default: stop", "default: 512x288"):  # fmt: skip
        assert default in text, default


# ---------------------------------------------------------------------------- bad inputs
def _truncate(root):
    path = add_log(root, read_frames(root))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    return path.name, "log pickle is truncated", "log"


def _missing_camera(root):
    frame = read_frames(root)[5]
    path = root / "sensor_blobs" / "mini" / frame["cams"][FRONT_CAMERA]["data_path"]
    path.unlink()
    return path.name, "camera image of frame", "camera"


def _unknown_location(root):
    add_log(root, [dict(f, map_location="us-xx-nowhere") for f in read_frames(root)])
    return "nuplan-maps-v1.0.json", "map location 'us-xx-nowhere' is not under the maps root", "map"


def _short_log(root):
    path = add_log(root, read_frames(root)[:10])
    return path.name, "log has 10 frames, shorter than one scene", "log"


@pytest.mark.parametrize("breaks", [_truncate, _missing_camera, _unknown_location, _short_log])
def test_bad_input_is_one_line_naming_the_file(sample, capsys, breaks):
    named, reason, kind = breaks(sample)
    out = sample.parent / "out"
    assert run(sample, out) == 2
    line = one_error_line(capsys)
    assert named in line and reason in line and "--skip-invalid" in line
    assert not out.exists()  # nothing half-written

    assert run(sample, out, "--skip-invalid") == 0
    (entry,) = rejects(out)
    assert named in entry["file"] and reason in entry["reason"] and entry["kind"] == kind
    splits, _ = load_scenes(out)
    expected = SCENES_PER_LOG - 1 if kind == "camera" else SCENES_PER_LOG
    assert len(splits["train"]) == expected


def test_missing_pickle_named_by_the_scene_filter(sample, capsys, tmp_path):
    tokens = tmp_path / "filter.yaml"
    tokens.write_text(f"log_names:\n  - {LOG}\n  - {SECOND_LOG}\n")
    out = sample.parent / "out"
    assert run(sample, out, "--tokens", tokens) == 2
    line = one_error_line(capsys)
    assert f"{SECOND_LOG}.pkl: log pickle named by the scene filter's log_names does not exist" in line
    assert not out.exists()
    assert run(sample, out, "--tokens", tokens, "--skip-invalid") == 0
    assert [entry["file"].endswith(f"{SECOND_LOG}.pkl") for entry in rejects(out)] == [True]


# ---------------------------------------------------------------------------- resuming, shards, merging
def test_resume_skips_finished_logs(sample, monkeypatch):
    good = read_frames(sample)
    add_log(sample, good[:10])  # the second log is too short: the build stops there
    out = sample.parent / "out"
    with pytest.raises(navsim_build.NavsimDataError, match="shorter than one scene"):
        navsim_build.build_navsim(sample, "mini", sample / "maps", out, progress=False)
    work = sample.parent / ".out.partial"
    assert (work / "logs" / f"{LOG}.arrow").is_file() and not out.exists()
    with pytest.raises(FileExistsError, match="unfinished build with other settings"):
        navsim_build.build_navsim(sample, "mini", sample / "maps", out, output_split="test", progress=False,
                                  row_options=navsim_build_options(64, 36))  # fmt: skip

    add_log(sample, good)  # repaired
    built = []
    original = navsim_build._build_log
    monkeypatch.setattr(navsim_build, "_build_log", lambda path: built.append(path) or original(path))
    report = navsim_build.build_navsim(sample, "mini", sample / "maps", out, progress=False)
    assert [p.endswith(f"{SECOND_LOG}.pkl") for p in built] == [True]
    assert report.split_sizes == {"train": 2 * SCENES_PER_LOG}
    assert not work.exists()


def test_a_build_that_finishes_no_log_leaves_nothing_behind(sample, capsys):
    out = sample.parent / "out"
    assert run(sample, out, "--maps-root", str(sample.parent)) == 2
    line = one_error_line(capsys)
    assert "nuPlan map version file is missing" in line
    assert line.endswith("(pass --skip-invalid to skip it)")
    assert sorted(p.name for p in sample.parent.iterdir()) == ["navsim"]


def test_test_fraction_sends_hashed_logs_to_test(sample):
    from read_vla.data.builders import hashed_split

    add_log(sample, read_frames(sample))
    out = sample.parent / "out"
    assert run(sample, out, "--test-fraction", "0.5", "--val-fraction", "0.2") == 0
    info = json.loads((out / "build.json").read_text())
    expected = {}
    for name in (LOG, SECOND_LOG):
        split = hashed_split(name, 0.2, 0.5)
        expected[split] = expected.get(split, 0) + SCENES_PER_LOG
    built = pytest.importorskip("datasets").load_from_disk(str(out))
    assert {split: len(built[split]) for split in built} == expected
    assert info["test_fraction"] == 0.5 and info["val_fraction"] == 0.2


def test_fractions_must_leave_logs_to_train_on(sample, capsys):
    assert run(sample, sample.parent / "out", "--test-fraction", "0.6", "--val-fraction", "0.4") == 2
    assert one_error_line(capsys) == (
        "build_navsim: error: val_fraction + test_fraction must leave logs to train on, got 0.4 + 0.6"
    )


def navsim_build_options(width, height):
    from read_vla.data.navsim import RowOptions

    return RowOptions(image_size=(width, height))


def test_shards_merge_into_the_whole_build(sample, capsys):
    add_log(sample, read_frames(sample))
    shards = sample.parent / "shards"
    assert run(sample, shards, "--shard", "0/2") == 0
    merged = sample.parent / "merged"
    assert load_script().main(["--merge", str(shards), "--out", str(merged), "--no-progress"]) == 2
    assert "lacks finished shard(s) shard-1-of-2" in one_error_line(capsys)
    assert run(sample, shards, "--shard", "1/2") == 0
    for index, log in enumerate((LOG, SECOND_LOG)):
        part, _ = load_scenes(shards / f"shard-{index}-of-2", "train")
        assert set(part["log_name"]) == {log}
    assert load_script().main(["--merge", str(shards), "--out", str(merged), "--no-progress"]) == 0
    whole = sample.parent / "whole"
    assert run(sample, whole, "--num-proc", "2") == 0  # a process pool over the two logs
    merged_train, merged_stats = load_scenes(merged, "train")
    whole_train, whole_stats = load_scenes(whole, "train")
    assert (
        sorted(merged_train["token"]) == sorted(whole_train["token"])
        and len(whole_train) == 2 * SCENES_PER_LOG
    )
    assert merged_stats.residual_scale == pytest.approx(whole_stats.residual_scale)
    capsys.readouterr()
    assert run(sample, whole) == 2 and "pass --overwrite" in one_error_line(capsys)


def test_tokens_yaml_settings_and_environment_defaults(sample, expected, tmp_path, monkeypatch):
    navtest = expected["scene_loader"]["navtest_like"]
    tokens = navtest["initial_tokens"][-3:]
    yaml_file = tmp_path / "navtest.yaml"
    yaml_file.write_text(
        "_target_: navsim.common.dataclasses.SceneFilter\nnum_history_frames: 4\nnum_future_frames: 10\n"
        "frame_interval: 1\nhas_route: true\nmax_scenes: null\nlog_names: null\ntokens:\n"
        + "".join(f"  - {t}\n" for t in tokens)
    )
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(sample))
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(sample / "maps"))
    out = sample.parent / "navtest"
    code = load_script().main(["--split", "mini", "--out", str(out), "--tokens", str(yaml_file), "--image-size", "64x36",
                               "--output-split", "test", "--no-progress"])  # fmt: skip
    assert code == 0
    test, _ = load_scenes(out, "test")
    assert sorted(test["token"]) == sorted(tokens)
    info = json.loads((out / "build.json").read_text())
    assert info["scene_filter"]["num_future_frames"] == 10 and info["tokens_not_found"] == 0
