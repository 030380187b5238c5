"""benchmarks/bench_input_bounds.py: the scene quantities it reads from a row, and its predictor."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bounds():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import bench_input_bounds

        yield bench_input_bounds
    finally:
        sys.path.remove(str(BENCHMARKS))


def _row(**changes) -> dict:
    """A straight route along x from 10 m behind the ego, one agent 20 m ahead in the lane."""
    route = np.stack([np.arange(-10.0, 101.0), np.zeros(111)], axis=1)
    boxes = np.zeros((1, 9, 5))
    boxes[0, :, :2] = (20.0, 0.5)
    row = {
        "command": "turn right",
        "ego_velocity": [6.0, 0.0],
        "ego_acceleration": [-1.0, 0.25],
        "route": route,
        "agents": {"boxes": boxes, "velocity": np.array([[3.0, 4.0]])},
        "red_lights": [np.array([[12.0, -2.0], [15.0, -2.0], [15.0, 0.0], [12.0, 0.0]])],
        "intersections": [],
    }
    row.update(changes)
    return row


def test_ego_features_are_speed_acceleration_and_the_command_one_hot(bounds):
    np.testing.assert_allclose(bounds.ego_features(_row()), [6.0, -1.0, 0.25, 0.0, 0.0, 1.0, 0.0])


def test_scene_features_of_a_straight_route_with_a_car_ahead_and_a_red_light(bounds):
    features = bounds.scene_features(_row())
    n = len(bounds.ROUTE_ARCS)
    # The route starts at its point nearest the ego (x = 0): arc length s lies at x = s.
    np.testing.assert_allclose(features[:n], bounds.ROUTE_ARCS)
    np.testing.assert_allclose(features[n : 2 * n], 0.0)
    np.testing.assert_allclose(features[bounds.ENTRIES["vehicle ahead"]], [20.0, 5.0])  # gap, |(3, 4)|
    np.testing.assert_allclose(features[bounds.ENTRIES["red light, junction"]], [12.0, bounds.FAR])


def test_an_agent_beside_the_route_or_behind_the_ego_is_not_ahead(bounds):
    for x, y in ((20.0, 3.0), (-5.0, 0.0)):
        boxes = np.zeros((1, 9, 5))
        boxes[0, :, :2] = (x, y)
        row = _row(agents={"boxes": boxes, "velocity": np.array([[3.0, 4.0]])}, red_lights=[])
        features = bounds.scene_features(row)
        np.testing.assert_allclose(features[bounds.ENTRIES["vehicle ahead"]], [bounds.FAR, 0.0])
        np.testing.assert_allclose(features[bounds.ENTRIES["red light, junction"]], [bounds.FAR, bounds.FAR])


def test_a_route_turning_left_has_positive_lateral_offsets_ahead(bounds):
    angle = np.linspace(0.0, np.pi / 2, 200)
    arc = np.stack([20.0 * np.sin(angle), 20.0 * (1.0 - np.cos(angle))], axis=1)  # radius 20 m
    features = bounds.scene_features(_row(route=arc, agents={"boxes": np.zeros((0, 9, 5))}))
    n = len(bounds.ROUTE_ARCS)
    lateral = features[n : 2 * n]
    # A point s metres along a circle of radius r is r (1 - cos(s / r)) to the left.
    inside = bounds.ROUTE_ARCS <= 20.0 * np.pi / 2
    np.testing.assert_allclose(
        lateral[inside], 20.0 * (1 - np.cos(bounds.ROUTE_ARCS[inside] / 20.0)), atol=0.05
    )


def test_the_predictor_learns_offsets_its_features_decide(bounds):
    rng = np.random.default_rng(0)
    features = {k: rng.normal(size=(n, 3)) for k, n in (("train", 400), ("validation", 100), ("test", 100))}
    weights = rng.normal(size=(3, 16))
    offsets = {k: v @ weights for k, v in features.items()}
    predicted = bounds.fit_predict(features, offsets, seed=0, steps=600)
    error = np.linalg.norm((predicted - offsets["test"].reshape(-1, 8, 2)), axis=-1).mean()
    blind = np.linalg.norm(offsets["test"].reshape(-1, 8, 2), axis=-1).mean()  # predicting zero
    assert error < 0.25 * blind


def test_the_probe_targets_are_the_named_scene_quantities(bounds):
    names, values = bounds.probe_targets(bounds.scene_features(_row())[None])
    assert names == [
        "route y at 20 m",
        "route y at 40 m",
        "gap to vehicle ahead",
        "red light distance",
        "junction distance",
    ]
    np.testing.assert_allclose(values[0], [0.0, 0.0, 20.0, 12.0, bounds.FAR])


def test_a_ridge_probe_recovers_a_linear_quantity_and_not_noise(bounds):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 20))
    y = np.stack([x @ rng.normal(size=20), rng.normal(size=500)], axis=1)  # linear, then noise
    r2 = bounds.ridge_r2(x[:400], y[:400], x[400:], y[400:])
    assert r2[0] > 0.99
    assert r2[1] < 0.05


def test_the_ridge_probe_is_the_same_in_its_dual_form(bounds):
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(60, 80)), rng.normal(size=(60, 2))  # more features than rows: dual form
    test_x, test_y = rng.normal(size=(30, 80)), rng.normal(size=(30, 2))
    wide = bounds.ridge_r2(x, y, test_x, test_y)
    # against the primal solution (F x F normal equations), the same penalty choice
    mean, std = x.mean(0), x.std(0) + 1e-6
    a, b = (x - mean) / std, (test_x - mean) / std
    folds = np.arange(60) % 5
    best = None
    for p in bounds.PROBE_PENALTIES:
        err = 0.0
        for f in range(5):
            t, v = folds != f, folds == f
            w = np.linalg.solve(a[t].T @ a[t] + p * np.eye(80), a[t].T @ (y[t] - y.mean(0)))
            err += ((a[v] @ w + y.mean(0) - y[v]) ** 2).sum()
        best = (err, p) if best is None or err < best[0] else best
    w = np.linalg.solve(a.T @ a + best[1] * np.eye(80), a.T @ (y - y.mean(0)))
    r2 = 1 - ((b @ w + y.mean(0) - test_y) ** 2).sum(0) / ((test_y - test_y.mean(0)) ** 2).sum(0)
    np.testing.assert_allclose(wide, r2, atol=1e-8)
