"""Does the risk field mark where danger is? Separability of masked cells, and scene dependence.

READ's premise is that the field ``R`` is high where the scene is dangerous: off the road
(the non-drivable constraint, Eq. 3) and where other agents will be (Eq. 4). ADE cannot
show that; these measures do, from the field's grid samples ``C`` (``(N, T, H, W)``, e.g.
``GaussianRiskField.sample_grid()``) and the scenes' masks:

- ``auroc_non_drivable``: the area under the ROC curve of the time-averaged field as a
  score separating non-drivable from drivable cells, pooled over scenes. 1 = every
  non-drivable cell scores above every drivable one; 0.5 = no better than a coin; below 0.5
  = the field is higher on the road than off it.
- ``auroc_agent``: per slice, agent-covered drivable cells against free drivable cells
  (non-drivable cells are left out: the road's edge must not pass for an agent), averaged
  over the slices that have both kinds; ``auroc_agent_per_slice`` lists them.
- Only interior cells count, ``border`` cells away from the grid's edge: a Gaussian near the
  edge loses the mass of neighbours beyond it, so border cells cannot reach the same values.
- ``relative_spread``: the per-cell standard deviation of the time-averaged field across
  scenes, averaged over cells, divided by the field's mean: near 0 for a field that is the
  same for every scene, whatever its shape.
- ``mean_on_*``: the mean field on non-drivable, drivable, agent and free-drivable cells.

``scene_blind_reference`` scores the best fields that ignore the scene, one per measure, each
scene judged by the mask frequencies of the scenes outside its fold (5 folds, so the reference cannot
memorise the scene it scores: frequencies from the same scenes mark every agent they hold):
for the non-drivable AUROC each cell's share of non-drivable scenes; for the agent AUROC each cell's share of agent cover among the scenes where it is
drivable. A field that reads its scene should beat both; one that only learned where roads
and agents usually are matches them at best.
"""

from __future__ import annotations

import numpy as np

DEFAULT_BORDER = 4  # cells; the field's own cut-off radius is larger, but a 4-cell margin keeps most cells


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for binary ``labels`` (ties count one half).

    The Mann-Whitney statistic: the probability that a random positive scores above a
    random negative. NaN when either class is empty.

    Args:
        scores: ``(n,)`` real values.
        labels: ``(n,)`` bool.
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels, dtype=bool).ravel()
    if scores.shape != labels.shape:
        raise ValueError(f"scores and labels must have the same size, got {scores.size} and {labels.size}")
    n_pos = int(labels.sum())
    n_neg = labels.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    # Average 1-based ranks over runs of equal scores.
    starts = np.flatnonzero(np.r_[True, sorted_scores[1:] != sorted_scores[:-1]])
    ends = np.r_[starts[1:], scores.size]
    average = 0.5 * (starts + ends + 1)  # mean of ranks start+1 .. end
    ranks = np.empty(scores.size)
    ranks[order] = np.repeat(average, ends - starts)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def interior_mask(height: int, width: int, border: int = DEFAULT_BORDER) -> np.ndarray:
    """``(H, W)`` bool: cells at least ``border`` cells away from every edge of the grid."""
    if border < 0 or 2 * border >= min(height, width):
        raise ValueError(f"border must lie in [0, {min(height, width) // 2}), got {border}")
    mask = np.zeros((height, width), dtype=bool)
    mask[border : height - border, border : width - border] = True
    return mask


def _check(values: np.ndarray, non_drivable: np.ndarray, agent_occupancy: np.ndarray | None):
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 4:
        raise ValueError(f"field values must have shape (N, T, H, W), got {values.shape}")
    N, T, H, W = values.shape
    non_drivable = np.asarray(non_drivable, dtype=bool)
    if non_drivable.shape != (N, H, W):
        raise ValueError(f"non_drivable must have shape ({N}, {H}, {W}), got {non_drivable.shape}")
    if agent_occupancy is not None:
        agent_occupancy = np.asarray(agent_occupancy, dtype=bool)
        if agent_occupancy.shape != (N, T, H, W):
            raise ValueError(
                f"agent_occupancy must have shape ({N}, {T}, {H}, {W}), got {agent_occupancy.shape}"
            )
    return values, non_drivable, agent_occupancy


def field_quality(
    values: np.ndarray,
    non_drivable: np.ndarray,
    agent_occupancy: np.ndarray | None = None,
    border: int = DEFAULT_BORDER,
) -> dict:
    """The field's separability of masked cells and its variation across scenes.

    Args:
        values: ``(N, T, H, W)`` field grid samples ``C`` of ``N`` scenes.
        non_drivable: ``(N, H, W)`` bool.
        agent_occupancy: ``(N, T, H, W)`` bool cells covered by future agent boxes, or ``None``.
        border: interior margin in cells (see the module docstring).

    Returns:
        ``{"num_scenes", "auroc_non_drivable", "auroc_agent", "auroc_agent_per_slice",
        "relative_spread", "mean_field", "mean_on_non_drivable", "mean_on_drivable",
        "mean_on_agent", "mean_on_free"}``; NaN where a class is empty.
    """
    values, non_drivable, agent_occupancy = _check(values, non_drivable, agent_occupancy)
    N, T, H, W = values.shape
    inside = interior_mask(H, W, border)  # (H, W)
    averaged = values.mean(axis=1)  # (N, H, W)
    cells = np.broadcast_to(inside, (N, H, W))
    drivable = ~non_drivable & cells
    out: dict = {"num_scenes": N, "border_cells": border}
    out["auroc_non_drivable"] = auroc(averaged[cells], non_drivable[cells])
    out["mean_field"] = float(averaged[cells].mean())
    out["mean_on_non_drivable"] = _mean(averaged[non_drivable & cells])
    out["mean_on_drivable"] = _mean(averaged[drivable])
    mean = float(averaged[:, inside].mean())
    spread = float(averaged[:, inside].std(axis=0).mean()) if N > 1 else float("nan")
    out["relative_spread"] = spread / mean if mean > 0 else float("nan")
    if agent_occupancy is not None:
        per_slice, on_agent, on_free = [], [], []
        for k in range(T):
            occupied = agent_occupancy[:, k] & drivable  # (N, H, W)
            free = ~agent_occupancy[:, k] & drivable
            judged = occupied | free
            per_slice.append(auroc(values[:, k][judged], occupied[judged]))
            on_agent.append(values[:, k][occupied])
            on_free.append(values[:, k][free])
        finite = [a for a in per_slice if np.isfinite(a)]
        out["auroc_agent"] = float(np.mean(finite)) if finite else float("nan")
        out["auroc_agent_per_slice"] = per_slice
        out["mean_on_agent"] = _mean(np.concatenate(on_agent))
        out["mean_on_free"] = _mean(np.concatenate(on_free))
    return out


REFERENCE_FOLDS = 5


def scene_blind_fields(
    non_drivable: np.ndarray, agent_occupancy: np.ndarray | None = None, folds: int = REFERENCE_FOLDS
) -> tuple[np.ndarray, np.ndarray | None]:
    """The scene-blind fields of ``scene_blind_reference``: ``(N, 1, H, W)`` and ``(N, T, H, W)``.

    Scene ``n`` lies in fold ``n % folds`` and gets the frequencies of the scenes outside its
    fold: at cell ``c`` the share where ``c`` is non-drivable, and at slice ``k`` the share of
    the scenes with ``c`` drivable where an agent covers ``c`` (0 where none has ``c``
    drivable). Ranking drivable cells by that conditional share is the best one map can do
    on the agent AUROC, which judges drivable cells only; the plain share would rank rarely
    drivable cells low however often they hold an agent when they are drivable. Within a fold
    the map is one constant per cell (ties, not a bias: leaving each scene out alone would
    score it lower exactly where it is masked).
    """
    non_drivable = np.asarray(non_drivable, dtype=bool)
    N, H, W = non_drivable.shape
    folds = min(folds, N)
    if folds < 2:
        raise ValueError(f"the scene-blind reference needs at least 2 scenes (one fold held out), got {N}")
    fold = np.arange(N) % folds
    if agent_occupancy is not None:
        agent_occupancy = np.asarray(agent_occupancy, dtype=bool)
        if agent_occupancy.ndim != 4 or agent_occupancy.shape[0] != N or agent_occupancy.shape[2:] != (H, W):
            raise ValueError(
                f"agent_occupancy must have shape ({N}, T, {H}, {W}), got {agent_occupancy.shape}"
            )
        drivable = ~non_drivable[:, None]  # (N, 1, H, W)
        covered = agent_occupancy & drivable  # agents on drivable cells only, as the AUROC judges them
        agents = np.zeros(agent_occupancy.shape)
    ndr = np.zeros((N, 1, H, W))
    for f in range(folds):
        inside, outside = fold == f, fold != f
        ndr[inside] = non_drivable[outside].mean(axis=0)
        if agent_occupancy is not None:
            count = drivable[outside].sum(axis=0)  # (1, H, W)
            share = np.divide(
                covered[outside].sum(axis=0), count, out=np.zeros(covered.shape[1:]), where=count > 0
            )
            agents[inside] = share
    return ndr, (agents if agent_occupancy is not None else None)


def scene_blind_reference(
    non_drivable: np.ndarray, agent_occupancy: np.ndarray | None = None, border: int = DEFAULT_BORDER
) -> dict:
    """``field_quality`` of the scene-blind fields (``scene_blind_fields``), one per measure.

    The non-drivable keys (``auroc_non_drivable``, ``mean_field``, ``mean_on_non_drivable``,
    ``mean_on_drivable``, ``relative_spread``) come from the non-drivable frequencies, the agent
    keys (``auroc_agent``, ``auroc_agent_per_slice``, ``mean_on_agent``, ``mean_on_free``) from
    the conditional agent frequencies. Needs at least 2 scenes.
    """
    ndr, agents = scene_blind_fields(non_drivable, agent_occupancy)
    out = field_quality(ndr, non_drivable, None, border)
    if agents is not None:
        agent_keys = ("auroc_agent", "auroc_agent_per_slice", "mean_on_agent", "mean_on_free")
        judged = field_quality(agents, non_drivable, agent_occupancy, border)
        out.update({key: judged[key] for key in agent_keys})
    return out


def _mean(values: np.ndarray) -> float:
    return float(values.mean()) if values.size else float("nan")
