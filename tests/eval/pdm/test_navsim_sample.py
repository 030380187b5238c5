"""The logged human trajectory on the NAVSIM-format sample, against the official scorer's values.

``tests/data/navsim/sample/expected.json`` holds what navsim's own ``pdm_score`` (v2.2 line,
non-reactive agents, run_pdm_score_one_stage's EC and final score) gave on frames 5, 11 and 18.
The sample is built with our NAVSIM builder; binary sub-scores must agree exactly, EP and
the score within 0.03 (they agree to 4e-7).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from read_vla.eval import score_dataset
from read_vla.eval.pdm.score import PreparedScene, _decoded

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "navsim" / "sample"  # in the repository
BINARY = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "two_frame_extended_comfort",
)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    if not (SAMPLE / "expected.json").is_file():
        pytest.skip("the NAVSIM sample is not available")
    datasets = pytest.importorskip("datasets")
    from read_vla.data.navsim.build import build_navsim

    out = tmp_path_factory.mktemp("navsim") / "built"
    build_navsim(SAMPLE, "mini", SAMPLE / "maps", out, progress=False)
    dataset = datasets.load_from_disk(str(out))["train"]
    rows = dataset.select_columns([c for c in dataset.column_names if c != "image"])
    return rows, json.loads((SAMPLE / "expected.json").read_text())


def test_human_trajectory_scores_as_navsim_scores_it(built):
    rows, expected = built
    # The three checked frames and the frames 0.5 s before them (for EC).
    stamps = dict(zip(rows["token"], rows["timestamp"]))
    wanted = [stamps[token] for token in expected["frames"]]
    keep = [i for i, t in enumerate(rows["timestamp"]) if any(0 <= w - t <= 550_000 for w in wanted)]
    rows = rows.select(keep)
    plans = np.stack([np.asarray(row["trajectory"]) for row in rows])
    table = score_dataset(plans, rows, "v2", progress=False)
    index = {token: i for i, token in enumerate(table.tokens)}
    for token, frame in expected["frames"].items():
        official = frame["pdm"]["non_reactive_LogReplayTrafficAgents"]
        ours = {key: float(values[index[token]]) for key, values in table.columns.items()}
        for key in BINARY:
            assert ours[key] == official[key], (token, key)
        assert ours["ego_progress"] == pytest.approx(official["ego_progress"], abs=0.03)
        assert ours["score"] == pytest.approx(official["score"], abs=0.03)
        assert ours["ego_progress"] == pytest.approx(official["ego_progress"], abs=1e-5)  # as close as today
        assert ours["score"] == pytest.approx(official["score"], abs=1e-5)


def test_pdm_closed_matches_the_official_reference(built):
    rows, expected = built
    tokens = list(rows["token"])
    for token, frame in expected["frames"].items():
        scene = PreparedScene(_decoded(rows[tokens.index(token)]), "v2")
        poses = scene.pdm_closed_reference[5::5]  # the 8 poses at 0.5 .. 4 s
        np.testing.assert_allclose(poses, np.array(frame["pdm"]["pdm_closed_trajectory_ego"]), atol=0.01)
