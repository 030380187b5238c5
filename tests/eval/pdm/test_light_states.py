"""Red lights over time: the scored plans see the logged state of each 0.1 s step, PDM-Closed
the lights of t = 0 (navsim metric_cache_processor.py, pdm_observation.py)."""

from __future__ import annotations

import numpy as np
import pytest

from read_vla.eval.pdm import score_scene
from read_vla.eval.pdm.planner import idm_proposals
from read_vla.eval.pdm.scene import build_map, forecast_observation, logged_red_lights, slice_of_step
from read_vla.eval.pdm.score import PreparedScene
from read_vla.eval.pdm.simulation import initial_state

from .conftest import rect, road_row, straight_plan

# At a steady 10 m/s the ego box (front 4.049 m, rear 1.127 m from the rear axle) first touches
# a zone over x in [30, 33] at t = 2.6 s (step 26) and leaves it after t = 3.4 s (step 34):
# steps 26 .. 34 fall in slices 5 (2.5 .. 2.9 s) and 6 (3.0 .. 3.4 s).
ZONE = rect(30.0, 33.0, -1.75, 1.75)


def _row_with_light(red_slices) -> dict:
    states = np.zeros((1, 9), dtype=bool)
    states[0, list(red_slices)] = True
    return road_row(red_lights=[ZONE]) | {"red_light_states": states}


def _tlc(row) -> float:
    return score_scene(straight_plan(10.0), row, "v2", human_penalty_filter=False)["traffic_light_compliance"]


def test_each_slice_holds_for_the_five_steps_up_to_the_next():
    slices = slice_of_step(50)
    np.testing.assert_array_equal(slices[:11], [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2])
    assert slices[40] == 8 and slices[39] == 7 and (slices[40:] == 8).all()
    lights = logged_red_lights(_row_with_light([0, 1, 2]), 40)
    np.testing.assert_array_equal(np.flatnonzero(lights.red[0]), np.arange(15))  # red until 1.5 s


@pytest.mark.parametrize(
    ("red_slices", "expected"),
    [
        (range(9), 0.0),  # red throughout
        (range(5), 1.0),  # red until 2.5 s, green when the ego gets there at 2.6 s
        (range(6), 0.0),  # red until 3.0 s: the ego enters on red
        (range(7, 9), 1.0),  # green now, red from 3.5 s: the ego has left by 3.4 s
        (range(6, 9), 0.0),  # red from 3.0 s: the ego is still in the zone
        ([5], 0.0),  # red for 2.5 .. 3.0 s only
    ],
)
def test_traffic_light_compliance_counts_the_zone_only_while_it_is_red(red_slices, expected):
    assert _tlc(_row_with_light(red_slices)) == expected


def test_a_row_without_light_states_keeps_its_lights_red_throughout():
    row = road_row(red_lights=[ZONE])
    assert "red_light_states" not in row
    assert _tlc(row) == 0.0
    assert _tlc(_row_with_light(range(5))) == 1.0  # the same light, green from 2.5 s


def test_pdm_closed_plans_with_the_lights_of_t0_for_the_whole_horizon():
    # Red now, green from 0.5 s: PDM-Closed still stops for it; green now, red from 0.5 s: it
    # drives on (NAVSIM gives it only the current frame's lights).
    red_now = PreparedScene(_row_with_light([0]), "v2").pdm_closed_states
    green_now = PreparedScene(_row_with_light(range(1, 9)), "v2").pdm_closed_states
    front = 4.049
    assert red_now[-1, 0] + front < 30.0 and red_now[-1, 3] < 5.0  # braking, still short of the zone
    assert green_now[-1, 0] > 35.0
    # The plan driving through on green scores TLC 1 and full progress against it.
    out = score_scene(straight_plan(10.0), _row_with_light([0]), "v2", human_penalty_filter=False)
    assert out["traffic_light_compliance"] == 1.0 and out["ego_progress"] == 1.0


def test_pdm_closed_does_not_stop_for_a_red_zone_the_ego_lies_within():
    # pdm_observation.py ``update``: a red light whose polygon holds the whole ego box at t = 0
    # is a collided token; the lead-agent search skips it. One that only overlaps the box is not.
    start = initial_state([10.0, 0.0], [0.0, 0.0])

    def full_speed_end(zone) -> float:
        row = road_row(red_lights=[zone])
        proposals = idm_proposals(start, build_map(row), forecast_observation(row))
        return float(proposals[4, -1, 0])  # the centreline at the full speed limit

    assert full_speed_end(rect(-3.0, 40.0, -1.75, 1.75)) > 39.0  # holds the ego box (-1.13 .. 4.05 m)
    # Overlapping it only: a stop zone (its centroid 21.5 m ahead) braked for at 3 m/s^2 from
    # the first step (10 m/s stops in about 17 m).
    assert full_speed_end(rect(3.0, 40.0, -1.75, 1.75)) < 18.0
