"""From your own logs to a trained planner with default options, as the README tells a newcomer.

Records are written, built with ``data_prep/build_from_records.py`` and no options but the
paths, trained with the debug preset through ``accelerate launch`` for a few steps, and
the exported planner plans with ``read-vla infer``; no step may print a traceback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from read_vla.training.config import load_config
from tests.pictures import assert_picture
from tests.recipes.test_train_vla import DEBUG, ONE_THREAD, REPO, launch

SCRIPT = REPO / "data_prep" / "build_from_records.py"


def write_records(root: Path, logs: int = 5, frames: int = 3) -> Path:
    """``logs`` logs of ``frames`` scenes: varied speeds, commands and a parked car."""
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    commands = ["go straight", "turn left", "turn right"]
    with open(root / "records.jsonl", "w") as handle:
        for log in range(logs):
            for frame in range(frames):
                name = f"log{log}-{frame}.png"
                pixels = rng.integers(0, 255, size=(96, 160, 3), dtype=np.uint8)
                Image.fromarray(pixels).save(root / "images" / name)
                speed = 3.0 + 2.0 * log + frame
                record = {
                    "image": name,
                    "command": commands[(log + frame) % 3],
                    "ego_velocity": [speed, 0.0],
                    "ego_acceleration": [0.2, 0.0],
                    "trajectory": [[speed * 0.5 * (k + 1), 0.0, 0.0] for k in range(8)],
                    "agents": [{"type": "car", "boxes": [[25.0, 3.5, 0.0, 4.5, 1.9]] * 9}],
                    "log_name": f"log{log}",
                }
                handle.write(json.dumps(record) + "\n")
    return root / "records.jsonl"


@pytest.mark.slow
def test_default_records_build_trains_and_plans(tmp_path):
    records = write_records(tmp_path)
    build = subprocess.run(
        [sys.executable, str(SCRIPT), "--records", str(records), "--image-root", str(tmp_path / "images"),
         "--out", str(tmp_path / "data"), "--no-progress"],
        capture_output=True, text=True, timeout=120, env=dict(os.environ, **ONE_THREAD),
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    # 5 logs at the default 0.1 / 0.1: one log each held out, with a warning saying why.
    assert "wrote 15 scenes" in build.stdout and "(train 9, validation 3, test 3)" in build.stdout
    assert "5 log(s)" in build.stderr and "Traceback" not in build.stderr

    out = tmp_path / "run"
    result = launch(
        ["--config", str(DEBUG), "--output-dir", str(out), "--set", f"data.path={tmp_path / 'data'}",
         "--set", "data.build_synthetic=false"],
        cwd=tmp_path,
    )  # fmt: skip
    assert "Traceback" not in result.stderr
    results = json.loads((out / "eval_results.json").read_text())
    assert results["split"] == "test" and results["planners"]["model"]["num_scenes"] == 3

    from read_vla.cli import main

    plot = tmp_path / "plan.png"
    code = main(
        ["infer", "--model", str(out / "model"), "--image", str(tmp_path / "images" / "log0-0.png"),
         "--command", "left", "--command", "right", "--speed", "5", "--plot", str(plot)]
    )  # fmt: skip
    assert code == 0
    assert_picture(plot)
    assert oct(plot.stat().st_mode & 0o777) != oct(0o600)  # the umask, not a temporary file's mode


def load_recipe():
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_vla", REPO / "recipes" / "train_vla.py")
    recipe = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = recipe  # as an import would: dataclasses look their module up
    spec.loader.exec_module(recipe)
    return recipe


def test_a_gpu_launch_without_a_gpu_is_one_line(monkeypatch, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    monkeypatch.setenv("ACCELERATE_USE_CPU", "False")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0")  # what single_gpu.yaml's gpu_ids sets
    assert load_recipe().main(["--config", str(DEBUG)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no usable CUDA GPU" in err[0] and "cpu.yaml" in err[0]


def test_the_recipe_evaluates_on_the_splits_that_exist(tmp_path):
    fit_evaluation_to_splits = load_recipe().fit_evaluation_to_splits

    def dataset(*splits: str) -> Path:
        folder = tmp_path / "-".join(splits)
        folder.mkdir()
        (folder / "dataset_dict.json").write_text(json.dumps({"splits": list(splits)}))
        return folder

    notes: list[str] = []
    config = load_config(DEBUG, [f"data.path={dataset('train', 'validation')}", "eval.every_steps=5"])
    fit_evaluation_to_splits(config, notes.append)
    assert config.data.test_split == "validation" and config.eval.final and config.eval.every_steps == 5
    assert notes == [
        f"note: {config.data.path} has no 'test' split; the final evaluation runs on 'validation' instead"
    ]

    notes.clear()
    config = load_config(DEBUG, [f"data.path={dataset('train')}", "eval.every_steps=5"])
    fit_evaluation_to_splits(config, notes.append)
    assert not config.eval.final and config.eval.every_steps == 0 and len(notes) == 2
    assert "skipping the final evaluation" in notes[0] and "skipping the periodic evaluation" in notes[1]

    config = load_config(DEBUG, [f"data.path={dataset('train', 'test')}", "data.test_split=heldout"])
    fit_evaluation_to_splits(config, notes.append)  # a custom split name is never replaced
    assert config.data.test_split == "heldout"
