"""Rows built from the sample agree with what the official navsim and nuplan-devkit code compute."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from read_vla.conventions import COMMANDS
from read_vla.data.io import load_scenes
from read_vla.data.navsim import build_navsim
from read_vla.data.schema import decode_row
from read_vla.field.grid import FieldGrid
from read_vla.field.targets import rasterize_polygons

from .conftest import LOCATION, LOG, REPO, SAMPLE, _require_sample, copy_sample

POSITION_TOL = 2e-3  # metres
HEADING_TOL = 2e-3  # radians


@pytest.fixture(scope="module")
def built(tmp_path_factory, expected):
    """The sample built with the CLI's defaults: ``{token: decoded row}``."""
    root = copy_sample(tmp_path_factory.mktemp("navsim") / "navsim")
    out = root.parent / "scenes"
    report = build_navsim(root, "mini", root / "maps", out, progress=False)
    assert report.split_sizes == {
        "train": expected["scene_loader"]["history4_future8_interval1"]["num_scenes"]
    }
    dataset, _ = load_scenes(out, "train")
    return {row["token"]: decode_row(row) for row in dataset}


def _angle(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def _box_error(agents, j, boxes, valid) -> float:
    """Largest position or heading error of agent ``j`` against the official boxes (inf: other slices)."""
    if not np.array_equal(agents["valid"][j], valid):
        return np.inf
    got = agents["boxes"][j][valid]
    ref = np.asarray([box for box in boxes if box is not None])
    return max(np.abs(got[:, :2] - ref[:, :2]).max(), _angle(got[:, 2], ref[:, 2]).max())


def test_every_scene_of_the_filter_is_built(built, expected):
    assert sorted(built) == sorted(expected["scene_loader"]["history4_future8_interval1"]["initial_tokens"])


def test_trajectory_history_and_ego_state(built, expected):
    for token, want in expected["frames"].items():
        row = built[token]
        trajectory = np.asarray(want["future_trajectory_ego"])
        assert np.abs(row["trajectory"][:, :2] - trajectory[:, :2]).max() < POSITION_TOL
        assert _angle(row["trajectory"][:, 2], trajectory[:, 2]).max() < HEADING_TOL
        history = np.asarray(want["history_trajectory_ego"])[:3]  # -1.5, -1.0, -0.5 s
        assert row["has_history"]
        assert np.abs(row["ego_history"][:, :2] - history[:, :2]).max() < POSITION_TOL
        assert _angle(row["ego_history"][:, 2], history[:, 2]).max() < HEADING_TOL
        np.testing.assert_allclose(row["ego_velocity"], want["ego_velocity"], atol=1e-5)
        np.testing.assert_allclose(row["ego_acceleration"], want["ego_acceleration"], atol=1e-5)
        assert row["command"] == COMMANDS[int(np.argmax(want["driving_command"]))]
        assert row["timestamp"] == want["timestamp_us"]
        assert (row["log_name"], row["source"]) == (LOG, "navsim")


def test_commands_follow_the_one_hot_order(sample):
    from read_vla.data.navsim.rows import command_of

    assert [command_of(np.eye(4, dtype=int)[i]) for i in range(4)] == list(COMMANDS)
    assert command_of([0, 0, 0, 0]) == "unknown"


def test_every_agent_present_when_and_where_navsim_says(built, expected):
    for token, want in expected["frames"].items():
        agents = built[token]["agents"]
        assert len(agents["type"]) == len(want["agents"])
        unmatched = set(range(len(agents["type"])))
        for agent in want["agents"]:
            boxes = [agent["current_box_ego"], *agent["boxes_ego"]]
            valid = np.array([box is not None for box in boxes])

            errors = {j: _box_error(agents, j, boxes, valid) for j in unmatched}
            j = min(errors, key=errors.get)
            assert errors[j] < POSITION_TOL, (token, agent["track_token"])
            unmatched.remove(j)
            assert agents["type"][j] == agent["name"]
            np.testing.assert_allclose(
                agents["boxes"][j][valid][:, 3:], [agent["size_lwh"][:2]] * valid.sum(), atol=1e-5
            )
            first = agent.get("current_velocity_ego") or next(
                v for v in agent["velocity_ego"] if v is not None
            )
            np.testing.assert_allclose(agents["velocity"][j], first, atol=1e-4)
            assert not agents["boxes"][j][~valid].any()  # invalid slices hold zeros


def test_drivable_area_within_3_percent(built, expected):
    disk = shapely.Point(0.0, 0.0).buffer(50.0, quad_segs=256)
    for token, want in expected["frames"].items():
        union = shapely.union_all([shapely.Polygon(p) for p in built[token]["drivable_area"]])
        area = union.intersection(disk).area
        reference = want["map"]["pdm_drivable_area_m2_within_50m"]
        assert abs(area - reference) <= 0.03 * reference, (token, area, reference)


def test_lane_under_the_ego_is_among_the_lanes(built, expected):
    for token, want in expected["frames"].items():
        sample_lane = want["map"]["sample_lane"]
        under = [
            lane
            for lane in built[token]["lanes"]
            if shapely.Polygon(lane["polygon"]).covers(shapely.Point(0, 0))
        ]
        assert len(under) == len(want["map"]["ego_on_lane_ids"]) + len(
            want["map"]["ego_on_lane_connector_ids"]
        )
        reference = np.asarray(sample_lane["centerline_ego"])[:, :2]
        matches = [lane for lane in under if lane["centerline"].shape == reference.shape]
        assert matches, token
        lane = matches[0]
        assert np.abs(lane["centerline"] - reference).max() < POSITION_TOL
        assert lane["speed_limit"] == pytest.approx(sample_lane["speed_limit_mps"], abs=1e-4)
        assert lane["on_route"] == (sample_lane["roadblock_id"] in want["route_roadblock_ids"])
        in_intersection = any(
            shapely.Polygon(p).covers(shapely.Point(0, 0)) for p in built[token]["intersections"]
        )
        assert in_intersection == want["map"]["in_intersection"]


def test_lanes_and_intersections_cover_the_devkit_objects(built, expected):
    for token, want in expected["frames"].items():
        counts = want["map"]["counts"]
        row = built[token]
        # 100 m here against the devkit's 50 m square: at least its objects.
        assert len(row["lanes"]) >= counts["LANE"] + counts["LANE_CONNECTOR"]
        assert len(row["intersections"]) >= counts["INTERSECTION"]
        assert row["red_lights"] == []  # no traffic lights in this log
        route = row["route"]
        assert len(route) >= 2 and route[0, 0] < -40 and route[-1, 0] > 100  # behind and ahead, driving order
        assert np.abs(route[np.abs(route[:, 0]) < 20, 1]).max() < 0.5  # the ego's lane


def test_non_drivable_uses_the_rasteriser_rule(built):
    grid = FieldGrid()
    for row in list(built.values())[:3]:
        reference = ~rasterize_polygons(row["drivable_area"], grid).numpy()
        assert np.array_equal(row["non_drivable"], reference)
        assert 0 < row["non_drivable"].mean() < 1


def test_front_camera_is_resized(built, expected):
    row = built[next(iter(expected["frames"]))]
    assert row["image"].size == (512, 288)
    assert np.asarray(row["image"]).mean() == pytest.approx(
        np.mean(expected["frames"][next(iter(expected["frames"]))]["cameras"]["CAM_F0"]["image_mean_rgb"]),
        abs=6,
    )


def test_every_navsim_class_maps_to_an_agent_type(sample):
    from read_vla.data.navsim import NavsimDataError
    from read_vla.data.navsim.agents import NAVSIM_AGENT_TYPES, scene_agents
    from read_vla.data.schema import DYNAMIC_AGENT_TYPES

    from .conftest import read_frames

    frames = read_frames(sample)
    classes = list(NAVSIM_AGENT_TYPES)
    for frame in frames[5:14]:
        anns = frame["anns"]
        count = len(anns["gt_boxes"])
        anns["gt_names"] = np.array([classes[(i + 3) % len(classes)] for i in range(count)])
        anns["gt_velocity_3d"] = np.tile([3.0, 4.0, 0.0], (count, 1))
    agents = scene_agents(frames, 5)
    for kind, velocity in zip(agents["type"], agents["velocity"]):
        moving = kind in DYNAMIC_AGENT_TYPES
        assert kind in NAVSIM_AGENT_TYPES.values()
        assert np.linalg.norm(velocity) == (
            pytest.approx(5.0, abs=0.05) if moving else 0.0
        )  # static objects: 0
    frames[6]["anns"]["gt_names"][0] = "unicycle"
    with pytest.raises(NavsimDataError, match="unknown object class.*'unicycle'"):
        scene_agents(frames, 5, file="log.pkl")


def test_pdm_port_scores_the_logged_trajectory_as_navsim_does(built, expected):
    """End to end: our rows fed to the PDM score port give the official EPDMS of the human trajectory."""
    from read_vla.eval import score_scene

    by_time = {row["timestamp"]: row for row in built.values()}
    for token, want in expected["frames"].items():
        row = built[token]
        previous = min(by_time, key=lambda t: abs(t - (row["timestamp"] - 500_000)))
        scores = score_scene(
            row["trajectory"],
            row,
            version="v2",
            previous=(by_time[previous]["trajectory"], by_time[previous]),
        )
        official = want["pdm"]["non_reactive_LogReplayTrafficAgents"]
        assert scores["ego_progress"] == pytest.approx(official["ego_progress"], abs=2e-3), token
        assert scores["score"] == pytest.approx(official["score"], abs=2e-3), token
        for name in ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                     "traffic_light_compliance", "lane_keeping"):  # fmt: skip
            assert scores[name] == official[name], (token, name)


def test_rows_carry_the_logged_light_states_of_their_horizon():
    """On the official case log whose light turns green at frame 16 (``junction_green_soon``):
    the route's two red connectors are red at the slices of frames 13 .. 15 only."""
    import json

    from read_vla.data.navsim.maps import NuPlanMap
    from read_vla.data.navsim.rows import RowOptions, scene_row
    from read_vla.data.schema import red_lights_at
    from tests.eval.pdm import official_logs

    _require_sample()
    case = json.loads((REPO / "tests/eval/pdm/official/junction_green_soon.json").read_text())
    frames = official_logs.log_frames(case["log"], SAMPLE)
    map_ = NuPlanMap(SAMPLE / "maps", LOCATION)
    options = RowOptions(image_size=(64, 36))
    sensors = SAMPLE / "sensor_blobs" / "mini"
    states = {}
    for current in (13, 15, 16):
        row = scene_row(frames, current, log_file="log.pkl", sensor_root=sensors, map_=map_, options=options)
        states[current] = row["red_light_states"]
        if current == 13:
            assert len(red_lights_at(row, 2)) == 2 and red_lights_at(row, 3) == []
    green_from = [3, 1]  # slices: frame 16 is 1.5 s after frame 13, 0.5 s after frame 15
    for current, first_green in zip((13, 15), green_from):
        expected = np.zeros((2, 9), dtype=bool)
        expected[:, :first_green] = True
        np.testing.assert_array_equal(states[current], expected)
    assert states[16].shape == (0, 9)  # green from its own frame on: no red light left
