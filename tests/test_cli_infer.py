"""``read-vla infer``: the pose table, JSON, the plot, and one-line errors for bad input."""

from __future__ import annotations

import json

import pytest

from read_vla.cli import main
from read_vla.model import ReadVLAForPlanning
from tests.model.conftest import random_image, tiny_config
from tests.pictures import assert_picture


@pytest.fixture(scope="module")
def files(tmp_path_factory, tiny_base):
    root = tmp_path_factory.mktemp("infer")
    model = ReadVLAForPlanning.from_base(tiny_base, tiny_config())
    model.save_pretrained(root / "planner")
    random_image(0).save(root / "front.png")
    return root


def _infer(files, *extra):
    return main(["infer", "--model", str(files / "planner"), "--image", str(files / "front.png"), *extra])


def test_infer_prints_the_eight_poses_as_a_table(files, capsys):
    assert _infer(files, "--command", "turn left", "--speed", "5.2", "--accel", "0.3") == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("turn left at 5.2 m/s (accel 0.3 m/s^2): proposal ")
    assert lines[1].split() == ["k", "t", "(s)", "x", "(m)", "y", "(m)", "heading", "(rad)", "risk"]
    rows = [line.split() for line in lines[2:]]
    assert [row[0] for row in rows] == [str(k) for k in range(8)]
    assert [float(row[1]) for row in rows] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
    # A new residual head starts at the constant-velocity rollout: x close to 5.2 t.
    assert abs(float(rows[-1][2]) - 5.2 * 4.0) < 2.0


def test_infer_json_and_plot(files, capsys, tmp_path):
    plot = tmp_path / "plan.png"
    args = ("--command", "straight", "--speed", "8", "--instruction", "Stop at the light.", "--json")
    assert _infer(files, *args, "--refine", "--plot", str(plot)) == 0
    captured = capsys.readouterr()
    plan = json.loads(captured.out)
    assert plan["command"] == "go straight" and plan["instruction"] == "Stop at the light."
    assert len(plan["trajectory"]) == 8 and len(plan["proposals"]) == 6 and isinstance(plan["refined"], bool)
    assert_picture(plot)
    assert f"wrote {plot}" in captured.err
    # The plot is never overwritten unless asked.
    assert _infer(files, *args, "--plot", str(plot)) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert _infer(files, *args, "--plot", str(plot), "--overwrite") == 0


def test_infer_plans_several_commands_over_one_picture(files, capsys, tmp_path):
    plot = tmp_path / "commands.png"
    args = ("--command", "left", "--command", "straight", "--command", "right", "--speed", "6")
    assert _infer(files, *args, "--json", "--plot", str(plot)) == 0
    plans = json.loads(capsys.readouterr().out)["plans"]
    assert [p["command"] for p in plans] == ["turn left", "go straight", "turn right"]
    assert_picture(plot)
    assert _infer(files, *args) == 0
    tables = capsys.readouterr().out.strip().split("\n\n")
    assert [t.split(" at ")[0] for t in tables] == ["turn left", "go straight", "turn right"]
    assert _infer(files, "--command", "left", "--command", "turn left", "--speed", "6") == 2
    assert "'turn left' is given twice" in capsys.readouterr().err


def test_version_and_a_missing_gpu(files, capsys):
    import torch

    from read_vla import __version__

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"read-vla {__version__}"
    if not torch.cuda.is_available():
        assert _infer(files, "--command", "left", "--speed", "3", "--device", "cuda") == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "no usable CUDA GPU" in err[0] and "--device cpu" in err[0]


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["--command", "sideways", "--speed", "3"], "--command: unknown command 'sideways'"),
        (
            ["--command", "left", "--speed", "-3"],
            "--speed: forward speed -3 m/s is below -0.5 m/s; the planner plans forward driving (velocity is (vx, vy) in the ego frame, x forward)",
        ),
        (
            ["--command", "left", "--speed", "300"],
            "--speed: speed 300 m/s exceeds 70 m/s (252 km/h); velocities are in m/s",
        ),
        (["--command", "left", "--speed", "nan"], "--speed must be a finite number in m/s, got 'nan'"),
        (["--command", "left", "--speed", "fast"], "--speed must be a number in m/s, got 'fast'"),
        (
            ["--command", "left", "--speed", "3", "--accel", "40"],
            "--accel: acceleration 40 m/s^2 exceeds 20 m/s^2 (about 2 g); accelerations are in m/s^2",
        ),
        (
            ["--command", "left", "--speed", "3", "--plot", "plan.jpg"],
            "--plot plan.jpg: use a .png, .pdf, .svg",
        ),
    ],
)
def test_bad_input_fails_with_one_line(files, capsys, arguments, message):
    assert _infer(files, *arguments) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("read-vla infer: error: ") and message in err[0]


def test_missing_files_fail_with_one_line(files, capsys, tmp_path):
    common = ["--command", "left", "--speed", "3"]
    assert (
        main(["infer", "--model", str(files / "planner"), "--image", str(tmp_path / "no.png"), *common]) == 2
    )
    assert "--image " + str(tmp_path / "no.png") + ": file not found" in capsys.readouterr().err
    (tmp_path / "text.png").write_text("not an image")
    assert (
        main(["infer", "--model", str(files / "planner"), "--image", str(tmp_path / "text.png"), *common])
        == 2
    )
    assert "not a readable image" in capsys.readouterr().err
    assert main(["infer", "--model", str(tmp_path), "--image", str(files / "front.png"), *common]) == 2
    assert "not a planner checkpoint (no config.json)" in capsys.readouterr().err


def test_the_cli_and_the_api_share_one_set_of_ego_limits(files, capsys, monkeypatch):
    """A limit planted in ``read_vla.conventions`` moves ``read-vla infer`` and ``Planner.plan`` alike."""
    from read_vla import conventions
    from read_vla.planner import Planner

    planner = Planner.from_pretrained(files / "planner")
    image = random_image(0)
    planner.plan(image, "left", velocity=(12.0, 0.0), acceleration=(3.0, 0.0))  # inside today's limits
    monkeypatch.setattr(conventions, "MAX_SPEED", 10.0)
    monkeypatch.setattr(conventions, "MAX_ACCELERATION", 2.0)
    with pytest.raises(ValueError, match=r"^the scene: speed 12 m/s exceeds 10 m/s"):
        planner.plan(image, "left", velocity=(12.0, 0.0))
    assert _infer(files, "--command", "left", "--speed", "12") == 2
    assert "--speed: speed 12 m/s exceeds 10 m/s" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"^the scene: acceleration 3 m/s\^2 exceeds 2 m/s\^2"):
        planner.plan(image, "left", velocity=(5.0, 0.0), acceleration=(3.0, 0.0))
    assert _infer(files, "--command", "left", "--speed", "5", "--accel", "3") == 2
    assert "--accel: acceleration 3 m/s^2 exceeds 2 m/s^2" in capsys.readouterr().err
