"""Log pickles, scene selection and ego poses against the official code's values."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from read_vla.data.navsim import (
    NavsimDataError,
    SceneFilter,
    load_log,
    quaternion_yaw,
    read_token_file,
    select_scenes,
)
from read_vla.data.navsim.scenes import global_ego_pose

from .conftest import LOG, log_path, read_frames


def test_log_pickle_loads_with_the_restricted_unpickler(sample, expected):
    frames = read_frames(sample)
    assert [f["token"] for f in frames] == [f["token"] for f in expected["log_frames"]]
    assert isinstance(frames[0]["anns"]["gt_boxes"], np.ndarray)


def test_unpickler_refuses_code(tmp_path):
    marker = tmp_path / "ran"
    payload = f"cos\nsystem\n(S'touch {marker}'\ntR.".encode()  # os.system("touch ...") on a plain load
    path = tmp_path / "evil.pkl"
    path.write_bytes(payload)
    with pytest.raises(NavsimDataError, match=r"evil\.pkl: .*os\.system"):
        load_log(path)
    assert not marker.exists()


@pytest.mark.parametrize("module", ["numpy.core.multiarray", "numpy._core.multiarray"])
def test_unpickler_reads_numpy_1_and_2_names(tmp_path, module):
    data = pickle.dumps([{"x": np.arange(3.0), "s": np.float32(2.5)}], protocol=2)
    for old in (b"numpy._core.multiarray", b"numpy.core.multiarray"):
        data = data.replace(old, module.encode())  # protocol 2 names globals as plain text lines
    assert module.encode() in data
    path = tmp_path / "log.pkl"
    path.write_bytes(data)
    (frame,) = load_log(path)
    np.testing.assert_array_equal(frame["x"], [0.0, 1.0, 2.0])
    assert frame["s"] == np.float32(2.5)


def test_global_ego_pose_uses_navsim_yaw(sample, expected):
    frames = read_frames(sample)
    for frame, want in zip(frames, expected["log_frames"]):
        np.testing.assert_allclose(global_ego_pose(frame), want["ego_pose_global"], atol=2e-6)
    # pyquaternion's yaw has "- xy": with pitch and roll the textbook "+ xy" differs.
    w, x, y, z = 0.9, 0.2, 0.3, 0.2
    assert quaternion_yaw((w, x, y, z)) == pytest.approx(
        np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))
    )
    assert quaternion_yaw((w, x, y, z)) != pytest.approx(
        np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    )


@pytest.mark.parametrize("name", ["navtest_like", "history4_future8_interval1", "all_scenes_default"])
def test_scene_counts_match_navsim_scene_loader(sample, expected, name):
    want = expected["scene_loader"][name]
    settings = want["scene_filter"]
    frames = read_frames(sample)
    for interval in {
        settings["frame_interval"],
        None if name == "all_scenes_default" else settings["frame_interval"],
    }:
        scene_filter = SceneFilter(
            settings["num_history_frames"], settings["num_future_frames"], interval, settings["has_route"]
        )
        chosen = select_scenes(frames, scene_filter)
        assert chosen == want["initial_frame_indices"]
        assert [frames[i]["token"] for i in chosen] == want["initial_tokens"]


def test_has_route_drops_scenes_without_a_route(sample):
    frames = read_frames(sample)
    frames[5] = dict(frames[5], roadblock_ids=[])
    assert 5 not in select_scenes(frames, SceneFilter())
    assert 5 in select_scenes(frames, SceneFilter(has_route=False))


def test_scene_filter_yaml_and_token_lists(sample, expected, tmp_path):
    tokens = expected["scene_loader"]["navtest_like"]["initial_tokens"][2:5]
    yaml_file = tmp_path / "navtest.yaml"
    yaml_file.write_text(
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
        "num_future_frames: 10\nframe_interval: 1\nhas_route: true\nmax_scenes: null\n"
        f"log_names:\n  - {LOG}\ntokens:\n" + "".join(f"  - {t}\n" for t in tokens)
    )
    settings = read_token_file(yaml_file)
    assert settings["num_future_frames"] == 10 and settings["log_names"] == (LOG,)
    chosen = select_scenes(read_frames(sample), SceneFilter(**settings))
    assert [read_frames(sample)[i]["token"] for i in chosen] == tokens
    text = tmp_path / "tokens.txt"
    text.write_text("# navtest subset\n" + "\n".join(tokens) + "\n\n")
    assert read_token_file(text)["tokens"] == frozenset(tokens)
    bad = tmp_path / "bad.yaml"
    bad.write_text("num_history_frames: 4\ntokenz: [a]\n")
    with pytest.raises(NavsimDataError, match=r"bad\.yaml: unknown scene-filter key\(s\) tokenz"):
        read_token_file(bad)


def test_truncated_and_missing_pickles_name_the_file(sample):
    path = log_path(sample)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(NavsimDataError, match=rf"{path.name}: log pickle is truncated"):
        load_log(path)
    with pytest.raises(NavsimDataError, match=r"nothing\.pkl: log pickle does not exist"):
        load_log(path.with_name("nothing.pkl"))
