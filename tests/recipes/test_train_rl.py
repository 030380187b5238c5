"""``recipes/train_rl.py``: GRPO from a stage-2 planner, end to end, resumed, and its refusals."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

REPO = Path(__file__).resolve().parents[2]
RL_DEBUG = REPO / "recipes" / "configs" / "rl_debug.yaml"


def _load():
    spec = importlib.util.spec_from_file_location("train_rl", REPO / "recipes" / "train_rl.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_rl"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def recipe():
    return _load()


@pytest.fixture(scope="module")
def start(tmp_path_factory, tiny_base):
    """A 24-scene dataset and a stage-2 planner with three proposals (untrained, but a policy)."""
    from read_vla.data.builders import build_synthetic
    from read_vla.model import ReadVLAForPlanning
    from tests.model.conftest import tiny_config

    root = tmp_path_factory.mktemp("rl")
    build_synthetic(root / "data", 24, seed=0, progress=False)
    ReadVLAForPlanning.from_base(tiny_base, tiny_config(num_queries=3)).save_pretrained(root / "planner")
    return root


def args(start: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--config", str(RL_DEBUG), "--output-dir", str(out),
        "--set", f"data.path={start / 'data'}", "--set", f"model.base={start / 'planner'}",
        "--set", "logging.trackers=[]", *extra,
    ]  # fmt: skip


def weights(folder: Path) -> dict:
    return load_file(str(next(folder.glob("*.safetensors"))))


def test_two_grpo_steps_export_a_planner_and_score_it(recipe, start, tmp_path, capsys):
    out = tmp_path / "run"
    assert recipe.main(args(start, out)) == 0
    printed = capsys.readouterr().out
    assert "GRPO on 20 training scenes: 2 scenes x 4 samples a step, reward pdms (PDM v1)" in printed
    assert "step 2/2 reward=" in printed
    results = json.loads((out / "eval_results.json").read_text())
    assert results["start"] == str(start / "planner") and 0.0 <= results["planners"]["model"]["pdms"] <= 1.0
    assert (out / "model" / "config.json").is_file()
    before, after = weights(start / "planner"), weights(out / "model")
    assert before.keys() == after.keys()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # the policy moved


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(recipe, start, tmp_path, capsys):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert recipe.main(args(start, whole, "--set", "eval.final=false")) == 0
    assert (
        recipe.main(args(start, parts, "--set", "eval.final=false", "--set", "train.exit_after_steps=1")) == 0
    )
    assert "stopped at step 1/2" in capsys.readouterr().out
    assert recipe.main(args(start, parts, "--set", "eval.final=false", "--resume", "auto")) == 0
    a, b = weights(whole / "model"), weights(parts / "model")
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--set", "rl.group_size=1"], "config key 'rl.group_size' must be at least 2"),
        (["--set", "rl.reward=score"], "config key 'rl.reward' must be one of pdms, epdms, weighted"),
        (["--set", "rl.reward_weights={ego_progress: 1}"], "is only read with reward: weighted"),
        (["--set", "model.base=/nonexistent"], "model.base /nonexistent: no planner checkpoint there"),
    ],
)
def test_bad_set_ups_are_refused_in_one_line(recipe, start, tmp_path, capsys, extra, message):
    assert recipe.main(args(start, tmp_path / "run", *extra)) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_reward_that_cannot_vary_stops_the_run_in_one_line(recipe, start, tmp_path, capsys):
    # Comfort alone, with samples a millimetre apart: every sample of a scene scores alike.
    extra = ["--set", "rl.reward=weighted", "--set", "rl.reward_weights={comfort: 1.0}"]
    extra += ["--set", "rl.sigma_xy=0.001", "--set", "rl.sigma_heading=0.0001"]
    assert recipe.main(args(start, tmp_path / "run", *extra)) == 2
    err = capsys.readouterr().err
    assert "the reward (weighted) does not vary across any group of the first batch" in err


@pytest.mark.slow
def test_two_processes_match_one_process(start, tmp_path):
    """Global batch 2: one process x 2 scenes and two gloo processes x 1 scene draw the same
    samples (seeded by each scene's place in the stream) and take the same steps."""
    from tests.recipes.test_train_vla import launch, max_difference

    settings = ["--set", "eval.final=false", "--set", "optim.eps=1e-6"]  # the planner has no dropout
    one, two = tmp_path / "one", tmp_path / "two"
    launch_rl = REPO / "recipes" / "train_rl.py"
    launch(args(start, one, *settings, "--set", "train.per_device_batch_size=2"), tmp_path, recipe=launch_rl)
    launch(
        args(start, two, *settings, "--set", "train.per_device_batch_size=1"), tmp_path, 2, recipe=launch_rl
    )
    assert max_difference(weights(one / "model"), weights(two / "model")) <= 1e-5
