"""Field quality: AUROC closed forms, interior cells, across-scene spread, the scene-blind reference."""

from __future__ import annotations

import numpy as np
import pytest

from read_vla.eval.field_quality import (
    auroc,
    field_quality,
    interior_mask,
    scene_blind_fields,
    scene_blind_reference,
)


def test_auroc_closed_forms():
    labels = np.array([0, 0, 1, 1], dtype=bool)
    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), labels) == 1.0
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), labels) == 0.0
    assert auroc(np.full(4, 0.3), labels) == 0.5  # ties count one half
    # One positive below one negative out of 2 x 2 pairs: 3 of 4 pairs ordered.
    assert auroc(np.array([0.1, 0.5, 0.4, 0.9]), labels) == pytest.approx(0.75)
    assert np.isnan(auroc(np.array([0.1, 0.2]), np.array([True, True])))


def test_auroc_matches_the_pair_count_on_random_data():
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 60).astype(float)  # many ties
    labels = rng.random(60) < 0.4
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean()
    assert auroc(scores, labels) == pytest.approx(pairs)


def _scenes(num: int = 6, T: int = 2, H: int = 20, W: int = 16, seed: int = 0):
    rng = np.random.default_rng(seed)
    non_drivable = np.zeros((num, H, W), dtype=bool)
    agents = np.zeros((num, T, H, W), dtype=bool)
    for n in range(num):
        edge = int(rng.integers(3, 7))  # the road's width differs per scene
        non_drivable[n, :, :edge] = True
        non_drivable[n, :, W - edge :] = True
        row = int(rng.integers(5, 14))
        agents[n, :, row : row + 2, 7:9] = True
    return non_drivable, agents


def test_a_perfect_field_scores_one_and_a_constant_one_half():
    non_drivable, agents = _scenes()
    N, T, H, W = agents.shape
    perfect = 2.0 * non_drivable[:, None] + agents  # off-road above agents above free road
    quality = field_quality(perfect, non_drivable, agents, border=2)
    assert quality["auroc_non_drivable"] == 1.0 and quality["auroc_agent"] == 1.0
    assert quality["mean_on_non_drivable"] == 2.0 and quality["mean_on_free"] == 0.0
    assert quality["mean_on_agent"] == 1.0
    assert quality["relative_spread"] > 0.1
    constant = field_quality(np.full((N, T, H, W), 0.4), non_drivable, agents, border=2)
    assert constant["auroc_non_drivable"] == 0.5 and constant["auroc_agent"] == 0.5
    assert constant["relative_spread"] == pytest.approx(0.0, abs=1e-12)
    assert constant["mean_field"] == pytest.approx(0.4)
    inverted = field_quality(2.0 - perfect, non_drivable, agents, border=2)
    assert inverted["auroc_non_drivable"] == 0.0  # higher on the road than off it


def test_agent_auroc_leaves_non_drivable_cells_out():
    non_drivable, agents = _scenes()
    # High off the road and on agents, zero on free road: the edge must not count as a miss.
    values = np.maximum(non_drivable[:, None] * 2.0, agents * 1.0)
    assert field_quality(values, non_drivable, agents, border=2)["auroc_agent"] == 1.0


def test_border_cells_are_left_out():
    non_drivable, agents = _scenes()
    values = 2.0 * non_drivable[:, None] + agents
    values[:, :, :2, :] = 2.0 - values[:, :, :2, :]  # garbage within the first two rows only
    assert field_quality(values, non_drivable, agents, border=2)["auroc_non_drivable"] == 1.0
    assert field_quality(values, non_drivable, agents, border=0)["auroc_non_drivable"] < 1.0
    mask = interior_mask(20, 16, 2)
    assert mask.sum() == 16 * 12 and not mask[1].any() and mask[2, 2]
    with pytest.raises(ValueError, match="border"):
        interior_mask(20, 16, 8)


def test_scene_blind_reference_ignores_the_scene():
    non_drivable, agents = _scenes()
    reference = scene_blind_reference(non_drivable, agents, border=2)
    # One map per fold, each from the scenes outside it: nearly the same field for every scene.
    assert 0 < reference["relative_spread"] < 0.5
    assert 0.5 < reference["auroc_non_drivable"] < 1.0  # roads are often, not always, that wide
    assert 0.5 < reference["auroc_agent"] < 1.0


def test_scene_blind_fields_are_the_frequencies_outside_each_fold():
    non_drivable, agents = _scenes(num=7)
    ndr, agent = scene_blind_fields(non_drivable, agents, folds=3)
    for n in range(7):
        others = [m for m in range(7) if m % 3 != n % 3]
        np.testing.assert_allclose(ndr[n, 0], non_drivable[others].mean(axis=0))
        drivable = ~non_drivable[others][:, None]
        covered = (agents[others] & drivable).sum(axis=0)
        count = drivable.sum(axis=0)
        expected = np.where(count > 0, covered / np.maximum(count, 1), 0.0)
        np.testing.assert_allclose(agent[n], expected)


def test_the_agent_reference_ranks_by_cover_among_drivable_scenes():
    # Four kinds of scene, one of each in every fold, so each fold's map is the frequencies of
    # all scenes. Cell a is drivable in kinds 0 and 1 and then always holds an agent; cell b is
    # always drivable and holds one in kinds 0-2. Among drivable cells a is the surer bet
    # (1 against 3/4), although it is drivable half as often (plain shares 1/2 against 3/4).
    kind = np.arange(20) // 5
    non_drivable = np.zeros((20, 1, 2), dtype=bool)
    agents = np.zeros((20, 1, 1, 2), dtype=bool)
    non_drivable[kind >= 2, 0, 0] = True
    agents[kind <= 1, 0, 0, 0] = True
    agents[kind <= 2, 0, 0, 1] = True
    _, agent = scene_blind_fields(non_drivable, agents)
    np.testing.assert_allclose(agent[:, 0, 0], np.broadcast_to([1.0, 0.75], (20, 2)))
    # 10 agents on a above the 5 free b cells, 15 on b tied with them: (50 + 37.5) / 125 pairs.
    assert scene_blind_reference(non_drivable, agents, border=0)["auroc_agent"] == pytest.approx(0.7)


def test_a_reference_that_cannot_memorise_scenes_scores_scattered_agents_at_chance():
    # Each scene's agent sits on a cell of its own: a map fitted on the same scenes would mark
    # exactly those cells (AUROC near 1); the other folds' frequencies know nothing of them.
    rng = np.random.default_rng(0)
    N, H, W = 40, 12, 12
    non_drivable = np.zeros((N, H, W), dtype=bool)
    agents = np.zeros((N, 1, H, W), dtype=bool)
    cells = rng.permutation(H * W)[:N]
    agents[np.arange(N), 0, cells // W, cells % W] = True
    assert scene_blind_reference(non_drivable, agents, border=0)["auroc_agent"] < 0.55
    with pytest.raises(ValueError, match="at least 2 scenes"):
        scene_blind_reference(non_drivable[:1], agents[:1])
    with pytest.raises(ValueError, match=r"agent_occupancy must have shape \(40, T, 12, 12\)"):
        scene_blind_reference(non_drivable, agents[:, :, :-1])


def test_shapes_are_checked():
    non_drivable, agents = _scenes()
    with pytest.raises(ValueError, match=r"non_drivable must have shape"):
        field_quality(np.zeros(agents.shape), non_drivable[:, :-1], agents)
