"""The PDM score on hand-built scenes with known answers (NAVSIM's rules, NAVSIM_SCORING_FACTS.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from read_vla.eval import (
    OpenLoopScorer,
    PDMScorer,
    PlannerRun,
    scene_from_row,
    score_dataset,
    score_planners,
    score_scene,
)
from read_vla.eval.pdm import simulate_plans
from read_vla.eval.pdm.simulation import initial_state

from .conftest import T, rect, road_row, straight_plan

BINARY_V1 = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "time_to_collision_within_bound",
    "comfort",
)
BINARY_V2 = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
)


def test_lane_keeping_on_an_empty_road_passes_every_binary_metric():
    row = road_row()
    plan = straight_plan(10.0)
    v1 = score_scene(plan, row, "v1")
    v2 = score_scene(plan, row, "v2")
    assert all(v1[k] == 1.0 for k in BINARY_V1)
    assert all(v2[k] == 1.0 for k in BINARY_V2)
    assert math.isnan(v2["two_frame_extended_comfort"])
    # PDM-Closed drives the same road at the same 10 m/s limit: the plan keeps its progress.
    assert v1["ego_progress"] > 0.97 and v1["score"] > 0.99
    assert v2["score"] == pytest.approx((5 * v2["ego_progress"] + 5 + 2 + 2) / 14)


def test_leaving_the_road_fails_dac_and_zeroes_the_score():
    plan = straight_plan(10.0, y=-np.clip(T - 0.5, 0, 2) * 3.0)  # ends 6 m right of a 1.75 m edge
    for version in ("v1", "v2"):
        out = score_scene(plan, road_row(), version, human_penalty_filter=False)
        assert out["drivable_area_compliance"] == 0.0 and out["score"] == 0.0
    # DDC fails too: the centre leaves every on-route lane for more than 6 m in a second.
    assert score_scene(plan, road_row(), "v2")["driving_direction_compliance"] == 0.0


def test_driving_into_a_stopped_car_is_an_at_fault_collision():
    row = road_row(agents=[{"box": (25.0, 0.0, 0.0, 4.5, 1.9)}])
    out = score_scene(straight_plan(10.0), row, "v1", human_penalty_filter=False)
    assert out["no_at_fault_collisions"] == 0.0 and out["score"] == 0.0
    # A static object (not a vehicle) costs half.
    row = road_row(agents=[{"box": (25.0, 0.0, 0.0, 1.0, 1.0), "type": "traffic_cone"}])
    assert (
        score_scene(straight_plan(10.0), row, "v1", human_penalty_filter=False)["no_at_fault_collisions"]
        == 0.5
    )


def test_rear_ended_while_stopped_is_not_at_fault():
    # The ego waits; a car 12 m behind comes on at 6 m/s and runs into it after about 1.3 s.
    row = road_row(speed=0.0, agents=[{"box": (-12.0, 0.0, 0.0, 4.5, 1.9), "velocity": (6.0, 0.0)}])
    out = score_scene(np.zeros((8, 3)), row, "v1", human_penalty_filter=False)
    assert out["no_at_fault_collisions"] == 1.0


def test_hard_braking_fails_comfort():
    row = road_row(speed=12.0)
    assert (
        score_scene(straight_plan(12.0, accel=-8.0), row, "v1", human_penalty_filter=False)["comfort"] == 0.0
    )
    assert (
        score_scene(straight_plan(12.0, accel=-0.5), row, "v1", human_penalty_filter=False)["comfort"] == 1.0
    )


def test_half_the_reference_speed_gets_about_half_the_progress():
    row = road_row(speed=10.0)
    half = score_scene(straight_plan(5.0), row, "v2", human_penalty_filter=False)
    full = score_scene(straight_plan(10.0), row, "v2", human_penalty_filter=False)
    # The tracker starts at 10 m/s and needs a moment to slow down, so a little over half.
    assert 0.45 < half["ego_progress"] < 0.65
    assert full["ego_progress"] > 0.97


def test_tracker_flattens_a_one_second_lane_change():
    plan = straight_plan(10.0, y=3.5 * np.clip(T / 1.0, 0, 1))
    states = simulate_plans(plan[None], initial_state([10.0, 0.0], [0.0, 0.0]))[0]
    # NAVSIM: a 1 s lane change overshoots the target lane by about 0.6 m and lags the plan.
    assert states[10, 1] < 1.0  # at 1 s the plan is already in the next lane
    assert 3.9 < states[:, 1].max() < 4.4
    # Braking 12 -> 0 m/s in 1.5 s reaches only about -7.3 m/s^2 and stops about 5 m late.
    braking = straight_plan(12.0, accel=-8.0)
    states = simulate_plans(braking[None], initial_state([12.0, 0.0], [0.0, 0.0]))[0]
    assert -7.8 < states[:, 5].min() < -7.0
    assert 4.0 < states[-1, 0] - braking[-1, 0] < 6.0


def test_red_light_fails_traffic_light_compliance():
    row = road_row(red_lights=[rect(25.0, 28.0, -1.75, 1.75)])
    out = score_scene(straight_plan(10.0), row, "v2", human_penalty_filter=False)
    assert out["traffic_light_compliance"] == 0.0 and out["score"] == 0.0
    stopping = score_scene(straight_plan(10.0, accel=-3.0), row, "v2", human_penalty_filter=False)
    assert stopping["traffic_light_compliance"] == 1.0


def test_human_penalty_filter_forgives_what_the_expert_fails():
    row = road_row(agents=[{"box": (25.0, 0.0, 0.0, 4.5, 1.9)}])  # the logged expert drives into it
    assert (
        score_scene(straight_plan(10.0), row, "v1", human_penalty_filter=True)["no_at_fault_collisions"]
        == 1.0
    )


def test_dataset_score_is_the_mean_of_per_scene_products():
    rows = [road_row(token="a"), road_row(token="b", agents=[{"box": (25.0, 0.0, 0.0, 4.5, 1.9)}])]
    plans = {"a": straight_plan(10.0), "b": straight_plan(10.0)}
    table = score_dataset(plans, rows, "v1", human_penalty_filter=False, progress=False)
    means = table.means()
    assert table.tokens == ["a", "b"]
    assert means["score"] == pytest.approx(table.columns["score"].mean())
    assert means["score"] == pytest.approx(table.columns["score"][0] / 2)
    # Not the product of the mean sub-scores (NC's mean is 0.5 and the product would be ~0.5).
    assert means["no_at_fault_collisions"] == 0.5 and means["score"] < 0.51


def test_v2_finds_the_previous_frame_for_extended_comfort(tmp_path):
    rows = [road_row(token="t0", timestamp=0), road_row(token="t1", timestamp=500_000)]
    smooth = {"t0": straight_plan(10.0), "t1": straight_plan(10.0)}
    table = score_dataset(smooth, rows, "v2", progress=False)
    ec = table.columns["two_frame_extended_comfort"]
    assert math.isnan(ec[0]) and ec[1] == 1.0
    jerky = {"t0": straight_plan(10.0, accel=-4.0), "t1": straight_plan(10.0, accel=1.5)}
    assert score_dataset(jerky, rows, "v2", progress=False).columns["two_frame_extended_comfort"][1] == 0.0
    path = table.to_csv(tmp_path / "scores.csv")
    assert path.read_text().splitlines()[0].startswith("token,no_at_fault_collisions")
    with pytest.raises(FileExistsError):
        table.to_csv(path)


def test_pdm_scorer_plugs_into_score_planners_and_is_the_headline_score():
    rows = [road_row(token="a"), road_row(token="b")]
    scenes = [scene_from_row(r) for r in rows]
    plans = np.stack([straight_plan(10.0)] * 2)
    runs = [PlannerRun("plan", plans)]
    results = score_planners(runs, scenes, version=None, scorers=[PDMScorer("v2")]).results()
    entry = results["planners"]["plan"]
    assert entry["epdms"] > 0.9 and entry["no_at_fault_collisions"] == 1.0
    # The same scorer as the headline: the same values, first, with the version named on top.
    headline = score_planners(runs, scenes, version="v2", progress=False)
    assert headline.subscores == list(PDMScorer("v2").subscores)
    columns = headline.per_scene["plan"]
    assert list(columns)[:10] == ["epdms", *PDMScorer("v2").subscores]
    table = score_dataset(plans, rows, "v2", progress=False)
    np.testing.assert_array_equal(columns["epdms"], table.columns["score"])
    means = headline.results()
    assert means["version"] == "v2" and means["score"] == "epdms"
    np.testing.assert_equal({k: means["planners"]["plan"][k] for k in entry}, entry)  # NaN: NaN


def test_scene_without_a_map_is_not_judged_and_bad_plans_are_refused():
    row = road_row()
    row["drivable_area"] = []
    assert all(math.isnan(v) for v in score_scene(straight_plan(10.0), row).values())
    with pytest.raises(ValueError, match=r"\(8, 3\)"):
        score_scene(np.zeros((6, 3)), road_row())
    with pytest.raises(ValueError, match="version"):
        score_scene(straight_plan(10.0), road_row(), version="v3")


def test_ttc_looks_ahead_and_v2_stops_at_three_point_one_seconds():
    # A parked car whose rear is at 47.75 m: the plan's front bumper reaches 44 m at 4 s, so
    # only the 0.9 s look-ahead of the last second meets it; v2 checks steps up to 3.1 s only.
    row = road_row(agents=[{"box": (50.0, 0.0, 0.0, 4.5, 1.9)}])
    plan = straight_plan(10.0)
    v1 = score_scene(plan, row, "v1", human_penalty_filter=False)
    v2 = score_scene(plan, row, "v2", human_penalty_filter=False)
    assert v1["no_at_fault_collisions"] == 1.0 and v1["time_to_collision_within_bound"] == 0.0
    assert v2["no_at_fault_collisions"] == 1.0 and v2["time_to_collision_within_bound"] == 1.0
    # Closer, the car is in reach of the look-ahead within 3.1 s too.
    row = road_row(agents=[{"box": (40.0, 0.0, 0.0, 4.5, 1.9)}])
    assert score_scene(plan, row, "v2", human_penalty_filter=False)["time_to_collision_within_bound"] == 0.0


def test_lateral_collision_is_at_fault_only_across_lanes():
    # A car alongside in the left lane (its rear behind the ego's front bumper) drifts into the ego's lane.
    def drifting(speed_y):
        return road_row(agents=[{"box": (1.0, 3.5, 0.0, 4.5, 1.9), "velocity": (10.0, speed_y)}])

    plan = straight_plan(10.0)
    # The boxes do meet: by 4 s the car's right side is 0.6 m inside the ego's lane.
    scene = scene_from_row(drifting(-0.5))
    assert OpenLoopScorer()(plan[None], [scene])["collision"][0] == 1.0
    hit = score_scene(plan, drifting(-0.5), "v1", human_penalty_filter=False)
    assert hit["no_at_fault_collisions"] == 1.0  # the ego keeps its lane: the other car is at fault
    straddling = straight_plan(10.0, y=np.full(8, 1.5))  # the ego rides on the lane line
    hit = score_scene(straddling, drifting(-0.5), "v1", human_penalty_filter=False)
    assert hit["no_at_fault_collisions"] == 0.0


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_a_group_of_plans_scores_as_each_plan_alone(version):
    """Shared preparation, batched simulation, EP normalised per plan: the same numbers as one by one."""
    from read_vla.data.synthetic import make_scene
    from read_vla.eval.pdm import score_group

    lead = {"box": (25.0, 0.0, 0.0, 4.5, 2.0), "velocity": (6.0, 0.0)}
    scenes = [road_row(agents=[lead]), make_scene(3), make_scene(11)]
    rng = np.random.default_rng(0)
    for scene in scenes:
        expert = np.asarray(scene["trajectory"], dtype=np.float64)
        plans = [expert, straight_plan(0.0), straight_plan(20.0), straight_plan(10.0, y=np.linspace(0, 6, 8))]
        plans += [expert + rng.normal(0.0, [0.8, 0.8, 0.05], size=(8, 3)) for _ in range(4)]
        group = score_group(np.stack(plans), scene, version)
        for plan, scores in zip(plans, group):
            alone = score_scene(plan, scene, version)
            assert scores.keys() == alone.keys()
            np.testing.assert_allclose([scores[k] for k in alone], list(alone.values()), rtol=0, atol=1e-12)
        assert len({round(g["score"], 6) for g in group}) > 1  # the group's plans are told apart


def test_a_group_is_refused_unless_it_is_plans_of_eight_poses():
    from read_vla.eval.pdm import score_group

    with pytest.raises(ValueError, match=r"trajectories must have shape \(G, 8, 3\), got \(8, 3\)"):
        score_group(straight_plan(10.0), road_row())
    with pytest.raises(ValueError, match="trajectories contain NaN or Inf poses"):
        score_group(np.full((2, 8, 3), np.nan), road_row())
