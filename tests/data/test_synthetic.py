"""The synthetic world: schema rows, determinism, variety, honest commands, consistent ego state."""

from __future__ import annotations

import io
from collections import Counter

import datasets
import numpy as np
import pytest
import torch

from read_vla.conventions import COMMANDS
from read_vla.data.schema import decode_row, encode_row, scene_features, validate_row
from read_vla.data.synthetic import LAYOUTS, CameraConfig, SyntheticConfig, iter_scenes, make_scene
from read_vla.data.synthetic.roads import sample_road_map
from read_vla.field.grid import FieldGrid
from read_vla.field.targets import rasterize_polygons

NUM_SEEDS = 48


@pytest.fixture(scope="module")
def scenes():
    return [make_scene(seed) for seed in range(NUM_SEEDS)]


def _png(image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def test_rows_follow_the_schema(scenes):
    for row in scenes:
        validate_row(row)
        assert row["source"] == "synthetic"
        assert row["image"].size == (256, 128)
        assert row["image"].mode == "RGB"
    dataset = datasets.Dataset.from_list([encode_row(r) for r in scenes[:3]], features=scene_features())
    back = decode_row(dataset[1])
    np.testing.assert_allclose(back["trajectory"], scenes[1]["trajectory"], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(back["image"]), np.asarray(scenes[1]["image"]))
    assert len({row["token"] for row in scenes}) == NUM_SEEDS


def test_same_seed_same_scene(scenes):
    again = make_scene(7)
    first = scenes[7]
    assert _png(again["image"]) == _png(first["image"])
    for name in ("trajectory", "ego_velocity", "ego_acceleration", "non_drivable", "route", "ego_history"):
        np.testing.assert_array_equal(again[name], first[name])
    np.testing.assert_array_equal(again["agents"]["boxes"], first["agents"]["boxes"])
    assert again["agents"]["type"] == first["agents"]["type"]
    assert again["command"] == first["command"]
    assert _png(make_scene(8)["image"]) != _png(first["image"])
    assert [r["token"] for r in iter_scenes(range(3, 5))] == ["synthetic-3", "synthetic-4"]


def test_variety_of_layouts_commands_and_agents(scenes):
    layouts = Counter(
        sample_road_map(np.random.default_rng(seed), SyntheticConfig()).layout for seed in range(40)
    )
    assert set(layouts) == set(LAYOUTS)
    commands = Counter(row["command"] for row in scenes)
    assert set(commands) == set(COMMANDS)
    assert commands["unknown"] < 0.2 * NUM_SEEDS
    types = Counter(kind for row in scenes for kind in row["agents"]["type"])
    assert {"vehicle", "pedestrian", "bicycle", "static_object"} <= set(types)
    assert any(row["red_lights"] for row in scenes)
    assert any(row["intersections"] for row in scenes) and any(not row["intersections"] for row in scenes)
    speeds = [float(row["ego_velocity"][0]) for row in scenes]
    assert min(speeds) < 1.0 and max(speeds) > 10.0


def test_non_drivable_follows_the_cell_centre_rule(scenes):
    grid = FieldGrid()
    for row in scenes[:3]:
        expected = ~rasterize_polygons([torch.as_tensor(p) for p in row["drivable_area"]], grid).numpy()
        np.testing.assert_array_equal(row["non_drivable"], expected)
        assert row["non_drivable"].any() and not row["non_drivable"].all()


def test_map_reaches_100_m_around_the_ego(scenes):
    for row in scenes[:12]:
        points = np.concatenate([np.asarray(p) for p in row["drivable_area"]])
        assert points[:, 0].max() >= 100.0 or np.hypot(*points.T).max() >= 100.0
        route = np.asarray(row["route"])
        assert np.hypot(*(route[-1])) >= 100.0
        assert route[0, 0] < 0.0  # the route starts behind the ego
        assert any(lane["on_route"] for lane in row["lanes"])


def test_ego_state_is_consistent_with_the_expert(scenes):
    for row in scenes:
        v0, a0 = float(row["ego_velocity"][0]), float(row["ego_acceleration"][0])
        trajectory = np.asarray(row["trajectory"])
        # First pose: v0 t + a0 t^2 / 2 at t = 0.5 s, up to how far the acceleration changes
        # within those 0.5 s (under 0.08 m; a constant-velocity rollout misses by up to 0.4 m).
        travelled = np.hypot(*trajectory[0, :2])
        expected = max(v0 * 0.5 + 0.5 * a0 * 0.25, 0.0) if v0 > 0 or a0 > 0 else 0.0
        assert abs(travelled - expected) < 0.08, row["token"]
        # The last history pose, 0.5 s ago, lies behind the ego by the same motion run backwards
        # (a car accelerating from rest stood still before it started): a closed form.
        history = np.asarray(row["ego_history"])
        back = np.hypot(*history[-1, :2])
        if a0 > 0 and v0 < 0.5 * a0:
            expected_back = v0 * v0 / (2 * a0)
        else:
            expected_back = v0 * 0.5 - 0.5 * a0 * 0.25
        assert abs(back - expected_back) < 0.01, row["token"]
        # Poses never step backwards along the heading they start from, nor faster than physics allows.
        poses = np.concatenate([np.zeros((1, 3)), trajectory])
        steps = np.diff(poses[:, :2], axis=0)
        along = steps[:, 0] * np.cos(poses[:-1, 2]) + steps[:, 1] * np.sin(poses[:-1, 2])
        assert (along >= -1e-6).all(), row["token"]
        assert (np.hypot(*steps.T) <= 0.5 * 20.0).all()


def test_agents_move_as_their_velocity_says(scenes):
    for row in scenes:
        boxes = np.asarray(row["agents"]["boxes"])
        velocity = np.asarray(row["agents"]["velocity"])
        if not len(boxes):
            continue
        moved = boxes[:, 1, :2] - boxes[:, 0, :2]  # over the first 0.5 s
        # Constant velocity up to the largest acceleration an agent uses (4.5 m/s^2 when stopping).
        assert (np.linalg.norm(moved - 0.5 * velocity, axis=1) <= 0.5 * 4.5 * 0.25 + 0.05).all(), row["token"]
        assert (boxes[..., 3] > 0).all() and (boxes[..., 4] > 0).all()


def test_commands_on_open_roads_follow_navsim(scenes):
    """Left/right when the route 20 m ahead is at least 2 m to that side (OpenScene's rule)."""
    checked = 0
    for row in scenes:
        if row["intersections"] or row["command"] == "unknown":
            continue
        route = np.asarray(row["route"], dtype=np.float64)
        steps = np.hypot(*np.diff(route, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(steps)])
        # The ego (the origin) projected onto the polyline, segment by segment.
        a, ab = route[:-1], np.diff(route, axis=0)
        t = np.clip(-(a * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
        nearest = np.argmin(np.hypot(*(a + t[:, None] * ab).T))
        s_ego = s[nearest] + t[nearest] * steps[nearest]
        lateral = np.interp(s_ego + 20.0, s, route[:, 1])
        expected = "turn left" if lateral >= 2.0 else "turn right" if lateral <= -2.0 else "go straight"
        assert row["command"] == expected, row["token"]
        checked += 1
    assert checked >= 10


def test_turn_commands_at_intersections_turn_that_way():
    config = SyntheticConfig(
        layout_weights=(0.0, 0.0, 1.0, 1.0),
        red_light_prob=0.0,
        lead_prob=0.0,
        crossing_pedestrian_prob=0.0,
        oncoming_prob=0.0,
        stopped_ego_prob=0.0,
        junction_distance=(2.0, 6.0),
        unknown_command_prob=0.0,
    )
    seen = Counter()
    for seed in range(24):
        row = make_scene(seed, config)
        x, y, heading = (float(v) for v in row["trajectory"][-1])
        seen[row["command"]] += 1
        if row["command"] == "turn left":
            assert y > 2.0 and heading > 0.5, (seed, x, y, heading)
        elif row["command"] == "turn right":
            assert y < -2.0 and heading < -0.5, (seed, x, y, heading)
        else:
            assert abs(y) < 0.5 and abs(heading) < 0.05, (seed, x, y, heading)
    assert set(seen) == {"turn left", "go straight", "turn right"}


def test_red_light_stops_the_expert_before_its_zone():
    config = SyntheticConfig(
        layout_weights=(0.0, 0.0, 1.0, 1.0), red_light_prob=1.0, unknown_command_prob=0.0
    )
    stopped = 0
    for seed in range(20):
        row = make_scene(seed, config)
        if not row["red_lights"]:
            continue  # too close to stop when the light turned: it goes through
        zone = np.asarray(row["red_lights"][0])
        trajectory = np.asarray(row["trajectory"])
        # The front bumper (4.05 m ahead of the rear axle) never enters the stop zone.
        assert (trajectory[:, 0] + 4.049 < zone[:, 0].min() + 1e-3).all(), seed
        stopped += 1
    assert stopped >= 10


def test_invalid_seed_and_config_are_rejected():
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        make_scene(-1)
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        make_scene("3")
    with pytest.raises(ValueError, match=r"SyntheticConfig.lane_width must start at >= 2.6 m"):
        SyntheticConfig(lane_width=(2.0, 3.0))
    with pytest.raises(ValueError, match=r"SyntheticConfig.red_light_prob must lie in \[0, 1\], got 1.5"):
        SyntheticConfig(red_light_prob=1.5)
    with pytest.raises(ValueError, match=r"SyntheticConfig.layout_weights must be 4 non-negative weights"):
        SyntheticConfig(layout_weights=(1.0, 0.0))
    with pytest.raises(ValueError, match=r"SyntheticConfig.curve_radius must be a range \(low, high\)"):
        SyntheticConfig(curve_radius=(200.0, 100.0))
    with pytest.raises(
        ValueError, match=r"CameraConfig.width must be an integer in \[16, 4096\] pixels, got 8"
    ):
        CameraConfig(width=8)


def test_image_size_follows_the_camera():
    config = SyntheticConfig(camera=CameraConfig(width=64, height=32), supersample=1)
    image = make_scene(3, config)["image"]
    assert image.size == (64, 32)
    pixels = np.asarray(image)
    assert pixels.std() > 5.0  # sky, road and objects, not one flat colour


def _first_group(config: SyntheticConfig, seeds=range(40)):
    from read_vla.data.synthetic import make_scene_group

    for seed in seeds:
        rows = make_scene_group(seed, config)
        if len(rows) > 1:
            return seed, rows
    raise AssertionError("no counterfactual group in the seeds tried")


def test_counterfactual_group_shares_the_scene_and_differs_in_command_and_expert():
    config = SyntheticConfig(layout_weights=(0, 0, 0.5, 0.5), counterfactual_prob=1.0)
    seed, rows = _first_group(config)
    first = rows[0]
    assert make_scene(seed, config)["token"] == first["token"] == f"synthetic-{seed}"
    assert {row["group_id"] for row in rows} == {f"synthetic-{seed}"}
    assert len({row["token"] for row in rows}) == len(rows)
    assert len({row["command"] for row in rows}) == len(rows)  # one branch each, never "unknown"
    for row in rows:
        validate_row(row)
        assert _png(row["image"]) == _png(first["image"])
        for name in ("ego_velocity", "ego_acceleration", "ego_history", "non_drivable"):
            np.testing.assert_array_equal(row[name], first[name])
        np.testing.assert_array_equal(row["agents"]["boxes"], first["agents"]["boxes"])
    ends = np.stack([row["trajectory"][-1] for row in rows])
    assert np.linalg.norm(ends[1:, :2] - ends[0, :2], axis=1).min() > 0.1  # their own experts
    for row in rows:  # each expert goes its command's way (or waits, at a red light)
        heading = row["trajectory"][-1, 2]
        if row["command"] == "turn left":
            assert heading >= -1e-3
        elif row["command"] == "turn right":
            assert heading <= 1e-3


def test_counterfactual_groups_are_off_when_asked():
    from read_vla.data.synthetic import make_scene_group

    config = SyntheticConfig(layout_weights=(0, 0, 0.5, 0.5), counterfactual_prob=0.0)
    assert all(len(make_scene_group(seed, config)) == 1 for seed in range(12))
    assert make_scene(0, config)["group_id"] == ""


def test_near_junction_scenes_turn_within_the_horizon():
    near = SyntheticConfig(layout_weights=(0, 0, 0.5, 0.5), near_junction_prob=1.0, counterfactual_prob=0.0)
    far = SyntheticConfig(layout_weights=(0, 0, 0.5, 0.5), near_junction_prob=0.0, counterfactual_prob=0.0)

    def turning_share(config):
        rows = [make_scene(seed, config) for seed in range(30)]
        turns = [r for r in rows if r["command"] in ("turn left", "turn right")]
        return np.mean([abs(r["trajectory"][-1, 2]) > 0.3 for r in turns])

    assert turning_share(near) > turning_share(far) + 0.2
