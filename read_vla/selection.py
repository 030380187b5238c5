"""Field-aware proposal selection: among the proposals the planner scores about as well as
its best, take the one the field deems safest.

The planner ranks its ``M`` proposals with score logits; by default it takes the top one.
``field_select`` keeps the top-scored proposal and every proposal whose score probability
(softmax over the ``M`` logits) is strictly within ``margin`` of the best's, and picks among them the one with the lowest
mean risk along its poses (pose ``k`` queried at slice ``k``). With ``margin = 0`` it is the
planner's own choice; with ``margin = 1`` it ignores the scores. It changes
nothing in training and needs no extra forward pass: the field and the proposals come from
the same prefill. Not in the paper: an inference-time use of the field beside refinement.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from read_vla.field import GaussianRiskField


@dataclass
class Selection:
    """``field_select``'s result for ``B`` scenes."""

    trajectories: torch.Tensor  # (B, K, 3) the chosen proposals
    index: torch.Tensor  # (B,) long, which proposal
    mean_risk: torch.Tensor  # (B, M) mean risk of every proposal along its poses
    eligible: torch.Tensor  # (B, M) bool, within the margin of the best score


def proposal_risk(proposals: torch.Tensor, field: GaussianRiskField) -> torch.Tensor:
    """``(B, M)`` mean risk of each proposal ``(B, M, K, >=2)``, pose ``k`` at slice ``k``."""
    if proposals.dim() != 4 or proposals.shape[0] != field.batch_size:
        raise ValueError(
            f"proposals must have shape (B={field.batch_size}, M, K, 3), got {tuple(proposals.shape)}"
        )
    B, M, K = proposals.shape[:3]
    if K != field.grid.num_slices:
        raise ValueError(f"proposals have {K} poses but the field has {field.grid.num_slices} slices")
    points = proposals[..., :2].to(field.dtype).reshape(B, M * K, 2)
    index = torch.arange(K, device=points.device).repeat(M).expand(B, M * K)
    return field.query(points, index).reshape(B, M, K).mean(dim=-1)


def field_select(
    proposals: torch.Tensor, scores: torch.Tensor, field: GaussianRiskField, margin: float = 0.1
) -> Selection:
    """The lowest-risk proposal among those scored within ``margin`` of the best.

    Args:
        proposals: ``(B, M, K, 3)`` poses in the ego frame.
        scores: ``(B, M)`` score logits.
        field: the scenes' field (``B`` scenes, ``K`` slices).
        margin: in ``[0, 1]``, on the softmax probabilities of the scores.

    Returns:
        ``Selection``; ties in risk go to the higher-scored proposal.
    """
    if not 0.0 <= float(margin) <= 1.0:
        raise ValueError(f"margin must lie in [0, 1] (a difference of score probabilities), got {margin}")
    if scores.shape != proposals.shape[:2]:
        raise ValueError(f"scores must have shape {tuple(proposals.shape[:2])}, got {tuple(scores.shape)}")
    with torch.no_grad():
        probability = scores.float().softmax(dim=-1)
        top = probability.argmax(dim=-1, keepdim=True)  # the planner's own choice, always eligible
        eligible = probability > probability.gather(-1, top) - float(margin)
        eligible.scatter_(-1, top, True)
        risk = proposal_risk(proposals, field)
        lowest = torch.where(eligible, risk, torch.inf).min(dim=-1, keepdim=True).values
        tied = eligible & (risk == lowest)
        # Among equally safe proposals, the higher-scored one.
        index = torch.where(tied, probability, -torch.inf).argmax(dim=-1)
        chosen = proposals[torch.arange(proposals.shape[0], device=proposals.device), index]
    return Selection(chosen, index, risk, eligible)
