"""Picture of a ``Plan``: risk-field slices with every proposal and the chosen trajectory.

Panels follow ``read_vla.viz.field``: the ego frame as a driver sees it, x forward up the
page and y left to the left of the page. Proposals are drawn thin, more opaque the higher
their score; the chosen trajectory is drawn bold with pose ``k`` starred on the panel of
slice ``k``; a refined plan also shows the trajectory before refinement, dashed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from read_vla.viz.field import plot_field, save_figure

PROPOSAL_COLOUR = "#b0bec5"
CHOSEN_COLOUR = "#76ff03"
INITIAL_COLOUR = "#00e5ff"


def _default_slices(num_slices: int) -> list[int]:
    """Four slices spread over the horizon (1, 2, 3, 4 s for NAVSIM's 8 x 0.5 s)."""
    return sorted({max(0, round(num_slices * f) - 1) for f in (0.25, 0.5, 0.75, 1.0)})


def _path(trajectory) -> tuple[np.ndarray, np.ndarray]:
    """``(ys, xs)`` of a trajectory drawn from the ego origin."""
    traj = np.asarray(trajectory, dtype=np.float32)
    return np.concatenate([[0.0], traj[:, 1]]), np.concatenate([[0.0], traj[:, 0]])


def plot_plan(
    plan,
    out=None,
    *,
    slices: Sequence[int] | None = None,
    view=None,
    title: str | None = None,
    overwrite: bool = False,
):
    """Draw a plan's field slices with its proposals and chosen trajectory.

    Args:
        plan: a ``read_vla.planner.Plan``.
        out: file to write (PNG, PDF or SVG by suffix); without it the figure is returned.
        slices: slice indices to draw; default four spread over the horizon.
        view: ``(x_min, x_max, y_min, y_max)`` in metres, default the whole field grid.
        title: figure title; default the command, ego speed and mean risk.
        overwrite: replace an existing ``out``.

    Returns:
        The ``Figure``, or the written ``Path`` when ``out`` is given.
    """
    grid = plan.field.grid
    slices = _default_slices(grid.num_slices) if slices is None else list(slices)
    if title is None:
        refined = ", refined" if plan.refined else ""
        title = f"{plan.command}, {plan.velocity[0]:.1f} m/s: mean risk {plan.mean_risk:.3f}{refined}"
    fig = plot_field(plan.field, slices=slices, view=view, title=title)
    panels = [ax for ax in fig.axes if ax.get_title().startswith("t = ")]
    proposals = plan.proposals.numpy()
    scores = plan.scores.numpy()
    top = float(scores.max()) if scores.size else 1.0
    for panel, (ax, k) in enumerate(zip(panels, slices)):
        for m, proposal in enumerate(proposals):
            ys, xs = _path(proposal)
            label = "proposals" if m == 0 else None
            alpha = 0.25 + 0.75 * float(scores[m]) / max(top, 1e-12)
            ax.plot(ys, xs, color=PROPOSAL_COLOUR, linewidth=0.9, alpha=alpha, label=label)
        if plan.refined:
            ys, xs = _path(plan.initial_trajectory.numpy())
            ax.plot(ys, xs, color=INITIAL_COLOUR, linestyle="--", linewidth=1.4, label="before refinement")
        ys, xs = _path(plan.trajectory.numpy())
        ax.plot(ys, xs, color=CHOSEN_COLOUR, linewidth=2.0, marker="o", markersize=2.5, label="chosen")
        pose = plan.trajectory[k].numpy()
        ax.plot(pose[1], pose[0], marker="*", markersize=11, color=CHOSEN_COLOUR, markeredgecolor="black")
        if panel == 0:
            ax.legend(loc="upper right", fontsize=7, framealpha=0.6)
    return fig if out is None else save_figure(fig, out, overwrite)
