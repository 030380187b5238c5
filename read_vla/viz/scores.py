"""Plots of an evaluation: sub-score bars, the terminal-risk survival function, worst scenes.

- ``plot_subscores``: one group of bars per PDM sub-score (and the total), one bar per planner.
- ``plot_risk_survival``: ``S(r) = P(terminal risk > r)`` over scenes, per planner: the
  consistency diagnostic of the paper (Fig. "consistency"): a planner aligned with its field
  ends most trajectories where the field is near zero, with a thin tail of risky ones.
- ``plot_scene_review``: one scene's field slices with the map, the agents, the proposals and
  the trajectories (before and after refinement, the expert), titled with its scores.

Figures use matplotlib's Agg canvas (no pyplot state) and are written atomically; an
existing file is only replaced with ``overwrite=True``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.patches import Polygon

from read_vla.viz.field import (
    _box_corners,
    _new_figure,
    _trajectory_items,
    non_drivable_handle,
    plot_field,
    save_figure,
)

PALETTE = ("#1565c0", "#ef6c00", "#2e7d32", "#6a1b9a", "#c62828", "#00838f", "#9e9d24", "#4e342e")
PROPOSAL_COLOUR = "#b0bec5"


def _finish(fig, out, overwrite: bool):
    return fig if out is None else save_figure(fig, out, overwrite)


def _colours(planners: Sequence[str]) -> dict[str, str]:
    """One colour per planner, shared by a planner and its refined copy (``name+refine``)."""
    bases: list[str] = []
    for name in planners:
        base = name.split("+refine")[0]
        if base not in bases:
            bases.append(base)
    return {name: PALETTE[bases.index(name.split("+refine")[0]) % len(PALETTE)] for name in planners}


def subscore_range(values, *, margin: float = 0.25, least: float = 0.02) -> tuple[float, float]:
    """The axis range of one sub-score's panel: the values' span, padded, inside [0, 1].

    The span is widened to at least ``least`` and padded by ``margin`` of itself on each
    side, so that differences of a few hundredths between planners are visible; it is then
    shifted (not shrunk) to stay inside [0, 1]. NaN values are ignored; with none left the
    range is [0, 1].
    """
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if not len(values):
        return 0.0, 1.0
    low, high = float(values.min()), float(values.max())
    span = max(high - low, least)
    pad = margin * span
    middle = (low + high) / 2
    low, high = middle - span / 2 - pad, middle + span / 2 + pad
    width = min(high - low, 1.0)
    low = min(max(low, 0.0), 1.0 - width)
    return low, low + width


def plot_subscores(
    means: Mapping[str, Mapping[str, float]],
    columns: Sequence[str],
    labels: Mapping[str, str] | None = None,
    *,
    title: str | None = None,
    out=None,
    overwrite: bool = False,
):
    """Small multiples: one panel per column (sub-score or total), one dot per planner.

    Each panel's axis spans that column's values (``subscore_range``), not [0, 1], so the
    differences that matter stay visible; every dot carries its value. Dots (not bars) are
    drawn because the axis does not start at 0. A planner's refined copy (``name+refine``)
    shares its colour, drawn hollow.

    Args:
        means: planner -> column -> mean value in [0, 1] (NaN or missing: no dot).
        columns: the columns to draw, in order.
        labels: column -> panel title (e.g. NAVSIM's abbreviations); default the column names.
        title: figure title.
        out: file to write (PNG, PDF or SVG); without it the figure is returned.
        overwrite: replace an existing ``out``.
    """
    planners = list(means)
    if not planners or not columns:
        raise ValueError("plot_subscores needs at least one planner and one column")
    labels = dict(labels or {})
    ncols = min(4, len(columns))
    nrows = -(-len(columns) // ncols)
    panel_height = 0.28 * len(planners) + 0.9
    fig = _new_figure(2.9 * ncols + 1.2, panel_height * nrows + (0.5 if title else 0.2))
    colours = _colours(planners)
    rows = np.arange(len(planners))[::-1]  # the first planner on top
    for c, column in enumerate(columns):
        ax = fig.add_subplot(nrows, ncols, c + 1)
        values = np.array([float(means[planner].get(column, np.nan)) for planner in planners])
        low, high = subscore_range(values)
        for row, planner, value in zip(rows, planners, values):
            if not np.isfinite(value):
                ax.text(low + 0.02 * (high - low), row, "n/a", va="center", fontsize=7, color="#757575")
                continue
            refined = "+refine" in planner
            ax.plot(
                [value],
                [row],
                marker="o",
                markersize=7,
                linestyle="none",
                color=colours[planner],
                markerfacecolor="white" if refined else colours[planner],
                markeredgewidth=1.6,
            )
            ax.annotate(
                f"{value:.3f}",
                (value, row),
                xytext=(6, 0),
                textcoords="offset points",
                va="center",
                fontsize=7,
            )
        ax.set_xlim(low, high + 0.18 * (high - low))  # room for the value labels
        ax.set_xticks([t for t in ax.get_xticks() if low - 1e-9 <= t <= high + 1e-9])  # none beyond 1
        ax.set_ylim(-0.7, len(planners) - 0.3)
        ax.set_yticks(rows, planners if c % ncols == 0 else [""] * len(planners), fontsize=7)
        ax.set_title(labels.get(column, column), fontsize=9)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _finish(fig, out, overwrite)


def survival(values) -> tuple[np.ndarray, np.ndarray]:
    """The empirical survival function ``S(r) = P(value > r)`` as a step curve ``(r, S)``.

    Returns the sorted values and, at each, the fraction of values strictly above it; the
    curve starts at ``(0, P(value > 0))`` for non-negative values.
    """
    values = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    if values.size == 0:
        raise ValueError("survival needs at least one value")
    if not np.isfinite(values).all():
        raise ValueError("survival values contain NaN or Inf")
    n = values.size
    above = n - np.searchsorted(values, values, side="right")  # count strictly greater
    start = min(0.0, float(values[0]))
    r = np.concatenate([[start], values])
    s = np.concatenate([[float((values > start).sum()) / n], above / n])
    return r, s


def plot_risk_survival(
    risks: Mapping[str, np.ndarray],
    *,
    rho: float | None = None,
    highlight: str | None = None,
    title: str | None = None,
    out=None,
    overwrite: bool = False,
):
    """Survival function of terminal risk, one curve per planner (log-scaled fraction).

    Args:
        risks: planner -> ``(N,)`` field values at the final pose of each trajectory.
        rho: the refinement threshold, drawn as a vertical line.
        highlight: planner drawn bold (e.g. ``model``).
        title: axes title.
        out: file to write; without it the figure is returned.
        overwrite: replace an existing ``out``.
    """
    if not risks:
        raise ValueError("plot_risk_survival needs at least one planner")
    fig = _new_figure(6.4, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    smallest = 1.0
    colours = _colours(list(risks))
    for planner, values in risks.items():
        r, s = survival(values)
        smallest = min(smallest, 1.0 / len(r))
        bold = planner == highlight
        median = float(np.median(values))
        ax.step(
            r,
            np.maximum(s, 0.5 / len(r)),
            where="post",
            color=colours[planner],
            linewidth=2.2 if bold else 1.2,
            linestyle="-" if bold or "+refine" not in planner else "--",
            label=f"{planner} (median {median:.3f})",
        )
    if rho is not None:
        ax.axvline(rho, color="#616161", linestyle=":", label=f"rho = {rho:g}")
    ax.set_yscale("log")
    ax.set_ylim(0.4 * smallest, 1.1)
    ax.set_xlim(left=0.0)
    ax.set_xlabel("terminal risk r (field at the final pose, last slice)", fontsize=9)
    ax.set_ylabel("P(terminal risk > r)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=10)
    return _finish(fig, out, overwrite)


def plot_scene_review(
    field,
    trajectories: Mapping[str, np.ndarray],
    *,
    proposals=None,
    ego_boxes: Mapping[str, np.ndarray] | None = None,
    agents=None,
    agent_valid=None,
    agent_velocities=None,
    non_drivable=None,
    slices: Sequence[int] | None = None,
    view=None,
    title: str | None = None,
    out=None,
    overwrite: bool = False,
):
    """One scene: field slices with the agents, the proposals and labelled trajectories.

    Args:
        field: a batch-of-one field (``GaussianRiskField``) or values ``(T, H, W)`` with a grid.
        trajectories: label -> ``(K, 3)`` (e.g. ``model``, ``model+refine``, ``expert``).
        proposals: optional ``(M, K, 3)`` candidates, drawn thin and grey.
        ego_boxes: optional label -> ``(K, 5)`` ego footprints ``(x, y, heading, length, width)``
            of that trajectory, drawn dashed at each panel's pose (headings matter to the score).
        agents, agent_valid, agent_velocities, non_drivable, view: as for ``plot_field``.
        slices: slices to draw; default four spread over the horizon.
        title: figure title (e.g. the scene token and its scores).
        out: file to write; without it the figure is returned.
        overwrite: replace an existing ``out``.
    """
    num_slices = field.grid.num_slices
    if slices is None:
        slices = sorted({max(0, round(num_slices * f) - 1) for f in (0.25, 0.5, 0.75, 1.0)})
    fig = plot_field(
        field,
        slices=slices,
        trajectories={k: np.asarray(v, dtype=np.float32) for k, v in trajectories.items()},
        agents=agents,
        agent_valid=agent_valid,
        agent_velocities=agent_velocities,
        non_drivable=non_drivable,
        view=view,
        title=title,
    )
    panels = [ax for ax in fig.axes if ax.get_title().startswith("t = ")]
    if ego_boxes:
        colours = {label: colour for label, _, colour, _ in _trajectory_items(trajectories)}
        for ax, k in zip(panels, slices):
            for label, boxes in ego_boxes.items():
                box = np.asarray(boxes, dtype=np.float64)[k]
                ax.add_patch(
                    Polygon(
                        _box_corners(box),
                        closed=True,
                        fill=False,
                        edgecolor=colours.get(label, "white"),
                        linewidth=1.1,
                        linestyle="--",
                        zorder=4,
                    )
                )
    if proposals is not None:
        for ax in panels:
            for m, proposal in enumerate(np.asarray(proposals, dtype=np.float32)):
                ax.plot(
                    np.concatenate([[0.0], proposal[:, 1]]),
                    np.concatenate([[0.0], proposal[:, 0]]),
                    color=PROPOSAL_COLOUR,
                    linewidth=0.8,
                    alpha=0.7,
                    label="proposals" if m == 0 else None,
                    zorder=2,
                )
        if panels:
            handles, _ = panels[0].get_legend_handles_labels()
            if non_drivable is not None:
                handles.append(non_drivable_handle())
            panels[0].legend(handles=handles, loc="upper right", fontsize=6, framealpha=0.6)
    return _finish(fig, out, overwrite)
