"""Driving QA: closed-form answers on hand-made rows, balancing, and agreement with the synthetic world."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest

from read_vla.data.driving_qa import (
    ANSWERS,
    GATED_KINDS,
    QUESTION_KINDS,
    QUESTIONS,
    balance_pairs,
    driving_qa,
)


def straight(length: float = 150.0, start: float = -20.0) -> np.ndarray:
    return np.stack([np.arange(start, length, 5.0), np.zeros(len(np.arange(start, length, 5.0)))], axis=1)


def bending(
    side: float, start: float = 20.0, radius: float = 40.0, angle: float = math.radians(70)
) -> np.ndarray:
    """Straight until ``start`` m, then an arc turning ``side`` (+1 left, -1 right)."""
    line = np.stack([np.arange(-20.0, start, 2.0), np.zeros(len(np.arange(-20.0, start, 2.0)))], axis=1)
    theta = np.linspace(0.0, angle, 40)
    arc = np.stack([start + radius * np.sin(theta), side * radius * (1 - np.cos(theta))], axis=1)
    end = arc[-1] + 60.0 * np.array([np.cos(angle), side * np.sin(angle)])
    return np.concatenate([line, arc, end[None]])


def box(x: float, y: float, heading: float = 0.0) -> np.ndarray:
    return np.tile(np.array([x, y, heading, 4.5, 2.0], dtype=np.float32), (9, 1))


def row(route=None, agents=(), drivable=(), intersections=(), red_lights=(), lanes=()) -> dict:
    """A scene row with only the fields driving_qa reads; ``agents`` are ``(type, (9, 5) boxes)``."""
    boxes = np.stack([b for _, b in agents]) if agents else np.zeros((0, 9, 5), np.float32)
    return {
        "route": straight() if route is None else route,
        "agents": {
            "boxes": boxes,
            "valid": np.ones(boxes.shape[:2], dtype=bool),
            "type": [kind for kind, _ in agents],
            "velocity": np.zeros((len(boxes), 2), np.float32),
        },
        "drivable_area": list(drivable),
        "intersections": list(intersections),
        "red_lights": list(red_lights),
        "lanes": [
            {"centerline": np.asarray(c, float), "polygon": np.zeros((0, 2)), "on_route": False}
            for c in lanes
        ],
    }


def answers(scene: dict) -> dict[str, str]:
    pairs = driving_qa(scene)
    assert all(p.answer in ANSWERS[p.kind] and p.question == QUESTIONS[p.kind] for p in pairs)
    return {p.kind: p.answer for p in pairs}


def rectangle(x0, x1, y0, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float32)


# ---------------------------------------------------------------------------- the road ahead
def test_a_road_bending_left_gives_left_and_where_it_starts():
    got = answers(row(bending(+1.0, start=20.0)))
    assert got["road_bend"] == "left"
    assert got["bend_distance"] == "15 to 30 m"


def test_a_road_bending_right_early_gives_right_under_15_m():
    got = answers(row(bending(-1.0, start=5.0)))
    assert got["road_bend"] == "right"
    assert got["bend_distance"] == "under 15 m"


def test_a_straight_road_gives_straight_and_no_bend_distance():
    got = answers(row(straight()))
    assert got["road_bend"] == "straight"
    assert "bend_distance" not in got
    assert got["junction_distance"] == "none"


def test_a_gentle_curve_below_the_bend_angle_is_straight():
    # 10 degrees over the 50 m asked about: below BEND_ANGLE (15 degrees)
    got = answers(row(bending(+1.0, start=0.0, radius=50.0 / math.radians(10), angle=math.radians(10))))
    assert got["road_bend"] == "straight"


def test_the_turn_inside_a_junction_is_not_the_road_bending():
    # The route turns left inside a junction 20 m ahead: the road up to it is straight,
    # and the junction is asked about instead.
    junction = rectangle(20.0, 40.0, -10.0, 10.0)
    got = answers(
        row(bending(+1.0, start=25.0, radius=10.0, angle=math.radians(90)), intersections=[junction])
    )
    assert got["road_bend"] == "straight"
    assert got["junction_distance"] == "15 to 30 m"


def test_a_junction_right_ahead_leaves_out_the_bend_question():
    got = answers(row(straight(), intersections=[rectangle(4.0, 24.0, -10.0, 10.0)]))
    assert "road_bend" not in got
    assert got["junction_distance"] == "under 15 m"


def test_junction_exits_come_from_the_lanes_leaving_it():
    junction = rectangle(20.0, 40.0, -10.0, 10.0)
    lanes = [
        [[30.0, 10.0], [30.0, 60.0]],  # leaves to the north: left
        [[40.0, -1.5], [90.0, -1.5]],  # leaves ahead: straight
        [[20.0, 1.5], [-30.0, 1.5]],  # back along our own road: not a way out
        [[20.0, -1.5], [40.0, -1.5]],  # a connector through the junction
        [[30.0, -60.0], [30.0, -10.0]],  # arrives from the south, leaves nothing
    ]
    got = answers(row(straight(), intersections=[junction], lanes=lanes))
    assert got["junction_exits"] == "left and straight"
    assert got["junction_distance"] == "15 to 30 m"


# ---------------------------------------------------------------------------- agents
def test_a_car_20_m_ahead_in_our_path_is_a_lead_at_40_m_it_is_not():
    near = answers(row(agents=[("vehicle", box(20.0, 0.3))]))
    assert near["lead_vehicle"] == "yes"
    assert near["lead_gap"] == "20 to 30 m"
    far = answers(row(agents=[("vehicle", box(40.0, 0.0))]))
    assert far["lead_vehicle"] == "no"
    assert far["lead_gap"] == "30 to 60 m"


def test_cars_beside_or_behind_the_path_and_pedestrians_are_not_leads():
    beside = answers(row(agents=[("vehicle", box(15.0, 3.5)), ("vehicle", box(-10.0, 0.0))]))
    assert beside["lead_vehicle"] == "no"
    assert "lead_gap" not in beside
    walker = answers(row(agents=[("pedestrian", box(15.0, 0.0))]))
    assert walker["lead_vehicle"] == "no"
    assert walker["pedestrian"] == "yes"


def test_the_lead_follows_the_route_around_a_bend():
    # 4 m to the left of the ego's heading, but on the route's curve: in our path
    route = bending(+1.0, start=5.0, radius=30.0, angle=math.radians(90))
    theta = math.radians(30)
    point = (5.0 + 30.0 * math.sin(theta), 30.0 * (1 - math.cos(theta)))  # 20.7 m along the route
    got = answers(row(route, agents=[("vehicle", box(*point, heading=theta))]))
    assert got["lead_vehicle"] == "yes"
    assert got["lead_gap"] == "20 to 30 m"


def test_a_pedestrian_crossing_into_the_path_later_counts():
    crossing = box(20.0, -8.0)
    crossing[:, 1] = np.linspace(-8.0, 0.0, 9)  # reaches the path within 4 s
    assert answers(row(agents=[("pedestrian", crossing)]))["pedestrian"] == "yes"
    assert answers(row(agents=[("pedestrian", box(20.0, -8.0))]))["pedestrian"] == "no"


# ---------------------------------------------------------------------------- light and side space
def test_a_red_light_zone_on_our_path_gives_red_and_one_in_another_lane_none():
    ours = rectangle(25.0, 28.0, -1.8, 1.8)
    other = rectangle(25.0, 28.0, 2.0, 5.0)
    assert answers(row(red_lights=[ours]))["traffic_light"] == "red"
    assert answers(row(red_lights=[other]))["traffic_light"] == "none"
    assert (
        answers(row(red_lights=[rectangle(70.0, 73.0, -1.8, 1.8)]))["traffic_light"] == "none"
    )  # beyond 60 m
    # The question is about the light as the camera sees it: red now, not red later.
    later = np.zeros((1, 9), dtype=bool)
    later[0, 4:] = True
    assert answers(row(red_lights=[ours]) | {"red_light_states": later})["traffic_light"] == "none"
    assert answers(row(red_lights=[ours]) | {"red_light_states": ~later})["traffic_light"] == "red"


def test_side_space_reads_the_drivable_area_on_each_side():
    road = rectangle(-30.0, 120.0, -2.0, 6.0)  # our lane and one to the left
    got = answers(row(drivable=[road]))
    assert (got["side_space_left"], got["side_space_right"]) == ("yes", "no")


def test_a_row_without_route_or_map_asks_nothing_it_cannot_answer():
    assert driving_qa(row(route=np.zeros((0, 2)))) == []
    got = answers(row(route=np.zeros((0, 2)), drivable=[rectangle(-30.0, 120.0, -6.0, 6.0)]))
    assert set(got) == {"side_space_left", "side_space_right"}


# ---------------------------------------------------------------------------- balancing
def test_balance_caps_each_answer_at_the_ratio_and_is_seeded():
    kinds = ["traffic_light"] * 100 + ["road_bend"] * 6
    answers_ = ["none"] * 90 + ["red"] * 10 + ["left", "left", "right", "straight", "straight", "straight"]
    keep = balance_pairs(kinds, answers_, max_ratio=2.0, seed=0)
    counts = Counter((k, a) for k, a, kept in zip(kinds, answers_, keep) if kept)
    assert counts[("traffic_light", "none")] == 20 and counts[("traffic_light", "red")] == 10
    assert counts[("road_bend", "straight")] == 2 and counts[("road_bend", "left")] == 2
    assert np.array_equal(keep, balance_pairs(kinds, answers_, max_ratio=2.0, seed=0))
    assert not np.array_equal(keep, balance_pairs(kinds, answers_, max_ratio=2.0, seed=1))
    assert balance_pairs(kinds, answers_, max_ratio=None, seed=0).all()


def test_balance_keeps_a_kind_with_one_answer_whole():
    keep = balance_pairs(["pedestrian"] * 5, ["no"] * 5, max_ratio=1.0, seed=0)
    assert keep.all()
    with pytest.raises(ValueError, match="max_ratio"):
        balance_pairs(["pedestrian"], ["no"], max_ratio=0.5, seed=0)


# ---------------------------------------------------------------------------- the synthetic world
def test_answers_agree_with_the_synthetic_world_that_drew_the_scene():
    from read_vla.data.synthetic import SyntheticConfig, make_scene
    from read_vla.data.synthetic.world import sample_world

    config = SyntheticConfig()
    seen = Counter()
    for seed in range(40):
        world = sample_world(np.random.default_rng(seed), config)  # the world make_scene(seed) draws first
        got = answers(make_scene(seed, config))
        assert (got["traffic_light"] == "red") == bool(world.red_light), seed
        if world.road_map.junction is not None and "junction_exits" in got:
            arms = world.road_map.junction.arms
            ways = [t for t, arm in (("left", "N"), ("straight", "E"), ("right", "S")) if arm in arms]
            assert got["junction_exits"].replace(",", "").replace(" and", "").split() == ways, seed
            seen["exits"] += 1
        seen.update(got.keys())
    assert seen["exits"] >= 10
    assert set(GATED_KINDS) <= set(seen) and set(seen) <= set(QUESTION_KINDS) | {"exits"}


# ---------------------------------------------------------------------------- the builder
@pytest.fixture(scope="module")
def grouped_scenes(tmp_path_factory):
    """A small synthetic scene dataset with counterfactual groups (intersections only)."""
    from read_vla.data.builders import build_synthetic
    from read_vla.data.synthetic import SyntheticConfig

    root = tmp_path_factory.mktemp("qa_scenes") / "scenes"
    config = SyntheticConfig(layout_weights=(0.0, 0.0, 0.5, 0.5), counterfactual_prob=1.0)
    build_synthetic(root, 16, val_fraction=0.2, test_fraction=0.2, config=config, progress=False)
    return root


def test_the_builder_round_trips_each_scene_s_questions(grouped_scenes, tmp_path):
    import datasets

    from read_vla.data.io import load_scenes
    from read_vla.data.qa_builder import build_driving_qa, load_driving_qa

    report = build_driving_qa(grouped_scenes, tmp_path / "qa", max_answer_ratio=None, progress=False)
    qa = load_driving_qa(tmp_path / "qa")
    scenes, _ = load_scenes(grouped_scenes)
    assert set(qa) == set(scenes) == set(report.split_sizes)
    for split in qa:
        by_token = {row["token"]: row for row in scenes[split]}
        groups = [by_token[token]["group_id"] for token in qa[split]["token"]]
        assert len([g for g in groups if g]) == len({g for g in groups if g})  # one row per group
        assert any(g for g in groups) or split != "train"
        raw = scenes[split].cast_column("image", datasets.Image(decode=False))
        images = dict(zip(raw["token"], raw["image"]))
        for row in qa[split].cast_column("image", datasets.Image(decode=False)):
            expected = driving_qa(by_token[row["token"]])
            assert row["kinds"] == [p.kind for p in expected]
            assert row["answers"] == [p.answer for p in expected]
            assert row["questions"] == [QUESTIONS[k] for k in row["kinds"]]
            assert row["image"]["bytes"] == images[row["token"]]["bytes"]  # stored as is
    counts = json.loads((tmp_path / "qa" / "qa_build.json").read_text())["answer_counts"]
    assert counts == report.answer_counts
    assert sum(counts["train"]["traffic_light"].values()) == report.split_sizes["train"]


def test_the_builder_balances_and_is_deterministic(grouped_scenes, tmp_path):
    from read_vla.data.qa_builder import build_driving_qa, load_driving_qa

    a = build_driving_qa(grouped_scenes, tmp_path / "a", max_answer_ratio=1.0, seed=3, progress=False)
    b = build_driving_qa(grouped_scenes, tmp_path / "b", max_answer_ratio=1.0, seed=3, progress=False)
    assert a.answer_counts == b.answer_counts
    assert (
        load_driving_qa(tmp_path / "a", "train")["answers"]
        == load_driving_qa(tmp_path / "b", "train")["answers"]
    )
    for kinds in a.answer_counts.values():
        for answers_ in kinds.values():
            assert len(set(answers_.values())) == 1  # ratio 1: every answer of a kind equally often


def test_the_builder_refuses_an_existing_output_and_bad_input(grouped_scenes, tmp_path):
    from read_vla.data.qa_builder import build_driving_qa, load_driving_qa

    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError, match="--overwrite"):
        build_driving_qa(grouped_scenes, tmp_path / "taken", progress=False)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        build_driving_qa(tmp_path / "missing", tmp_path / "out", progress=False)
    with pytest.raises(ValueError, match="unknown question kind"):
        build_driving_qa(grouped_scenes, tmp_path / "out", kinds=["weather"], progress=False)
    with pytest.raises(FileNotFoundError, match="build_driving_qa.py"):
        load_driving_qa(grouped_scenes)  # a scene dataset is not a QA dataset
    assert not (tmp_path / "out").exists()


def test_a_row_with_a_broken_route_is_named_and_nothing_is_written(grouped_scenes, tmp_path):
    import shutil

    from read_vla.data.io import load_scenes
    from read_vla.data.qa_builder import build_driving_qa

    splits, _ = load_scenes(grouped_scenes)
    token = splits["train"][2]["token"]
    splits["train"] = splits["train"].map(
        lambda row, i: {"route": [[float("nan"), 0.0]] * 3 if i == 2 else row["route"]},
        with_indices=True,
        features=splits["train"].features,
    )
    broken = tmp_path / "broken"
    splits.save_to_disk(str(broken))
    shutil.copy(grouped_scenes / "statistics.json", broken / "statistics.json")
    with pytest.raises(ValueError, match=rf"split 'train', row 2, token '{token}'.*route"):
        build_driving_qa(broken, tmp_path / "qa", progress=False)
    assert not (tmp_path / "qa").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["broken"]  # no temporary folder left either


def test_the_command_line_builds_and_reports(grouped_scenes, tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "data_prep" / "build_driving_qa.py"
    spec = importlib.util.spec_from_file_location("build_driving_qa", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "qa"
    assert module.main(["--scenes", str(grouped_scenes), "--out", str(out), "--no-progress"]) == 0
    assert "wrote driving QA" in capsys.readouterr().out
    assert module.main(["--scenes", str(grouped_scenes), "--out", str(out), "--no-progress"]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
