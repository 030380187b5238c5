"""``evaluate_checkpoint``: the same per-scene values as scoring the trajectories directly,
planners in order, sharded plans gathered in row order, and exact errors on bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from read_vla.data.io import load_scenes
from read_vla.eval import (
    OpenLoopScorer,
    PlanningModel,
    RowShard,
    baseline_trajectories,
    evaluate_checkpoint,
    scenes_from_dataset,
    score_dataset,
)
from read_vla.refine import RefineConfig
from tests.eval.fake_planner import FakeModel, closed_form_plans, fake_collator


@pytest.fixture(scope="module")
def test_split(scene_data):
    dataset, _ = load_scenes(scene_data, "test")
    return dataset


def test_baselines_score_as_their_trajectories_do_directly(test_split):
    report = evaluate_checkpoint(None, test_split, baselines=("constant_velocity", "expert"))
    scenes = scenes_from_dataset(test_split)
    N = len(test_split)
    assert report.tokens == [s.token for s in scenes] and list(report.per_scene) == [
        "constant_velocity",
        "expert",
    ]
    plans = baseline_trajectories(["constant_velocity"], scenes)["constant_velocity"]
    np.testing.assert_array_equal(report.runs["constant_velocity"].trajectories, plans)
    np.testing.assert_array_equal(
        report.runs["expert"].trajectories, np.stack([s.trajectory for s in scenes])
    )
    table = score_dataset(plans, test_split, "v1", progress=False)
    columns = report.per_scene["constant_velocity"]
    np.testing.assert_array_equal(columns["pdms"], table.columns["score"])
    for name in report.subscores:
        np.testing.assert_array_equal(columns[name], table.columns[name])
    for name, values in OpenLoopScorer()(plans, scenes).items():
        np.testing.assert_array_equal(columns[name], values)
    # Without a field nothing is queried or refined; the expert is not timed.
    assert "terminal_risk" not in columns and report.runs["expert"].plan_seconds is None
    results = report.results()
    assert list(results) == ["version", "score", "num_scenes", "planners"] and results["num_scenes"] == N
    assert results["planners"]["constant_velocity"]["pdms"] == pytest.approx(
        np.nanmean(table.columns["score"])
    )
    assert report.metadata == {"human_penalty_filter": True}


def test_a_model_is_run_over_every_row_in_batches(test_split):
    model = FakeModel(factor=0.5)
    model.train()  # evaluation plans in eval mode and gives the model back as it found it
    report = evaluate_checkpoint(
        PlanningModel(model, fake_collator, "cpu"),
        test_split,
        baselines=("expert",),
        version=None,
        batch_size=2,
    )
    N = len(test_split)
    assert [len(call["velocity"]) for call in model.calls] == [2] * (N // 2) + [1] * (N % 2)
    assert model.modes == [False] * len(model.calls) and model.training
    plans = report.runs["model"].trajectories
    np.testing.assert_allclose(plans, closed_form_plans(test_split, 0.5), rtol=0, atol=1e-5)
    scenes = scenes_from_dataset(test_split)
    for name, values in OpenLoopScorer()(plans, scenes).items():
        np.testing.assert_array_equal(report.per_scene["model"][name], values)
    results = report.results()  # the training recipes' layout: no headline, no planning times
    assert list(results) == ["num_scenes", "planners"] and list(results["planners"]) == ["model", "expert"]
    assert "plan_time_ms" not in results["planners"]["model"] and report.metadata == {}


def test_a_shard_plans_its_rows_and_scores_the_gathered_plans(test_split):
    N = len(test_split)
    everything = closed_form_plans(test_split, 0.25).astype(np.float64)
    seen = {}

    def gather(local, total):
        seen["local"], seen["total"] = local, total
        return everything  # what the other processes' rows add up to

    model = FakeModel(factor=0.25)
    report = evaluate_checkpoint(
        PlanningModel(model, fake_collator, "cpu"),
        test_split,
        baselines=(),
        version=None,
        shard=RowShard([2, 0], gather),
    )
    assert seen["total"] == N
    np.testing.assert_allclose(seen["local"], everything[[2, 0]], rtol=0, atol=1e-5)
    np.testing.assert_array_equal(report.runs["model"].trajectories, everything)


def test_rule_based_refinement_pairs_every_planner_and_records_its_threshold(test_split, tmp_path):
    report = evaluate_checkpoint(
        None, test_split, limit=2, baselines=("constant_velocity", "expert"), refine=RefineConfig(rho=0.02)
    )
    names = ["constant_velocity", "constant_velocity+refine", "expert", "expert+refine"]
    assert list(report.per_scene) == names and report.tokens == [test_split[i]["token"] for i in range(2)]
    assert report.metadata == {
        "human_penalty_filter": True,
        "refinement_field": "rule_based",
        "rho": 0.02,
        "rho_quantile": None,
    }
    for base in ("constant_velocity", "expert"):
        before, after = report.per_scene[base], report.per_scene[f"{base}+refine"]
        for n in np.flatnonzero(after["refined"] == 0):  # left alone: the same values
            assert after["pdms"][n] == before["pdms"][n] and after["ade"][n] == before["ade"][n]
    written = json.loads(
        report.write_json(tmp_path / "eval_results.json", data="d", split="test").read_text()
    )
    assert list(written)[:6] == [
        "data",
        "split",
        "human_penalty_filter",
        "refinement_field",
        "rho",
        "rho_quantile",
    ]
    assert written["refinement"]["expert"]["refined_planner"] == "expert+refine"


def test_bad_input_is_refused_with_what_was_wrong(test_split):
    N = len(test_split)
    short = {"input": np.zeros((N - 1, 8, 3))}
    with pytest.raises(
        ValueError,
        match=rf"planner 'input': expected trajectories of shape \({N}, 8, 3\), got \({N - 1}, 8, 3\)",
    ):
        evaluate_checkpoint(None, test_split, baselines=(), trajectories=short)
    with pytest.raises(ValueError, match="planner names must be unique; repeated: expert"):
        evaluate_checkpoint(None, test_split, baselines=("expert", "expert"))
    fake = PlanningModel(FakeModel(), fake_collator, "cpu")
    with pytest.raises(ValueError, match="planner names must be unique; repeated: model"):
        evaluate_checkpoint(fake, test_split, trajectories={"model": np.zeros((N, 8, 3))})
    with pytest.raises(ValueError, match="unknown baseline 'teleport'; available: constant_acceleration"):
        evaluate_checkpoint(None, test_split, baselines=("teleport",))
    with pytest.raises(
        ValueError, match="refinement and field selection need a risk field; the model was trained"
    ):
        evaluate_checkpoint(fake, test_split, refine=RefineConfig())
    with pytest.raises(ValueError, match="field selection chooses among a model's proposals: give a planner"):
        evaluate_checkpoint(None, test_split, select_margin=0.1)
    with pytest.raises(ValueError, match="a sharded evaluation plans the model's rows only"):
        evaluate_checkpoint(fake, test_split, refine=RefineConfig(), shard=RowShard([0], lambda p, n: p))
    with pytest.raises(ValueError, match="evaluate_checkpoint needs at least one row"):
        evaluate_checkpoint(None, test_split.select([]))
    with pytest.raises(TypeError, match="a planner needs model, collator and device"):
        evaluate_checkpoint(object(), test_split)
