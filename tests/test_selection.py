"""Field-aware proposal selection."""

from __future__ import annotations

import pytest
import torch

from read_vla.field import FieldGrid, GaussianRiskField
from read_vla.selection import field_select, proposal_risk

GRID = FieldGrid(x_max=20.0, y_min=-8.0, y_max=8.0)


def _field_with_blob(x: float, y: float) -> GaussianRiskField:
    """A field that is 1 near (x, y) on every slice and 0 elsewhere."""
    shape = (1, GRID.num_slices, GRID.height, GRID.width)
    weight = torch.zeros(shape)
    i, j = GRID.world_to_cell(torch.tensor([[x, y]]))[0].tolist()
    weight[0, :, i - 1 : i + 2, j - 1 : j + 2] = 1.0
    sigma = torch.full(shape, 0.7)
    return GaussianRiskField(GRID, weight, sigma, sigma)


def _straight(y: float) -> torch.Tensor:
    t = GRID.slice_times()
    return torch.stack([2.0 * t, torch.full_like(t, y), torch.zeros_like(t)], dim=-1)


def test_the_safest_eligible_proposal_wins_and_the_margin_bounds_the_choice():
    field = _field_with_blob(6.0, 0.0)  # on the straight-ahead proposal's path
    proposals = torch.stack([_straight(0.0), _straight(4.0), _straight(-4.0)])[None]  # (1, 3, 8, 3)
    risk = proposal_risk(proposals, field)[0]
    assert risk[0] > 0.05 and risk[1] < 1e-3 and risk[2] < 1e-3
    # probabilities 0.5, 0.3, 0.2 (logits are their logs)
    scores = torch.tensor([[0.5, 0.3, 0.2]]).log()
    chosen = field_select(proposals, scores, field, margin=0.25)
    assert chosen.index.tolist() == [1]  # 0.3 is within 0.25 of 0.5, and safe
    assert chosen.eligible.tolist() == [[True, True, False]]
    torch.testing.assert_close(chosen.trajectories, proposals[:, 1])
    assert field_select(proposals, scores, field, margin=0.0).index.tolist() == [0]  # the planner's own
    # margin 1 ignores the scores: the lower-risk of the two off-path proposals
    assert field_select(proposals, scores, field, margin=1.0).index.item() == 1 + int(risk[1:].argmin())


def test_on_an_empty_field_the_top_scored_proposal_is_kept():
    shape = (2, GRID.num_slices, GRID.height, GRID.width)
    field = GaussianRiskField(GRID, torch.zeros(shape), torch.full(shape, 1.0), torch.full(shape, 1.0))
    proposals = torch.stack([_straight(0.0), _straight(2.0), _straight(-2.0)])[None].expand(2, 3, 8, 3)
    scores = torch.tensor([[0.1, 2.0, 0.3], [1.0, 0.0, 3.0]])
    assert field_select(proposals, scores, field, margin=1.0).index.tolist() == [1, 2]
    # equal scores: margin 0 keeps the planner's own (first) choice, whatever the risks
    tied = torch.zeros(2, 3)
    assert field_select(proposals, tied, field, 0.0).index.tolist() == [0, 0]


def test_bad_arguments_are_named():
    field = _field_with_blob(6.0, 0.0)
    proposals = _straight(0.0)[None, None]
    with pytest.raises(ValueError, match=r"margin must lie in \[0, 1\]"):
        field_select(proposals, torch.zeros(1, 1), field, margin=1.5)
    with pytest.raises(ValueError, match=r"scores must have shape \(1, 1\), got \(1, 2\)"):
        field_select(proposals, torch.zeros(1, 2), field)
    with pytest.raises(ValueError, match="proposals have 4 poses but the field has 8 slices"):
        proposal_risk(proposals[:, :, :4], field)
