"""Our PDM score against the official navsim code on logs made for it (``official/*.json``).

Each case file holds a log spec written through the NAVSIM sample's map (``official_logs.py``),
the frames scored and their plans, and what navsim v1.1 (PDMS) and v2.2 (EPDMS; EC for the
logged plan where the log has a scene 0.5 s earlier, other plans without it) gave for them (``dev/pdm_official/score_official.py``). The log is built into rows with our
NAVSIM builder and scored with our port: binary sub-scores must agree exactly, EP and the
score within 0.01, except where a case lists a known deviation.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from . import official_logs

CASES = sorted((Path(__file__).resolve().parent / "official").glob("*.json"))
SAMPLE = Path(__file__).resolve().parents[2] / "data" / "navsim" / "sample"
CONTINUOUS = ("ego_progress", "score")
FIRST_SCENE_FRAME = 3  # a scene needs 3 history frames before its current one
TOLERANCE = 0.01


def port_values(case: dict, workdir: Path) -> dict:
    """``{version: {frame: {plan: sub-scores}}}`` of our port on ``case``'s log."""
    datasets = pytest.importorskip("datasets")
    from read_vla.data.navsim import RowOptions
    from read_vla.data.navsim.build import build_navsim
    from read_vla.eval.pdm.score import PreparedScene, _decoded

    root = workdir / "navsim"
    (root / "navsim_logs" / "mini").mkdir(parents=True)
    shutil.copytree(SAMPLE / "sensor_blobs", root / "sensor_blobs")
    official_logs.write_log(case["log"], SAMPLE, root)
    frames = official_logs.log_frames(case["log"], SAMPLE)
    options = RowOptions(image_size=(64, 36))  # the scorer never reads the image
    build_navsim(root, "mini", SAMPLE / "maps", workdir / "built", row_options=options, progress=False)
    rows = datasets.load_from_disk(str(workdir / "built"))["train"]
    rows = rows.select_columns([c for c in rows.column_names if c != "image"])
    by_token = {row["token"]: row for row in rows}
    out: dict = {}
    for version in ("v1", "v2"):
        out[version] = {}
        for scored in case["scored"]:
            index = int(scored["frame"])
            scene = PreparedScene(_decoded(by_token[frames[index]["token"]]), version)
            values = {}
            for name, plan in scored["plans"].items():
                poses = official_logs.plan_poses(frames, index, plan)
                human_filter = version == "v2" and case.get("human_penalty_filter", True)
                previous = None
                if version == "v2" and name == "logged" and index - 1 >= FIRST_SCENE_FRAME:
                    # EC against the logged plan 0.5 s earlier, as the official values have it.
                    before = PreparedScene(_decoded(by_token[frames[index - 1]["token"]]), version)
                    previous = (official_logs.plan_poses(frames, index - 1, plan), before)
                values[name] = scene.score(poses, human_penalty_filter=human_filter, previous=previous)
            out[version][str(index)] = values
    return out


def disagreements(case: dict, ours: dict) -> list[str]:
    """``"version frame F plan key"`` wherever ours and the official value disagree."""
    found = []
    for version, frames in case.get("official", {}).items():
        for frame, official in frames.items():
            for plan, values in official["plans"].items():
                mine = ours[version][frame][plan]
                for key, value in values.items():
                    if key == "raw_progress":
                        continue
                    tolerance = TOLERANCE if key in CONTINUOUS else 0.0
                    if not math.isclose(mine[key], value, abs_tol=tolerance + 1e-9):
                        found.append(f"{version} frame {frame} {plan} {key}")
    return found


@pytest.mark.parametrize("path", CASES, ids=[p.stem for p in CASES])
def test_port_agrees_with_the_official_scorer(path, tmp_path):
    if not (SAMPLE / "maps").is_dir():
        pytest.skip("the NAVSIM sample is not available")
    pytest.importorskip("pyogrio")
    case = json.loads(path.read_text())
    assert set(case["official"]) == {"v1", "v2"}, "run dev/pdm_official/score_official.py under both versions"
    ours = port_values(case, tmp_path)
    # A case may list what still disagrees and why (``known_deviations``, the README's list).
    assert sorted(disagreements(case, ours)) == sorted(case.get("known_deviations", []))


def test_tracker_velocity_fit_keeps_navsims_penalty_matrix():
    """A uniform 2.5 m/s^2 stop from 10 m/s: navsim's fit (batch_lqr_utils.py, v2.2 and v1.1)
    gives these velocities, not the exact 10, 7.5, 5, 0.25 that a true jerk penalty would."""
    from read_vla.eval.pdm import config
    from read_vla.eval.pdm.simulation import _fit_profiles

    t = 0.1 * np.arange(41)
    poses = np.stack([10 * t - 1.25 * t**2, np.zeros(41), np.zeros(41)], axis=-1)[None]
    velocity, _ = _fit_profiles(poses, 0.1, config.TRACKER)
    np.testing.assert_allclose(velocity[0, [0, 10, 20, 39]], [9.720492, 7.37499, 4.875, 0.101653], atol=2e-6)
