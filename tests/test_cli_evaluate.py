"""``read-vla evaluate``: the table, eval_results.json, scores.csv, plots, and one-line errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from read_vla.cli import main
from read_vla.eval.trajectory_files import read_trajectory_file
from read_vla.files import current_umask
from tests.pictures import assert_picture


def _evaluate(data, out, *extra):
    return main(["evaluate", "--data", str(data), "--out", str(out), "--quiet", *extra])


def _csv(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_baselines_with_rule_based_refinement(scene_data, tmp_path, capsys):
    out = tmp_path / "eval"
    assert _evaluate(scene_data, out, "--limit", "3", "--refine", "--rho", "0.02", "--num-worst", "1") == 0
    printed = capsys.readouterr().out
    assert "| planner | scenes | PDMS | NC | DAC | EP | TTC | C | ADE | FDE |" in printed
    assert "refined constant_velocity: PDMS " in printed

    results = json.loads((out / "eval_results.json").read_text())
    names = ["constant_velocity", "constant_acceleration", "expert"]
    assert list(results["planners"]) == [n + s for n in names for s in ("", "+refine")]
    assert results["split"] == "test" and results["num_scenes"] == 3 and results["version"] == "v1"
    assert (
        results["refinement_field"] == "rule_based"
        and results["rho"] == 0.02
        and results["rho_quantile"] is None
    )
    expert = results["planners"]["expert"]
    assert expert["ade"] == 0.0 and expert["pdms"] > 0.9  # the logged drive is a sanity row

    rows = _csv(out / "scores.csv")
    assert len(rows) == 6 * 3
    for name, entry in results["planners"].items():
        mine = [float(r["pdms"]) for r in rows if r["planner"] == name]
        # The benchmark figure is the mean of per-scene scores.
        assert entry["pdms"] == pytest.approx(np.mean(mine), abs=1e-5)
    # Trajectories refinement left alone score exactly as before, scene by scene.
    for name in names:
        base = {r["token"]: r for r in rows if r["planner"] == name}
        for row in (r for r in rows if r["planner"] == f"{name}+refine"):
            if float(row["refined"]) == 0.0:
                assert row["pdms"] == base[row["token"]]["pdms"] and row["ade"] == base[row["token"]]["ade"]
        pair = results["refinement"][name]
        assert pair["pdms_before"] == results["planners"][name]["pdms"]
        assert pair["pdms_after"] == results["planners"][f"{name}+refine"]["pdms"]
    plots = out / "plots"
    mask = current_umask()  # outputs get the modes the umask asks for, not private temp-file modes
    assert (out / "scores.csv").stat().st_mode & 0o777 == 0o666 & ~mask
    assert (plots / "subscores.png").stat().st_mode & 0o777 == 0o666 & ~mask
    assert_picture(plots / "subscores.png")
    assert_picture(plots / "terminal_risk_survival.png")
    assert len(list((plots / "worst").glob("01_*.png"))) == 1
    # Every planner's poses are written in the format read-vla refine reads: refining the
    # written constant-velocity plans again gives the evaluation's refined ones.
    written = {p.stem for p in (out / "trajectories").glob("*.json")}
    assert written == set(results["planners"])
    cv = read_trajectory_file(out / "trajectories" / "constant_velocity.json").trajectories
    assert list(cv) == [r["token"] for r in rows if r["planner"] == "constant_velocity"]
    again = tmp_path / "again.json"
    argv = ["refine", "--trajectories", str(out / "trajectories" / "constant_velocity.json")]
    argv += ["--data", str(scene_data), "--rule-based-field", "--rho", "0.02", "--out", str(again), "--quiet"]
    assert main(argv) == 0
    refined = read_trajectory_file(out / "trajectories" / "constant_velocity+refine.json").trajectories
    for token, poses in read_trajectory_file(again).trajectories.items():
        np.testing.assert_allclose(poses, refined[token], atol=1e-5, rtol=0)


def test_model_with_v2_and_overwrite(scene_data, tiny_planner, tmp_path, capsys):
    out = tmp_path / "eval"
    out.mkdir()
    (out / "old.txt").write_text("old")
    args = [
        "--model",
        str(tiny_planner),
        "--baselines",
        "constant_velocity",
        "--limit",
        "2",
        "--pdm-version",
        "v2",
    ]
    assert _evaluate(scene_data, out, *args, "--num-worst", "1") == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert _evaluate(scene_data, out, *args, "--num-worst", "1", "--overwrite") == 0
    printed = capsys.readouterr().out
    assert "| planner | scenes | EPDMS | NC | DAC | DDC | TLC | EP | TTC | LK | HC | EC |" in printed
    assert not (out / "old.txt").exists()
    results = json.loads((out / "eval_results.json").read_text())
    assert list(results["planners"]) == ["model", "constant_velocity"]
    model = results["planners"]["model"]
    assert results["model"] == str(tiny_planner) and 0.0 <= model["epdms"] <= 1.0
    assert model["plan_time_ms"] > 0 and 0.0 <= model["terminal_risk"] <= 1.5
    rows = _csv(out / "scores.csv")
    assert {r["planner"] for r in rows} == {"model", "constant_velocity"} and len(rows) == 4
    assert all(r["terminal_risk"] != "" for r in rows)
    assert len(list((out / "plots" / "worst").glob("*.png"))) == 1
    assert (out / "plots" / "terminal_risk_survival.png").is_file()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--split", "nope"], "has no split 'nope'; it has"),
        (
            ["--baselines", "constant_velocity,teleport"],
            "--baselines: unknown planner 'teleport'; available:",
        ),
        (["--limit", "0"], "--limit must be an integer >= 1, got 0"),
        (["--baselines", ""], "nothing to score: give --model"),
        (["--rho", "nan"], "--rho: RefineConfig.rho must be a finite number"),
        (["--rho-quantile", "2"], "--rho-quantile: RefineConfig.rho_quantile must lie in [0, 1], got 2.0"),
    ],
)
def test_bad_input_fails_with_one_line(scene_data, tmp_path, capsys, extra, message):
    assert _evaluate(scene_data, tmp_path / "out", *extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("read-vla evaluate: error: ") and message in err[0]
    assert not (tmp_path / "out").exists()


def test_version_of_a_subcommand_is_refused_with_its_new_name(scene_data, tmp_path, capsys):
    for command in ("evaluate", "refine"):
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--data", str(scene_data), "--out", str(tmp_path / "out"), "--version", "v2"])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err == (
            f"read-vla {command}: error: --version is now --pdm-version (v1 or v2, the PDM score); "
            "read-vla --version prints the program's version"
        )
    assert not (tmp_path / "out").exists()


def test_missing_data_and_model_fail_with_one_line(scene_data, tmp_path, capsys):
    assert _evaluate(tmp_path / "none", tmp_path / "out") == 2
    assert "does not exist" in capsys.readouterr().err
    assert _evaluate(scene_data, tmp_path / "out", "--model", str(tmp_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a planner checkpoint (no config.json)" in err[0]


def test_field_select_scores_the_lowest_risk_eligible_proposal(scene_data, tiny_planner, tmp_path, capsys):
    out, wide = tmp_path / "eval", tmp_path / "wide"
    args = ["--model", str(tiny_planner), "--baselines", "", "--limit", "3", "--num-worst", "0"]
    assert _evaluate(scene_data, out, *args, "--field-select", "0") == 0
    results = json.loads((out / "eval_results.json").read_text())
    assert list(results["planners"]) == ["model", "model+field_select"]
    rows = _csv(out / "scores.csv")
    plain = {r["token"]: r for r in rows if r["planner"] == "model"}
    # margin 0: only the top-scored proposal is eligible, so nothing changes, scene by scene
    for row in (r for r in rows if r["planner"] == "model+field_select"):
        assert row["ade"] == plain[row["token"]]["ade"] and row["pdms"] == plain[row["token"]]["pdms"]
    # margin 1: the lowest-risk proposal of all, never riskier than the model's own choice
    assert _evaluate(scene_data, wide, *args, "--field-select", "1") == 0
    wide_rows = _csv(wide / "scores.csv")
    own = {r["token"]: float(r["mean_risk"]) for r in wide_rows if r["planner"] == "model"}
    for row in (r for r in wide_rows if r["planner"] == "model+field_select"):
        assert float(row["mean_risk"]) <= own[row["token"]] + 1e-6
    capsys.readouterr()
    assert _evaluate(scene_data, tmp_path / "bad", "--field-select", "0.1") == 2
    assert "--field-select needs --model" in capsys.readouterr().err
    assert _evaluate(scene_data, tmp_path / "bad", *args, "--field-select", "2") == 2
    assert "--field-select: the margin must lie in [0, 1], got 2.0" in capsys.readouterr().err


@pytest.fixture(scope="module")
def fieldless_planner(tmp_path_factory, tiny_base):
    """A planner trained with beta_field = 0: it plans, but has no risk field."""
    from read_vla.model import ReadVLAForPlanning
    from tests.model.conftest import tiny_config

    root = tmp_path_factory.mktemp("fieldless")
    model = ReadVLAForPlanning.from_base(tiny_base, tiny_config(beta_field=0.0))
    model.save_pretrained(root / "planner")
    return root / "planner"


def test_a_model_without_a_field_is_scored_without_risks(scene_data, fieldless_planner, tmp_path, capsys):
    out = tmp_path / "eval"
    args = ["--model", str(fieldless_planner), "--baselines", "constant_velocity", "--limit", "2"]
    assert _evaluate(scene_data, out, *args) == 0
    printed = capsys.readouterr().out
    assert "has no risk field (beta_field = 0); no worst-scene pictures drawn" in printed
    results = json.loads((out / "eval_results.json").read_text())
    assert (
        "terminal_risk" not in results["planners"]["model"] and 0 <= results["planners"]["model"]["pdms"] <= 1
    )
    assert not (out / "plots" / "worst").exists()
    for flag in (["--refine"], ["--field-select", "0.1"]):
        assert _evaluate(scene_data, tmp_path / "bad", *args, *flag) == 2
        err = capsys.readouterr().err
        assert f"{flag[0]}: {fieldless_planner} was trained with beta_field = 0 and has no risk field" in err
    trajectories = tmp_path / "plans.json"
    token = _csv(out / "scores.csv")[0]["token"]
    trajectories.write_text(json.dumps({token: [[1.0 * (k + 1), 0.0, 0.0] for k in range(8)]}))
    code = main(
        [
            "refine",
            "--trajectories",
            str(trajectories),
            "--data",
            str(scene_data),
            "--field-model",
            str(fieldless_planner),
            "--out",
            str(tmp_path / "refined.json"),
            "--quiet",
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert f"--field-model: {fieldless_planner} was trained with beta_field = 0 and has no risk field" in err
    assert not (tmp_path / "refined.json").exists()


def test_worst_scene_labels_say_before_only_beside_a_refined_copy():
    from read_vla.cli.evaluate import review_trajectories

    plan, moved, expert = np.zeros((8, 3)), np.full((8, 3), 0.5), np.ones((8, 3))
    assert list(review_trajectories("model", plan, plan, expert)) == ["model", "expert"]
    assert list(review_trajectories("model", plan, moved, expert)) == [
        "model (before)",
        "model refined (after)",
        "expert",
    ]
    assert list(review_trajectories("expert", expert, expert, expert)) == ["expert"]
    assert list(review_trajectories("constant_velocity", plan, plan)) == ["constant_velocity"]
