"""``read-vla refine``: trajectory files refined and written back in their layout, with PDMS before/after."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from read_vla.cli import main
from read_vla.data.io import load_scenes
from read_vla.eval.trajectory_files import read_trajectory_file
from read_vla.integrations.navsim import read_submission, write_submission


@pytest.fixture(scope="module")
def planned(scene_data):
    """Constant-velocity plans of the first 3 test scenes, keyed by token."""
    test, _ = load_scenes(scene_data, "test")
    rows = test.select(range(3)).select_columns(["token", "ego_velocity"])
    t = 0.5 * np.arange(1, 9)
    return {
        row["token"]: np.stack([row["ego_velocity"][0] * t, np.zeros(8), np.zeros(8)], axis=-1)
        for row in rows
    }


def _refine(data, trajectories, out, *extra):
    return main(
        [
            "refine",
            "--data",
            str(data),
            "--trajectories",
            str(trajectories),
            "--out",
            str(out),
            "--quiet",
            *extra,
        ]
    )


def _plans_file(path, planned):
    path.write_text(json.dumps({token: poses.tolist() for token, poses in planned.items()}))
    return path


def test_json_round_trip_on_the_rule_based_field(scene_data, planned, tmp_path, capsys):
    source = _plans_file(tmp_path / "plans.json", planned)
    out = tmp_path / "refined.json"
    assert _refine(scene_data, source, out, "--rule-based-field", "--rho", "0.0") == 0
    printed = capsys.readouterr().out
    assert "| input | 3 | " in printed and "| input+refine | 3 | " in printed
    assert (
        "of 3 trajectories (mean risk > rho = 0; " in printed and "on the rule-based field: PDMS " in printed
    )
    refined = json.loads(out.read_text())
    assert list(refined) == list(planned)
    moved = [not np.allclose(refined[t], planned[t]) for t in planned]
    assert any(moved)  # rho = 0: every trajectory with any risk on it is refined
    # Trajectories left alone are written back exactly; the count printed is the others.
    untouched = sum(np.array_equal(refined[t], planned[t]) for t in planned)
    assert int(re.search(r"; (\d+) moved\)", printed).group(1)) == 3 - untouched
    # The file is never overwritten unless asked.
    assert _refine(scene_data, source, out, "--rule-based-field") == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err


def test_quantile_threshold_refines_what_lies_above_the_scenes_field(scene_data, planned, tmp_path, capsys):
    source = _plans_file(tmp_path / "plans.json", planned)
    # No plan's mean risk exceeds its scene's field maximum: all are written back as they were.
    out = tmp_path / "top.json"
    assert _refine(scene_data, source, out, "--rule-based-field", "--rho-quantile", "1") == 0
    printed = capsys.readouterr().out
    assert "refined 0 of 3 trajectories (mean risk > the 1-quantile of the scene's field; 0 moved)" in printed
    assert json.loads(out.read_text()) == {token: poses.tolist() for token, poses in planned.items()}
    # Two expert drives and one swerve 20 m off to the left: the field ranks the failing plan first.
    test, _ = load_scenes(scene_data, "test")
    rows = test.select(range(3)).select_columns(["token", "trajectory"])
    t = 0.5 * np.arange(1, 9)
    swerve = np.stack([3.0 * t, 20.0 * (t / 4.0) ** 2, np.zeros(8)], axis=-1)
    mixed = {row["token"]: (row["trajectory"] if i < 2 else swerve.tolist()) for i, row in enumerate(rows)}
    source.write_text(json.dumps(mixed))
    assert _refine(scene_data, source, tmp_path / "m.json", "--rule-based-field", "--rho-quantile", "1") == 0
    printed = capsys.readouterr().out
    assert "| input | 3 | " in printed and "| 0.333 |" in printed  # one of three plans leaves the road
    assert "ranks the input plans that collide or leave the road with AUROC 1.000" in printed
    # --rho and --rho-quantile are one threshold, given one way.
    with pytest.raises(SystemExit):
        _refine(
            scene_data, source, tmp_path / "x.json", "--rule-based-field", "--rho", "0", "--rho-quantile", "1"
        )
    assert "not allowed with argument" in capsys.readouterr().err


def test_navsim_submission_keeps_its_layout(scene_data, planned, tiny_planner, tmp_path, capsys):
    source = write_submission(tmp_path / "submission.pkl", planned, team_name="team", two_stage=True)
    out = tmp_path / "refined.pkl"
    assert _refine(scene_data, source, out, "--field-model", str(tiny_planner), "--rho", "0.0") == 0
    assert f"on the learned field of {tiny_planner}" in capsys.readouterr().out
    before, after = read_submission(source), read_submission(out)
    assert after.metadata == before.metadata and after.metadata["team_name"] == "team"
    assert set(after.predictions) == {"first_stage_predictions", "second_stage_predictions"}
    assert list(after.trajectories()) == list(planned)
    # A .pkl refined into .json: same tokens.
    assert _refine(scene_data, source, tmp_path / "r.json", "--rule-based-field") == 0
    assert set(read_trajectory_file(tmp_path / "r.json").trajectories) == set(planned)


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON (line 1"),
        ("[1, 2]", "expected a JSON object {token: [[x, y, heading], ...]}, got a list"),
        ('{"nope": ' + json.dumps(np.zeros((8, 3)).tolist()) + "}", "token 'nope' is not in split 'test'"),
        (
            '{"t": [[0, 0, 0]]}',
            "token 't': expected 8 poses [x, y, heading] (shape (8, 3)), got shape (1, 3)",
        ),
        ("{}", "holds no trajectories"),
    ],
)
def test_bad_files_fail_with_one_line(scene_data, tmp_path, capsys, content, message):
    source = tmp_path / "plans.json"
    source.write_text(content)
    assert _refine(scene_data, source, tmp_path / "out.json", "--rule-based-field") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("read-vla refine: error: ") and message in err[0]
    assert not (tmp_path / "out.json").exists()


def test_unknown_file_types_fail_with_one_line(scene_data, tmp_path, capsys):
    (tmp_path / "plans.txt").write_text("")
    assert _refine(scene_data, tmp_path / "plans.txt", tmp_path / "o.json", "--rule-based-field") == 2
    assert "unknown trajectory file type '.txt'; use .json" in capsys.readouterr().err
    (tmp_path / "p.json").write_text("{}")
    assert _refine(scene_data, tmp_path / "p.json", tmp_path / "o.csv", "--rule-based-field") == 2
    assert "o.csv: unknown trajectory file type '.csv'" in capsys.readouterr().err
