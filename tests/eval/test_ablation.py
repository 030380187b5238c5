"""The ablation report's arithmetic on fabricated run folders: metrics, intervals, paired differences, tables."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from scipy import stats

from read_vla.eval.ablation import (
    METRICS,
    PER_SCENE,
    AblationReportError,
    baseline_rows,
    format_markdown,
    mean_interval,
    paired_differences,
    run_metrics,
    summarize_variant,
)

TOKENS = ["a", "b", "c", "d"]


def fabricate_run(folder, pdms, *, risk=(0.1, 0.9, 0.2, 0.3), collision=(0, 1, 0, 0), tokens=TOKENS):
    """A run folder as recipes/ablate.py leaves it: the recipe's results and read-vla evaluate's."""
    (folder / "evaluate").mkdir(parents=True)
    recipe = {
        "sensitivity": {"model": {"ade_ratio": 1.5}},
        "planners": {"model": {"command_following": 0.9}},
        "field": {"model": {"auroc_non_drivable": 0.91, "auroc_agent": 0.62}},
    }
    (folder / "eval_results.json").write_text(json.dumps(recipe))
    row = {metric: 0.5 for metric, (source, _) in METRICS.items() if source == "evaluate"}
    evaluation = {
        "planners": {
            "model": {**row, "pdms": float(np.mean(pdms))},
            "constant_velocity": {**row, "pdms": 0.7},
        }
    }
    (folder / "evaluate" / "eval_results.json").write_text(json.dumps(evaluation))
    columns = ["planner", "token", "mean_risk", *dict.fromkeys(PER_SCENE.values())]
    with open(folder / "evaluate" / "scores.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, columns)
        writer.writeheader()
        for n, token in enumerate(tokens):
            values = {column: 0.0 for column in PER_SCENE.values()}
            values.update(pdms=pdms[n], collision=collision[n], ade=1.0 + n)
            writer.writerow({"planner": "model", "token": token, "mean_risk": risk[n], **values})
            writer.writerow({"planner": "constant_velocity", "token": token, "mean_risk": "", **values})
    return folder


def test_a_run_folder_gives_its_rows_metrics_and_per_scene_values(tmp_path):
    folder = fabricate_run(tmp_path / "run", [0.8, 0.0, 1.0, 0.6])
    metrics, per_scene = run_metrics(folder, "model")
    assert metrics["pdms"] == pytest.approx(0.6) and metrics["ego_progress"] == 0.5
    assert metrics["image_ade_ratio"] == 1.5 and metrics["command_following"] == 0.9
    assert (metrics["auroc_non_drivable"], metrics["auroc_agent"]) == (0.91, 0.62)
    # the one failing plan (scene b, a collision) carries the highest risk: AUROC 1
    assert metrics["risk_failure_auroc"] == 1.0
    assert per_scene["token"] == TOKENS and per_scene["pdms"] == [0.8, 0.0, 1.0, 0.6]
    assert per_scene["ade"] == [1.0, 2.0, 3.0, 4.0] and per_scene["collision_rate"] == [0.0, 1.0, 0.0, 0.0]
    # a planner without a field has no risk column: no AUROC rather than a made-up one
    assert run_metrics(folder, "constant_velocity")[0]["risk_failure_auroc"] is None
    assert baseline_rows(folder)["constant_velocity"]["pdms"] == 0.7
    with pytest.raises(
        AblationReportError, match=r"evaluate/eval_results.json has no planner 'model\+refine'"
    ):
        run_metrics(folder, "model+refine")


def test_paired_differences_over_seeds_and_over_scenes(tmp_path):
    read = {
        s: {"per_scene": run_metrics(fabricate_run(tmp_path / f"read{s}", [0.5] * 4), "model")[1]}
        for s in (0, 1)
    }
    variant = {
        0: {"per_scene": run_metrics(fabricate_run(tmp_path / "v0", [0.6, 0.6, 0.5, 0.5]), "model")[1]},
        1: {"per_scene": run_metrics(fabricate_run(tmp_path / "v1", [0.5, 0.5, 0.5, 0.8]), "model")[1]},
    }
    pair = paired_differences(variant, read, over_seeds=True)["pdms"]
    assert pair["per_seed"] == pytest.approx([0.05, 0.075]) and pair["num_seeds"] == 2
    assert pair["diff"] == pytest.approx(0.0625)
    # Student t with 1 degree of freedom over the two per-seed means
    assert pair["ci95"] == pytest.approx(stats.t.ppf(0.975, 1) * np.std([0.05, 0.075], ddof=1) / math.sqrt(2))
    scenes = np.array([0.1, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    half = stats.t.ppf(0.975, 7) * scenes.std(ddof=1) / math.sqrt(8)
    assert pair["ci95_scenes"] == pytest.approx(half)
    over_scenes = paired_differences(variant, read, over_seeds=False)["pdms"]
    assert over_scenes["diff"] == pytest.approx(scenes.mean()) and over_scenes["ci95"] == pytest.approx(half)
    # an identical variant differs by exactly 0
    assert paired_differences(read, read, over_seeds=True)["pdms"]["diff"] == 0.0
    shuffled = {0: {"per_scene": dict(variant[0]["per_scene"], token=["b", "a", "c", "d"])}}
    with pytest.raises(
        AblationReportError, match="seed 0: the variant and read were scored on different scenes"
    ):
        paired_differences(shuffled, read, over_seeds=True)


def test_one_seed_takes_its_interval_over_the_scenes_and_the_table_shows_it(tmp_path):
    metrics, per_scene = run_metrics(fabricate_run(tmp_path / "read", [0.8, 0.0, 1.0, 0.6]), "model")
    entry = summarize_variant({0: {"metrics": metrics, "per_scene": per_scene}}, 1, None)
    values = np.array([0.8, 0.0, 1.0, 0.6])
    assert entry["mean"]["pdms"] == pytest.approx(0.6)
    assert entry["ci95"]["pdms"] == pytest.approx(stats.t.ppf(0.975, 3) * values.std(ddof=1) / 2)
    assert entry["paired"] == {} and entry["runs"] == {"0": metrics}
    assert math.isnan(entry["ci95"]["image_ade_ratio"])  # no per-scene values: no interval
    report = {
        "suite": "quick",
        "seeds": [0],
        "config": "recipes/configs/debug.yaml",
        "steps": 2,
        "batch": 8,
        "settings": [],
        "interval": "t over scenes (one seed)",
        "compute_seconds": 90.0,
        "missing": [],
        "variants": {"read": {"description": "", "paper": None, **entry}},
        "baselines": baseline_rows(tmp_path / "read"),
    }
    table = format_markdown(report)
    half = entry["ci95"]["pdms"]
    assert f"| read | 0.600 ± {half:.3f} | 0.500 ± 0.000 |" in table  # NC: the same 0 in every scene
    assert "| constant_velocity (baseline) | 0.700 |" in table
    assert "Compute: 1.5 min of training and scoring." in table


def test_intervals_are_student_t():
    mean, half = mean_interval([1.0, 2.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert mean_interval([0.5])[1] != mean_interval([0.5])[1]  # NaN: one value
    assert mean_interval([float("nan"), 1.0, 3.0]) == pytest.approx(
        (2.0, 12.706205 * math.sqrt(2) / math.sqrt(2))
    )
