"""ScoreReport: means over judged scenes, the worst scenes, the refinement pairs, the CSV."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from read_vla.eval.report import PlannerRun, ScoreReport, risk_failure_auroc


def _report():
    plans = np.zeros((3, 8, 3))
    runs = {
        "a": PlannerRun("a", plans, plan_seconds=0.3),
        "a+refine": PlannerRun(
            "a+refine", plans, plan_seconds=0.6, base="a", refined=np.array([1, 0, 1], bool)
        ),
    }
    per_scene = {
        "a": {"pdms": np.array([0.5, 0.0, np.nan]), "ego_progress": np.array([0.5, 1.0, np.nan])},
        "a+refine": {"pdms": np.array([0.9, 0.0, 0.3]), "ego_progress": np.array([1.0, 1.0, 0.3])},
    }
    return ScoreReport(["t0", "t1", "t2"], "v1", per_scene, runs, ["ego_progress"])


def test_means_skip_unjudged_scenes_and_pairs_name_both_planners():
    report = _report()
    means = report.means("a")
    assert means["pdms"] == 0.25 and means["pdms_num_scenes"] == 2 and means["num_scenes"] == 3
    assert means["plan_time_ms"] == 100.0
    pair = report.results()["refinement"]["a"]
    assert pair["refined_planner"] == "a+refine" and pair["refined_scenes"] == 2
    assert pair["pdms_before"] == 0.25 and pair["pdms_after"] == pytest.approx(0.4)


def test_risk_failure_auroc_ranks_the_plans_that_fail():
    risk = np.array([0.9, 0.1, 0.5, 0.2, np.nan, 0.3])
    collision = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    offroad = np.array([0.0, 0.0, 1.0, 0.0, 0.0, np.nan])
    # Judged: scenes 0-3 (4 has no risk, 5 no off-road); failures 0 and 2 (0.9, 0.5) above
    # both others (0.1, 0.2): a perfect ranking.
    assert risk_failure_auroc(risk, collision, offroad) == 1.0
    # Swap one: the failing 0.5 now below a clean 0.6 -> 3 of the 4 pairs ordered.
    assert risk_failure_auroc(np.array([0.9, 0.1, 0.5, 0.6]), collision[:4], offroad[:4]) == 0.75
    # A field that is the same along every plan says nothing: ties count one half.
    assert risk_failure_auroc(np.full(4, 0.3), collision[:4], offroad[:4]) == 0.5
    assert np.isnan(risk_failure_auroc(risk[:4], np.zeros(4), np.zeros(4)))  # nothing fails
    report = _report()
    report.per_scene["a"].update(
        mean_risk=np.array([0.2, 0.8, 0.4]), collision=np.array([0.0, 1.0, 0.0]), offroad=np.zeros(3)
    )
    assert report.means("a")["risk_failure_auroc"] == 1.0
    assert "risk_failure_auroc" not in report.means("a+refine")  # no risk queried


def test_worst_scenes_put_unjudged_first_then_lowest():
    report = _report()
    assert report.worst_scenes("a", 2) == [2, 1]  # NaN (not judged) first, then the 0
    assert report.worst_scenes("a+refine", 3) == [1, 2, 0]


def test_csv_has_one_row_per_scene_and_planner(tmp_path):
    path = _report().write_csv(tmp_path / "scores.csv")
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    assert [(r["planner"], r["token"]) for r in rows] == [
        (p, t) for p in ("a", "a+refine") for t in ("t0", "t1", "t2")
    ]
    assert rows[2]["pdms"] == "" and rows[3]["pdms"] == "0.9"
    assert "| a | 3 | 0.250 | 0.750 |" in _report().table()
