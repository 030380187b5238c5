"""Driving QA on NAVSIM rows: the sample's log, built as any user's, answers the route questions consistently."""

from __future__ import annotations

from read_vla.data.driving_qa import ANSWERS, JUNCTION_DISTANCES
from read_vla.data.io import load_scenes
from read_vla.data.qa_builder import build_driving_qa, load_driving_qa

from .test_build import SCENES_PER_LOG, run


def test_navsim_rows_answer_the_route_questions_and_approach_their_junction(sample):
    scenes, out = sample.parent / "scenes", sample.parent / "qa"
    assert run(sample, scenes) == 0
    build_driving_qa(scenes, out, max_answer_ratio=None, progress=False)
    qa = load_driving_qa(out, "train")
    assert len(qa) == SCENES_PER_LOG
    train, _ = load_scenes(scenes, "train")
    when = dict(zip(train["token"], train["timestamp"]))
    rows = sorted(qa, key=lambda row: when[row["token"]])
    for row in rows:
        assert {"junction_distance", "lead_vehicle", "pedestrian", "traffic_light"} <= set(row["kinds"])
        assert all(a in ANSWERS[k] for k, a in zip(row["kinds"], row["answers"]))
    # The ego drives towards a junction and through it: the distance bin never grows until it is passed.
    order = [*JUNCTION_DISTANCES[1:][::-1], "none"]  # 30 to 60 m, 15 to 30 m, under 15 m, then none
    distances = [dict(zip(r["kinds"], r["answers"]))["junction_distance"] for r in rows]
    assert distances == sorted(distances, key=order.index)
    assert len(set(distances)) >= 3
