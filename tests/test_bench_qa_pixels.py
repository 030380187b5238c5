"""benchmarks/bench_qa_pixels.py: the answers it reads from a QA build, its baseline and its linear probe."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import bench_qa_pixels

        yield bench_qa_pixels
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_answers_are_indices_into_their_kind_and_unasked_kinds_are_minus_one(bench, tmp_path):
    from read_vla.data.builders import build_synthetic
    from read_vla.data.driving_qa import ANSWERS, GATED_KINDS
    from read_vla.data.qa_builder import build_driving_qa, load_driving_qa

    build_synthetic(tmp_path / "scenes", 12, seed=0, progress=False)
    build_driving_qa(tmp_path / "scenes", tmp_path / "qa", progress=False)
    split = load_driving_qa(tmp_path / "qa", "train")
    pixels, labels = bench.image_arrays(split, GATED_KINDS)
    assert pixels.dtype == torch.uint8 and pixels.shape[:2] == (len(split), 3)
    for index, row in enumerate(split):
        asked = dict(zip(row["kinds"], row["answers"]))
        for kind in GATED_KINDS:
            expected = ANSWERS[kind].index(asked[kind]) if kind in asked else -1
            assert int(labels[kind][index]) == expected


def test_the_baseline_is_the_train_splits_commonest_answer(bench):
    train = {"lead_vehicle": torch.tensor([0, 1, 1, -1, 1])}
    test = {"lead_vehicle": torch.tensor([1, 0, 0, 0, -1])}
    assert bench.majority(train, test) == {"lead_vehicle": 0.25}


def test_the_probe_reads_a_separable_answer_and_not_noise(bench):
    rng = np.random.default_rng(0)
    features = [rng.normal(size=(n, 6)) for n in (200, 100, 100)]
    labels = [{"lead_vehicle": torch.as_tensor((x[:, 2] > 0).astype(np.int64))} for x in features]
    read = bench.linear_probe(features[0], labels[0], features[1], labels[1], features[2], labels[2])
    assert read["lead_vehicle"] >= 0.95  # the L2 penalty may misplace a point at the boundary
    noise = [{"lead_vehicle": torch.as_tensor(rng.integers(0, 2, len(x)))} for x in features]
    chance = bench.linear_probe(features[0], noise[0], features[1], noise[1], features[2], noise[2])
    assert chance["lead_vehicle"] < 0.7
