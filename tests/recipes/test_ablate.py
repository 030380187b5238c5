"""``recipes/ablate.py``: the quick suite end to end, resuming, the variants' settings, intervals."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.pictures import assert_picture

REPO = Path(__file__).resolve().parents[2]
DEBUG = REPO / "recipes" / "configs" / "debug.yaml"
TINY = REPO / "recipes" / "configs" / "tiny.yaml"


def _load():
    spec = importlib.util.spec_from_file_location("ablate", REPO / "recipes" / "ablate.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["ablate"] = module
    spec.loader.exec_module(module)
    return module


ablate = _load()


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """The quick suite on the debug preset (2 steps), once for the module."""
    from read_vla.data.builders import build_synthetic
    from read_vla.testing import make_tiny_base

    root = tmp_path_factory.mktemp("ablation")
    build_synthetic(root / "data", 24, seed=0, progress=False)
    make_tiny_base(root / "base")
    argv = [
        "--suite",
        "quick",
        "--config",
        str(DEBUG),
        "--out",
        str(root / "out"),
        "--set",
        "train.max_steps=2",
        "--set",
        f"data.path={root / 'data'}",
        "--set",
        f"model.base={root / 'base'}",
        "--num-proc",
        "1",
    ]
    old = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    os.environ.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    try:
        assert ablate.main(argv) == 0
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return root, argv


def _csv(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


@pytest.mark.slow
def test_quick_suite_trains_scores_and_reports_every_row(quick):
    root, _ = quick
    out = root / "out"
    report = json.loads((out / "ablation.json").read_text())
    assert list(report["variants"]) == ["read", "no_field", "+refine", "+field_select"]
    assert report["seeds"] == [0] and report["steps"] == 2 and report["missing"] == []
    read, no_field = report["variants"]["read"], report["variants"]["no_field"]
    # no_field trains without a decoder: the recipe reports no field, the model has none
    recipe = json.loads((out / "runs" / "no_field" / "seed-0" / "eval_results.json").read_text())
    assert "field" not in recipe and "sensitivity" in recipe
    assert no_field["runs"]["0"]["auroc_non_drivable"] is None
    assert no_field["runs"]["0"]["risk_failure_auroc"] is None  # no field, no risk along the plans
    assert "risk_failure_auroc" in read["runs"]["0"]
    assert 0.0 <= read["runs"]["0"]["auroc_non_drivable"] <= 1.0
    config = json.loads((out / "runs" / "no_field" / "seed-0" / "model" / "config.json").read_text())
    assert config["beta_field"] == 0.0
    record = json.loads((out / "runs" / "no_field" / "seed-0" / "ablation_run.json").read_text())
    assert "model.config.beta_field=0.0" in record["settings"] and "seed=0" in record["settings"]
    assert record["train_seconds"] > 0
    # inference rows reuse read's checkpoint: one evaluation holds all three planners
    scored = json.loads((out / "runs" / "read" / "seed-0" / "evaluate" / "eval_results.json").read_text())
    planners = scored["planners"]
    assert {"model", "model+refine", "model+field_select"} <= set(planners)
    assert not (out / "runs" / "plus_refine").exists()
    # the paired difference (from per-scene rows) matches the difference of the two means
    for variant, planner in (("+refine", "model+refine"), ("+field_select", "model+field_select")):
        pair = report["variants"][variant]["paired"]["pdms"]
        assert pair["diff"] == pytest.approx(planners[planner]["pdms"] - planners["model"]["pdms"], abs=1e-5)
        assert report["variants"][variant]["mean"]["ade"] == pytest.approx(planners[planner]["ade"])
        assert pair["per_seed"] == [pytest.approx(pair["diff"])] and pair["ci95_scenes"] == pair["ci95"]
    rows = _csv(out / "runs" / "no_field" / "seed-0" / "evaluate" / "scores.csv")
    theirs = {
        r["token"]: float(r["ade"])
        for r in _csv(out / "runs" / "read" / "seed-0" / "evaluate" / "scores.csv")
        if r["planner"] == "model"
    }
    expected = np.mean([float(r["ade"]) - theirs[r["token"]] for r in rows if r["planner"] == "model"])
    assert no_field["paired"]["ade"]["diff"] == pytest.approx(expected, abs=1e-5)
    world = report["world"]
    assert world["num_scenes"] == 2 and world["distance"] == 2.0 and 0.0 <= world["either"] <= 1.0
    text = (out / "ablation.md").read_text()
    assert "of the constant-velocity path" in text
    assert "| read |" in text and "| no_field | Table 1" in text and "Paired against read" in text
    assert_picture(out / "ablation.png")


@pytest.mark.slow
def test_a_second_call_needs_resume_and_then_skips_finished_runs(quick, capsys):
    root, argv = quick
    record = root / "out" / "runs" / "read" / "seed-0" / "ablation_run.json"
    before = record.read_text()
    capsys.readouterr()
    assert ablate.main(argv) == 2
    err = capsys.readouterr().err
    assert "already holds 2 finished and 0 unfinished runs" in err and "pass --resume" in err
    assert ablate.main([*argv, "--resume"]) == 0
    printed = capsys.readouterr().out
    assert ": training (log:" not in printed and ": scoring" not in printed
    assert record.read_text() == before


@pytest.mark.slow
def test_refine_threshold_rescoring_keeps_the_checkpoints(quick, tmp_path, capsys):
    root, argv = quick
    out = tmp_path / "out"
    shutil.copytree(root / "out", out)
    argv = [*argv[: argv.index("--out") + 1], str(out), *argv[argv.index("--out") + 2 :]]
    weights = out / "runs" / "read" / "seed-0" / "model" / "heads.safetensors"
    trained = weights.stat().st_mtime_ns
    capsys.readouterr()
    # A finished evaluation at another threshold is not silently relabelled.
    assert ablate.main([*argv, "--resume", "--rho-quantile", "1"]) == 2
    err = capsys.readouterr().err
    assert (
        "was scored with mean risk above rho = 0.1, not the asked-for mean risk above the 1-quantile" in err
    )
    assert "delete that folder and pass --resume" in err
    shutil.rmtree(out / "runs" / "read" / "seed-0" / "evaluate")
    assert ablate.main([*argv, "--resume", "--rho-quantile", "1"]) == 0
    printed = capsys.readouterr().out
    assert ": training (log:" not in printed and "read seed 0: scoring" in printed
    assert "no_field seed 0: scoring" not in printed
    assert weights.stat().st_mtime_ns == trained
    scored = json.loads((out / "runs" / "read" / "seed-0" / "evaluate" / "eval_results.json").read_text())
    assert scored["rho"] is None and scored["rho_quantile"] == 1.0
    # No plan's mean risk lies above its scene's field maximum: refinement leaves every plan.
    assert scored["refinement"]["model"]["refined_scenes"] == 0
    assert scored["planners"]["model+refine"]["ade"] == scored["planners"]["model"]["ade"]
    report = json.loads((out / "ablation.json").read_text())
    assert report["refine_threshold"] == "mean risk above the 1-quantile of the scene's field"
    assert (
        "`+refine` refines the plans with mean risk above the 1-quantile" in (out / "ablation.md").read_text()
    )


def test_variant_settings_follow_the_preset(capsys):
    argv = ["--suite", "paper", "--config", str(TINY), "--out", "unused", "--list"]
    assert ablate.main([*argv, "--set", "model.config.num_queries=3"]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert list(lines) == list(ablate.VARIANTS)
    # the tiny preset's sparsity weight (10) stands for the paper's 0.5
    assert "[model.config.field_weight_reg=2]" in lines["lambda_r=0.1"]
    assert "model.config.field_weight_reg=20" in lines["lambda_r=1.0"]
    assert "model.config.beta_field=0.0" in lines["no_field"]
    rule = lines["rule_based_target"]
    assert (
        all(f"field_weight_{t}=0.0" in rule for t in ablate.FIELD_TERMS) and "field_weight_dense=10" in rule
    )
    assert "field_weight_ndr=0.0" in lines["-ndr"] and "field_weight_agent" not in lines["-ndr"]


def test_user_settings_change_the_preset_and_each_variant_still_applies_its_own():
    args = ablate.parse_args(
        ["--suite", "paper", "--config", str(TINY), "--out", "unused"]
        + [
            "--set",
            "model.config.beta_field=0.15",
            "--set",
            "model.config.field_weight_reg=4",
            "--set",
            "seed=7",
        ]
    )
    ablation = ablate.Ablation(args)

    def last(variant, key, seed=1):
        items = ablation.settings_for(ablate.Run(variant, seed, ablation.out))
        return [item.split("=", 1)[1] for item in items if item.split("=", 1)[0] == key][-1]

    assert last("read", "model.config.beta_field") == "0.15"
    assert last("no_field", "model.config.beta_field") == "0.0"  # the control stays a control
    assert last("-reg", "model.config.field_weight_reg") == "0.0"
    assert last("lambda_r=0.1", "model.config.field_weight_reg") == "0.8"  # 0.2x the preset's 4
    assert last("read", "seed", seed=2) == "2" and last("read", "model.config.init_seed", seed=2) == "2"


def test_field_select_is_left_out_for_a_single_proposal(capsys):
    argv = ["--suite", "quick", "--config", str(DEBUG), "--out", "unused", "--list"]
    assert ablate.main([*argv, "--set", "model.config.num_queries=1"]) == 0
    printed = capsys.readouterr().out
    assert "leaving out +field_select: the preset plans with num_queries = 1" in printed
    assert "+field_select " not in printed and "+refine " in printed
    assert ablate.main([*argv, "--set", "model.config.num_queries=2"]) == 0
    assert "+field_select " in capsys.readouterr().out


def test_bad_arguments_fail_with_one_line(capsys, tmp_path):
    assert ablate.main(["--suite", "quick", "--out", str(tmp_path), "--variant=-ndr"]) == 2
    assert "--variant '-ndr' is not in suite 'quick'; it has read, no_field, +refine, +field_select" in (
        capsys.readouterr().err
    )
    with pytest.raises(SystemExit):
        ablate.parse_args(["--out", str(tmp_path), "--seeds", "0"])
    assert "--seeds must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ablate.parse_args(["--out", str(tmp_path), "--rho-quantile", "2"])
    assert "--rho-quantile must lie in [0, 1], got 2.0" in capsys.readouterr().err


def test_the_paper_head_preset_is_the_tiny_demo_without_the_heads_shortcut():
    from read_vla.training.config import load_config

    tiny = load_config(TINY)
    paper = load_config(REPO / "recipes" / "configs" / "paper_head.yaml")
    assert paper.preset == "paper_head" and paper.resolved_output_dir.name == "paper_head"
    assert paper.model.config["head_uses_ego_state"] is False
    assert paper.model.config["predict_residual"] is False
    changed = {
        k
        for k in {**tiny.model.config, **paper.model.config}
        if tiny.model.config.get(k) != paper.model.config.get(k)
    }
    assert changed == {"head_uses_ego_state", "predict_residual"}
    assert paper.data == tiny.data and paper.train == tiny.train and paper.optim == tiny.optim
