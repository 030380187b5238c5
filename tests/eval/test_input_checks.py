"""The input checks' summary lines (n/a, never nan)."""

from __future__ import annotations

from read_vla.eval.input_checks import format_input_checks


def test_the_input_checks_say_n_a_where_the_rows_hold_nothing_to_measure():
    nan = float("nan")
    sensitivity = {
        "ade_own_image": 1.0,
        "ade_shuffled_image": 1.5,
        "ade_ratio": 1.5,
        "risk_state_spread": 0.1,
        "final_gap": 0.07,
        "num_turning": 0,
        "final_gap_turning": nan,
    }
    results = {
        "sensitivity": {"model": sensitivity},
        "planners": {"model": {"command_following": nan, "ade_turning": nan}, "constant_velocity": {}},
        "field": {
            "model": {"auroc_non_drivable": 0.9, "auroc_agent": nan, "relative_spread": 0.2},
            "scene_blind_reference": {"auroc_non_drivable": 0.8, "auroc_agent": nan},
        },
    }
    text = format_input_checks(results)
    assert "nan" not in text
    assert "following n/a (no counterfactual groups in these rows)" in text
    assert "turning scenes: none in these rows" in text
    assert "agents n/a (no agents on the road) (scene-blind n/a)" in text
    sensitivity.update(num_turning=3, final_gap_turning=4.0)
    results["planners"]["model"].update(command_following=0.9, ade_turning=1.2, fde_lateral_turning=0.8)
    text = format_input_checks(results)
    assert "on 3 turning scenes 4.00 m; following 0.900 (a command-blind plan: n/a)" in text
    assert "turning scenes: ADE 1.200 m, constant velocity n/a; final lateral error 0.80 m" in text
