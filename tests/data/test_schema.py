"""The scene schema: round trips through ``datasets``, validation messages, version checks."""

from __future__ import annotations

import copy

import datasets
import numpy as np
import pytest
from PIL import Image

from read_vla.data.schema import (
    FIELD_NAMES,
    SCHEMA_VERSION,
    check_compatible,
    decode_row,
    encode_row,
    red_lights_at,
    scene_features,
    validate_row,
)


def _row(num_agents: int = 2, token: str = "scene-0") -> dict:
    rng = np.random.default_rng(len(token) + num_agents)
    non_drivable = np.zeros((80, 64), dtype=bool)
    non_drivable[:, :20] = True
    square = np.array([[0.0, -5.0], [100.0, -5.0], [100.0, 5.0], [0.0, 5.0]], dtype=np.float32)
    return {
        "token": token,
        "image": Image.fromarray(rng.integers(0, 255, (16, 32, 3), dtype=np.uint8)),
        "command": "turn left",
        "instruction": "",
        "prompt": "",
        "ego_velocity": np.array([5.0, 0.0], dtype=np.float32),
        "ego_acceleration": np.array([0.25, -0.5], dtype=np.float32),
        "trajectory": rng.normal(size=(8, 3)).astype(np.float32),
        "agents": {
            "boxes": rng.normal(size=(num_agents, 9, 5)).astype(np.float32) ** 2,
            "valid": np.ones((num_agents, 9), dtype=bool),
            "type": ["vehicle", "pedestrian", "bicycle"][:num_agents],
            "velocity": rng.normal(size=(num_agents, 2)).astype(np.float32),
        },
        "non_drivable": non_drivable,
        "route": np.array([[0.0, 0.0], [50.0, 1.0]], dtype=np.float32),
        "drivable_area": [square],
        "lanes": [
            {
                "centerline": np.array([[0.0, 0.0], [100.0, 0.0]], dtype=np.float32),
                "polygon": square,
                "on_route": True,
                "speed_limit": 13.9,
            }
        ],
        "intersections": [],
        "red_lights": [],
        "ego_history": np.zeros((3, 3), dtype=np.float32),
        "has_history": True,
        "log_name": "log-a",
        "timestamp": 1_500_000,
        "source": "synthetic",
    }


def test_features_name_every_field_once():
    assert tuple(scene_features()) == FIELD_NAMES
    assert len(set(FIELD_NAMES)) == len(FIELD_NAMES)


def test_round_trip_through_datasets(tmp_path):
    rows = [_row(2, "a"), _row(0, "b")]
    for row in rows:
        validate_row(row)
    dataset = datasets.Dataset.from_list([encode_row(r) for r in rows], features=scene_features())
    dataset.save_to_disk(str(tmp_path / "ds"))
    loaded = datasets.load_from_disk(str(tmp_path / "ds"))
    check_compatible(SCHEMA_VERSION, loaded.features)
    for fmt in (None, "numpy"):
        view = loaded if fmt is None else loaded.with_format(fmt)
        for index, row in enumerate(rows):
            back = decode_row(view[index])
            for name in ("ego_velocity", "ego_acceleration", "trajectory", "route", "ego_history"):
                np.testing.assert_allclose(back[name], row[name], rtol=0, atol=1e-6, err_msg=name)
                assert back[name].dtype == np.float32
            assert back["non_drivable"].dtype == np.bool_
            np.testing.assert_array_equal(back["non_drivable"], row["non_drivable"])
            assert back["agents"]["boxes"].shape == (len(row["agents"]["type"]), 9, 5)
            assert back["agents"]["valid"].shape == (len(row["agents"]["type"]), 9)
            assert back["agents"]["velocity"].shape == (len(row["agents"]["type"]), 2)
            np.testing.assert_allclose(back["agents"]["boxes"], row["agents"]["boxes"], atol=1e-6)
            assert back["agents"]["type"] == row["agents"]["type"]
            assert back["lanes"][0]["on_route"] is True
            assert back["lanes"][0]["speed_limit"] == pytest.approx(13.9, abs=1e-5)
            np.testing.assert_allclose(back["drivable_area"][0], row["drivable_area"][0])
            assert back["red_lights"] == []
            assert back["timestamp"] == 1_500_000 and back["has_history"] is True
            if fmt is None:
                image = back["image"]
                np.testing.assert_array_equal(np.asarray(image), np.asarray(row["image"]))
            # What comes back validates again (PIL image when decoded).
            if fmt is None:
                validate_row(back)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda r: r.update(trajectory=np.zeros((7, 3))),
            "field 'trajectory': expected a float array of shape (8, 3), got shape (7, 3)",
        ),
        (
            lambda r: r.update(ego_velocity=[1.0, float("nan")]),
            "field 'ego_velocity': expected finite values",
        ),
        (lambda r: r.update(command="left"), "field 'command': expected one of turn left, go straight"),
        (
            lambda r: r.update(non_drivable=np.zeros((64, 80), bool)),
            "field 'non_drivable': expected a bool array of shape (80, 64), got shape (64, 80)",
        ),
        (
            lambda r: r.update(source="web"),
            "field 'source': expected one of synthetic, records, navsim, got 'web'",
        ),
        (
            lambda r: r.update(timestamp=1.5),
            "field 'timestamp': expected an integer (microseconds), got float",
        ),
        (lambda r: r.update(image="x.png"), "field 'image': expected a PIL image"),
        (lambda r: r.pop("route"), "missing field(s) 'route'"),
        (lambda r: r.update(speed=3.0), "unknown field(s) 'speed'"),
        (
            lambda r: r["agents"].update(type=["vehicle", "tree"]),
            "field 'agents.type[1]': expected one of vehicle",
        ),
        (
            lambda r: r["agents"].update(valid=np.ones((3, 9), bool)),
            "every list needs one entry per agent, got boxes: 2, valid: 3",
        ),
        (
            lambda r: r["agents"].update(boxes=np.zeros((2, 8, 5))),
            "field 'agents.boxes': expected a float array of shape (N, 9, 5), got shape (2, 8, 5)",
        ),
        (
            lambda r: r.update(drivable_area=[np.zeros((2, 2))]),
            "field 'drivable_area[0]': expected at least 3 (x, y) vertices, got 2",
        ),
        (
            lambda r: r["lanes"][0].update(centerline=[[0.0, 1.0, 2.0]]),
            "field 'lanes[0].centerline': expected a float array of shape (N, 2), got shape (1, 3)",
        ),
        (
            lambda r: r["lanes"][0].update(speed_limit=-1.0),
            "field 'lanes[0].speed_limit': expected a finite speed >= 0 m/s",
        ),
        (
            lambda r: r.update(route=[[0.0, 0.0]]),
            "field 'route': expected no vertices (unknown) or at least 2, got 1",
        ),
        (lambda r: r.update(token=""), "field 'token': expected a non-empty unique id"),
        (lambda r: r.update(has_history=1), "field 'has_history': expected a bool, got int"),
    ],
)
def test_validation_names_the_field(edit, message):
    row = copy.deepcopy(_row())
    edit(row)
    with pytest.raises(ValueError) as error:
        validate_row(row)
    assert message in str(error.value)


def test_empty_geometry_is_valid_and_round_trips_empty(tmp_path):
    row = _row(0)
    row.update(route=np.zeros((0, 2)), drivable_area=[], lanes=[], has_history=False)
    validate_row(row)
    dataset = datasets.Dataset.from_list([encode_row(row)], features=scene_features())
    dataset.save_to_disk(str(tmp_path / "ds"))
    back = decode_row(datasets.load_from_disk(str(tmp_path / "ds")).with_format("numpy")[0])
    assert back["route"].shape == (0, 2) and back["drivable_area"] == [] and back["lanes"] == []
    assert not back["has_history"]
    assert len(back["agents"]["type"]) == 0
    np.testing.assert_array_equal(back["trajectory"], row["trajectory"])


def test_check_compatible_reports_what_differs():
    features = scene_features()
    with pytest.raises(ValueError, match=rf"schema version '0.1' found, '{SCHEMA_VERSION}' expected"):
        check_compatible("0.1", features, where="data/x")
    with pytest.raises(ValueError, match="no schema version is stored"):
        check_compatible(None, features)
    changed = datasets.Features({**features, "extra_col": datasets.Value("int32")})
    del changed["route"]
    changed["command"] = datasets.Value("int64")
    with pytest.raises(ValueError) as error:
        check_compatible(SCHEMA_VERSION, changed, where="data/x")
    text = str(error.value)
    assert text.startswith("data/x does not match")
    assert "missing fields: route" in text
    assert "extra fields: extra_col" in text
    assert "field 'command' is Value('int64'), expected Value('string')" in text
    check_compatible(SCHEMA_VERSION, features)


def test_check_compatible_names_what_an_older_dataset_lacks():
    # A 1.0 dataset: no group_id column. The error says which version added it.
    old = datasets.Features({k: v for k, v in scene_features().items() if k != "group_id"})
    with pytest.raises(ValueError) as error:
        check_compatible("1.0", old, where="data/old")
    text = str(error.value)
    assert (
        f"schema version '1.0' found, '{SCHEMA_VERSION}' expected (an older dataset: 1.1 added group_id"
        in text
    )
    assert "missing fields: group_id" in text


def test_a_dataset_without_light_states_fails_naming_the_field_and_the_fix():
    # A 1.1 dataset kept only the lights red now: it cannot say when a light turns green.
    old = datasets.Features({k: v for k, v in scene_features().items() if k != "red_light_states"})
    with pytest.raises(ValueError) as error:
        check_compatible("1.1", old, where="data/old")
    text = str(error.value)
    assert "schema version '1.1' found, '1.2' expected (an older dataset: 1.2 added red_light_states" in text
    assert "missing fields: red_light_states" in text
    assert text.endswith("Rebuild it with this version's data_prep scripts.")


def _two_lights(row: dict) -> dict:
    zone = np.array([[20.0, -2.0], [23.0, -2.0], [23.0, 2.0], [20.0, 2.0]], dtype=np.float32)
    states = np.zeros((2, 9), dtype=bool)
    states[0, :4] = True  # red now, green from t = 2 s
    states[1, 6:] = True  # green now, red from t = 3 s
    row.update(red_lights=[zone, zone + np.float32(10.0)], red_light_states=states)
    return row


def test_light_states_round_trip_and_say_which_zones_are_red_when(tmp_path):
    row = _two_lights(_row(0))
    validate_row(row)
    dataset = datasets.Dataset.from_list([encode_row(row)], features=scene_features())
    dataset.save_to_disk(str(tmp_path / "ds"))
    back = decode_row(datasets.load_from_disk(str(tmp_path / "ds")).with_format("numpy")[0])
    assert back["red_light_states"].dtype == np.bool_
    np.testing.assert_array_equal(back["red_light_states"], row["red_light_states"])
    now = red_lights_at(back, 0)
    assert len(now) == 1 and now[0][0, 0] == 20.0
    assert len(red_lights_at(back, 3)) == 1 and len(red_lights_at(back, 4)) == 0
    later = red_lights_at(back, 8)
    assert len(later) == 1 and later[0][0, 0] == 30.0
    with pytest.raises(ValueError, match=r"slice_index must lie in \[0, 8\], got 9"):
        red_lights_at(back, 9)


def test_light_states_are_optional_when_building_a_row_and_then_red_throughout():
    row = _two_lights(_row(0))
    del row["red_light_states"]
    validate_row(row)  # builders that know only the current lights (synthetic, records)
    assert encode_row(row)["red_light_states"] == [[True] * 9, [True] * 9]
    assert len(red_lights_at(row, 8)) == 2
    assert red_lights_at(_row(0), 0) == []


@pytest.mark.parametrize(
    ("states", "message"),
    [
        (
            np.ones((1, 9), bool),
            r"field 'red_light_states': expected one row of 9 states per red_lights zone \(2\), got 1",
        ),
        (
            np.ones((2, 8), bool),
            r"field 'red_light_states': expected a bool array of shape \(N, 9\), got shape \(2, 8\)",
        ),
        (np.array([[True] * 9, [False] * 9]), r"field 'red_light_states\[1\]': the zone is red at no slice"),
    ],
)
def test_bad_light_states_name_the_field(states, message):
    row = _two_lights(_row(0))
    row["red_light_states"] = states
    with pytest.raises(ValueError, match=message):
        validate_row(row)


def test_group_id_is_optional_when_building_a_row():
    row = _row(0)
    row.pop("group_id", None)
    validate_row(row)  # builders that know nothing of groups still write valid rows
    assert encode_row(row)["group_id"] == ""
    row["group_id"] = 3
    with pytest.raises(ValueError, match="field 'group_id': expected a string"):
        validate_row(row)
