"""Record validation: every bad record is caught with its field and reason; good ones become schema rows."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from read_vla.data.records import RecordError, RecordLimits, parse_record_line, record_to_row, wrap_angle
from read_vla.data.schema import encode_row, validate_row


def straight_trajectory(speed: float = 5.0) -> list:
    return [[speed * 0.5 * (k + 1), 0.0, 0.0] for k in range(8)]


def good_record(**overrides) -> dict:
    record = {
        "token": "scene-1",
        "image": "cam/a.png",
        "command": "turn left",
        "ego_velocity": [5.0, 0.0],
        "ego_acceleration": [0.3, 0.0],
        "trajectory": straight_trajectory(),
    }
    record.update(overrides)
    return record


@pytest.fixture
def image_root(tmp_path):
    root = tmp_path / "images"
    (root / "cam").mkdir(parents=True)
    Image.fromarray(np.full((64, 96, 3), 90, dtype=np.uint8)).save(root / "cam" / "a.png")
    Image.fromarray(np.full((64, 96, 3), 200, dtype=np.uint8)).save(root / "cam" / "b.jpg", quality=95)
    return root


def reject(record, image_root, **kwargs) -> RecordError:
    with pytest.raises(RecordError) as info:
        record_to_row(record, image_root, line=7, **kwargs)
    assert info.value.line == 7
    return info.value


def test_minimal_record_becomes_a_valid_row_with_empty_optional_fields(image_root):
    row, split = record_to_row(good_record(), image_root, line=1)
    validate_row(row)
    assert split == "train"
    assert row["command"] == "turn left" and row["source"] == "records"
    assert row["agents"]["boxes"].shape == (0, 9, 5) and row["agents"]["type"] == []
    assert row["non_drivable"].shape == (80, 64) and not row["non_drivable"].any()
    assert row["route"].shape == (0, 2) and row["drivable_area"] == [] and row["lanes"] == []
    assert not row["has_history"] and row["ego_history"].shape == (3, 3)
    assert row["image"]["bytes"] == (image_root / "cam" / "a.png").read_bytes()  # stored as is
    np.testing.assert_allclose(row["trajectory"], straight_trajectory())


def test_default_token_is_used_when_the_record_has_none(image_root):
    record = good_record()
    del record["token"]
    row, _ = record_to_row(record, image_root, default_token="records-3")
    assert row["token"] == "records-3"


@pytest.mark.parametrize(
    ("given", "canonical"),
    [
        ("LEFT", "turn left"),
        (" Straight ", "go straight"),
        ("go_right", "turn right"),
        ("forward", "go straight"),
    ],
)
def test_command_synonyms_are_accepted_case_insensitively(image_root, given, canonical):
    row, _ = record_to_row(good_record(command=given), image_root)
    assert row["command"] == canonical


def test_unknown_command_is_rejected_with_the_accepted_ones(image_root):
    error = reject(good_record(command="north"), image_root)
    assert error.field == "command"
    assert "'turn left'" in error.reason and "north" in error.reason
    assert str(error).startswith("line 7, field 'command': unknown command 'north'")


def test_missing_image_file(image_root):
    error = reject(good_record(image="cam/none.png"), image_root)
    assert error.field == "image" and "does not exist" in error.reason


def test_unreadable_and_truncated_images(image_root):
    (image_root / "cam" / "text.png").write_text("not an image")
    error = reject(good_record(image="cam/text.png"), image_root)
    assert error.field == "image" and "cannot be read" in error.reason
    data = (image_root / "cam" / "b.jpg").read_bytes()
    (image_root / "cam" / "cut.jpg").write_bytes(data[: len(data) // 2])
    error = reject(good_record(image="cam/cut.jpg"), image_root)
    assert error.field == "image" and "cannot be read" in error.reason


@pytest.mark.parametrize("path", ["../outside.png", "cam/../../outside.png", "ABSOLUTE"])
def test_image_paths_escaping_the_root_are_rejected(image_root, path):
    outside = image_root.parent / "outside.png"
    Image.new("RGB", (8, 8)).save(outside)
    error = reject(good_record(image=str(outside) if path == "ABSOLUTE" else path), image_root)
    assert error.field == "image" and "escapes the image root" in error.reason


def test_wrong_shapes_name_the_field_and_both_shapes(image_root):
    error = reject(good_record(trajectory=straight_trajectory()[:7]), image_root)
    assert (error.field, error.reason) == ("trajectory", "expected shape (8, 3), got (7, 3)")
    error = reject(good_record(ego_velocity=[1.0, 2.0, 3.0]), image_root)
    assert (error.field, error.reason) == ("ego_velocity", "expected shape (2,), got (3,)")
    error = reject(good_record(non_drivable=[[0] * 64] * 79), image_root)
    assert error.field == "non_drivable" and "(80, 64)" in error.reason


def test_nan_and_inf_are_rejected(image_root):
    text = json.dumps(good_record(ego_acceleration=[float("nan"), 0.0]))  # json writes NaN
    record = parse_record_line(text, 1)
    error = reject(record, image_root)
    assert error.field == "ego_acceleration" and "finite" in error.reason
    trajectory = straight_trajectory()
    trajectory[2][1] = math.inf
    error = reject(good_record(trajectory=trajectory), image_root)
    assert error.field == "trajectory" and "index [2, 1]" in error.reason


def test_world_coordinates_are_an_absurd_jump(image_root):
    trajectory = [[432_100.0 + k, 5_500_000.0, 0.0] for k in range(8)]
    error = reject(good_record(trajectory=trajectory), image_root)
    assert error.field == "trajectory"
    assert "pose 0 is" in error.reason and "from the current pose (the origin)" in error.reason
    assert "more than 35 m (70 m/s)" in error.reason


def test_step_bound_between_poses_is_max_speed_times_half_a_second(image_root):
    trajectory = straight_trajectory(5.0)
    for k in range(4, 8):
        trajectory[k][0] += 40.0  # pose 3 -> pose 4 jumps 42.5 m
    error = reject(good_record(trajectory=trajectory), image_root)
    assert "pose 4 is 42.5 m from pose 3 in 0.5 s" in error.reason
    limits = RecordLimits(max_speed=90.0, max_acceleration=200.0)  # the jump is also a 160 m/s^2 one
    row, _ = record_to_row(good_record(trajectory=trajectory), image_root, limits=limits)
    assert row["trajectory"][4, 0] == pytest.approx(52.5)
    fast = straight_trajectory(69.0)  # 34.5 m per step is within the default bound
    record_to_row(good_record(trajectory=fast, ego_velocity=[69.0, 0.0]), image_root)


def test_speed_in_km_per_hour_and_absurd_acceleration(image_root):
    error = reject(good_record(ego_velocity=[90.0, 0.0]), image_root)
    assert error.field == "ego_velocity" and "not km/h" in error.reason
    error = reject(good_record(ego_acceleration=[0.0, -25.0]), image_root)
    assert error.field == "ego_acceleration" and "20 m/s^2" in error.reason


def test_headings_are_wrapped_to_minus_pi_pi():
    angles = np.array([np.pi, -np.pi, 3 * np.pi / 2, -3 * np.pi / 2, 0.25, 7.0])
    np.testing.assert_allclose(
        wrap_angle(angles), [np.pi, np.pi, -np.pi / 2, np.pi / 2, 0.25, 7.0 - 2 * np.pi], atol=1e-12
    )


def test_non_drivable_is_rasterised_from_drivable_polygons(image_root):
    road = [[0.0, -5.0], [80.0, -5.0], [80.0, 5.0], [0.0, 5.0]]
    row, _ = record_to_row(good_record(drivable_area=[road]), image_root)
    non_drivable = row["non_drivable"]
    # Column j has centre y = -31.5 + j: the road covers centres -4.5 .. 4.5, columns 27 .. 36.
    assert not non_drivable[:, 27:37].any() and non_drivable[:, :27].all() and non_drivable[:, 37:].all()
    given = np.zeros((80, 64), dtype=bool)
    given[3, 4] = True
    row, _ = record_to_row(good_record(drivable_area=[road], non_drivable=given.tolist()), image_root)
    assert np.array_equal(row["non_drivable"], given)  # an explicit raster wins


def test_red_light_states_are_read_or_red_throughout(image_root):
    zone = [[20.0, -2.0], [23.0, -2.0], [23.0, 2.0], [20.0, 2.0]]
    row, _ = record_to_row(good_record(red_lights=[zone]), image_root)
    assert encode_row(row)["red_light_states"] == [[True] * 9]
    states = [[True] * 3 + [False] * 6]
    row, _ = record_to_row(good_record(red_lights=[zone], red_light_states=states), image_root)
    np.testing.assert_array_equal(row["red_light_states"], states)
    error = reject(good_record(red_lights=[zone], red_light_states=[[True] * 8]), image_root)
    assert error.field == "red_light_states" and "shape (N, 9)" in str(error)


def test_agents_as_a_list_or_as_columns_give_the_same_row(image_root):
    boxes = [[10.0 + 2.0 * t, 3.0, 0.1, 4.5, 1.9] for t in range(9)]
    as_list = [{"boxes": boxes, "type": "Car"}]
    as_columns = {"boxes": [boxes], "valid": [[True] * 9], "type": ["vehicle"], "velocity": [[4.0, 0.0]]}
    a, _ = record_to_row(good_record(agents=as_list), image_root)
    b, _ = record_to_row(good_record(agents=as_columns), image_root)
    for key in ("boxes", "valid", "velocity"):
        np.testing.assert_allclose(a["agents"][key], b["agents"][key])
    assert a["agents"]["type"] == b["agents"]["type"] == ["vehicle"]
    np.testing.assert_allclose(a["agents"]["velocity"], [[4.0, 0.0]])  # 2 m in 0.5 s


def test_unobserved_agent_slices_may_be_null_but_observed_ones_must_be_finite(image_root):
    boxes = [[10.0, 3.0, 0.0, 4.0, 2.0]] * 5 + [None] * 4
    valid = [True] * 5 + [False] * 4
    row, _ = record_to_row(
        good_record(agents=[{"boxes": boxes, "valid": valid, "type": "pedestrian"}]), image_root
    )
    assert row["agents"]["boxes"][0, 5:].sum() == 0 and not row["agents"]["valid"][0, 5:].any()
    error = reject(good_record(agents=[{"boxes": boxes, "type": "pedestrian"}]), image_root)
    assert error.field == "agents[0].boxes" and "slice 5 is marked valid" in error.reason
    error = reject(good_record(agents=[{"boxes": [[0.0] * 5] * 9, "type": "spaceship"}]), image_root)
    assert error.field == "agents[0].type" and "vehicle" in error.reason


def test_unknown_fields_and_missing_required_fields(image_root):
    record = good_record()
    record["trajectroy"] = record.pop("trajectory")
    error = reject(record, image_root)
    assert error.field is None and "unknown field(s) 'trajectroy'" in error.reason
    record = good_record()
    del record["ego_velocity"]
    error = reject(record, image_root)
    assert (error.field, error.reason) == ("ego_velocity", "required field is missing")


def test_split_field_routes_the_record_and_is_checked(image_root):
    _, split = record_to_row(good_record(split="validation"), image_root)
    assert split == "validation"
    error = reject(good_record(split="dev"), image_root)
    assert error.field == "split"


def test_history_flags(image_root):
    history = [[-7.5, 0.0, 0.0], [-5.0, 0.0, 0.0], [-2.5, 0.0, 0.0]]
    row, _ = record_to_row(good_record(ego_history=history), image_root)
    assert row["has_history"] and row["ego_history"][0, 0] == -7.5
    error = reject(good_record(has_history=True), image_root)
    assert error.field == "has_history"


def test_parse_record_line():
    assert parse_record_line("  \n", 4) is None
    with pytest.raises(RecordError, match=r"^line 4: not valid JSON"):
        parse_record_line("{'single': 'quotes'}", 4)
    with pytest.raises(RecordError, match=r"^line 5: expected a JSON object, got list"):
        parse_record_line("[1, 2]", 5)


def test_error_text_names_file_line_and_field():
    error = RecordError("expected shape (8, 3), got (7, 3)", "trajectory", 12, file="logs/records.jsonl")
    assert str(error) == "logs/records.jsonl line 12, field 'trajectory': expected shape (8, 3), got (7, 3)"
    assert error.to_dict() == {
        "line": 12,
        "field": "trajectory",
        "reason": "expected shape (8, 3), got (7, 3)",
    }


def test_implied_acceleration_and_first_step_velocity_are_bounded(image_root):
    jump = [[2.5 * (k + 1), 0.0, 0.0] for k in range(4)]  # 5 m/s for 2 s ...
    jump += [[jump[-1][0] + 32.5 * (k + 1), 0.0, 0.0] for k in range(4)]  # ... then 65 m/s
    error = reject(good_record(trajectory=jump), image_root)
    assert error.field == "trajectory"
    assert "from 5.0 m/s (the step from pose 2 to pose 3) to 65.0 m/s" in error.reason
    assert "120.0 m/s^2, more than 20 m/s^2" in error.reason
    error = reject(good_record(trajectory=straight_trajectory(30.0)), image_root)  # ego says 5 m/s
    assert error.field == "trajectory" and "mean velocity of (30.0, 0.0) m/s" in error.reason
    assert "ego_velocity is (5.0, 0.0) m/s, 25.0 m/s apart (at most 10 m/s)" in error.reason
    wide = RecordLimits(max_velocity_gap=30.0, max_acceleration=150.0)
    record_to_row(good_record(trajectory=jump), image_root, limits=wide)
    record_to_row(good_record(trajectory=straight_trajectory(30.0)), image_root, limits=wide)
    with pytest.raises(ValueError, match="max_velocity_gap"):
        RecordLimits(max_velocity_gap=0.0)


def test_real_braking_and_turning_pass(image_root):
    # 15 m/s braking at 8 m/s^2 to a stop, and a 10 m/s quarter circle of radius 12 m (8.3 m/s^2).
    braking, x, v = [], 0.0, 15.0
    for _ in range(8):
        step_v = max(v - 4.0, 0.0)
        x += 0.5 * (v + step_v) / 2
        braking.append([x, 0.0, 0.0])
        v = step_v
    record_to_row(good_record(trajectory=braking, ego_velocity=[15.0, 0.0]), image_root)
    angles = [10.0 * 0.5 * (k + 1) / 12.0 for k in range(8)]
    turn = [[12.0 * math.sin(a), 12.0 * (1 - math.cos(a)), a] for a in angles]
    record_to_row(good_record(trajectory=turn, ego_velocity=[10.0, 0.0]), image_root)


def test_null_is_reported_as_null_and_truncated_lines_by_their_column(image_root):
    trajectory = straight_trajectory()
    trajectory[3][1] = None
    error = reject(good_record(trajectory=trajectory), image_root)
    assert "got null at index [3, 1]" in error.reason and "nan" not in error.reason
    full = json.dumps(good_record())
    text = full[: full.index("5.0, 0.0]") + 3]  # cut after a number
    with pytest.raises(RecordError) as info:
        parse_record_line(text + "\n", 3)
    assert f"at column {len(text) + 1} of {len(text)}" in info.value.reason
    assert "truncated" in info.value.reason and info.value.line == 3
    with pytest.raises(RecordError) as info:
        parse_record_line(full[:14] + "\n", 3)  # inside a string: where the string starts
    assert "Unterminated string starting at column" in info.value.reason


def test_unwrapped_headings_in_every_pose_field_reach_the_row_wrapped(image_root):
    # Headings one or two turns off (as integrated yaw often is) mean the same directions.
    turns = np.array([0.0, 2 * np.pi, -2 * np.pi, 4 * np.pi, 2 * np.pi, -4 * np.pi, 2 * np.pi, 0.0])
    small = np.linspace(-0.05, 0.2, 8)
    trajectory = np.array(straight_trajectory())
    trajectory[:, 2] = small + turns
    history = np.array(
        [[-7.5, 0.0, 0.03 + 2 * np.pi], [-5.0, 0.0, -0.02 - 2 * np.pi], [-2.5, 0.0, 3 * np.pi]]
    )
    boxes = np.array([[10.0 + 2.0 * t, 3.0, 0.1 + 2 * np.pi * (t % 3), 4.5, 1.9] for t in range(9)])
    boxes[4, 2] = -3 * np.pi / 2  # = pi / 2
    record = good_record(
        trajectory=trajectory.tolist(),
        ego_history=history.tolist(),
        agents=[{"boxes": boxes.tolist(), "type": "car"}],
    )
    row, _ = record_to_row(record, image_root)
    validate_row(row)
    np.testing.assert_allclose(row["trajectory"][:, 2], small, atol=1e-5)
    np.testing.assert_allclose(row["ego_history"][:, 2], [0.03, -0.02, np.pi], atol=1e-5)
    expected = np.full(9, 0.1)
    expected[4] = np.pi / 2
    np.testing.assert_allclose(row["agents"]["boxes"][0, :, 2], expected, atol=1e-5)


def test_a_heading_off_its_path_is_rejected_and_driving_backwards_is_not(image_root):
    # A gentle right curve at 8 m/s: headings follow the path.
    angles = [-0.06 * (k + 1) for k in range(8)]
    x = y = 0.0
    curve = []
    for a in angles:
        x, y = x + 4.0 * math.cos(a), y + 4.0 * math.sin(a)
        curve.append([x, y, a])
    record_to_row(good_record(trajectory=curve, ego_velocity=[8.0, 0.0]), image_root)
    broken = [list(p) for p in curve]
    broken[3][2] = 7.0  # wrapped to 0.717 rad between neighbours of -0.18 and -0.30
    error = reject(good_record(trajectory=broken, ego_velocity=[8.0, 0.0]), image_root)
    assert error.field == "trajectory"
    assert error.reason.startswith("pose 3 has heading 0.717 rad but the ego travels along -0.2")
    assert "at most 0.6); headings are radians in the ego frame" in error.reason
    degrees = [[px, py, math.degrees(a)] for px, py, a in curve]
    assert reject(good_record(trajectory=degrees, ego_velocity=[8.0, 0.0]), image_root).reason.startswith(
        "pose "
    )
    backwards = [[-2.0 * (k + 1), 0.0, 0.0] for k in range(8)]  # reversing at 4 m/s, nose forward
    record_to_row(good_record(trajectory=backwards, ego_velocity=[-4.0, 0.0]), image_root)
    loose = RecordLimits(max_heading_offset=1.5)
    record_to_row(good_record(trajectory=broken, ego_velocity=[8.0, 0.0]), image_root, limits=loose)
