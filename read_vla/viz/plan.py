"""Pictures of plans: the risk field they were planned on, framed on the plans.

Panels follow ``read_vla.viz.field``: the ego frame as a driver sees it, x forward up the
page and y left to the left of the page. The field is drawn so that it shows what it marks:

* the colour scale runs from 0 to the constraint target ``R0 = 1`` (the risk the
  non-drivable and agent constraints ask for, ``read_vla.field.losses``) and is never
  stretched to the field's own maximum, so a flat, low field looks dark and flat and a
  field that marks road edges and agents shows them bright;
* contours at 0.25, 0.5 and 0.75 of ``R0`` outline what the field marks;
* the large panel is the time-averaged field (what the non-drivable constraint reads), the
  small ones are slices (where agents will be), with pose ``k`` starred on slice ``k``;
* the view is framed on the plans and the field around them; an inset shows the whole
  grid with the framed view outlined (``view="grid"`` draws the whole grid instead).

Several plans (one per command, same image) are drawn over one picture, each in its own
colour, on the field of the first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from read_vla.viz.field import CMAP, X_LABEL, Y_LABEL, save_figure

R0 = 1.0  # target of the non-drivable and agent constraints (read_vla.field.losses)
CONTOUR_LEVELS = (0.25, 0.5, 0.75)  # in units of R0
PROPOSAL_COLOUR = "#b0bec5"
INITIAL_COLOUR = "#00e5ff"
PLAN_COLOURS = ("#76ff03", "#ff4081", "#ffea00", "#40c4ff", "#ff9100")  # one per plan (command)
PLAN_STYLES = ("-", (0, (5, 2)), (0, (1, 1.5)), (0, (6, 2, 1, 2)), (0, (2, 2)))  # one dash pattern per plan
MARGIN_AHEAD = 10.0  # metres of field shown beyond the farthest pose
MARGIN_SIDE = 6.0  # and beside the widest one
MIN_VIEW = (24.0, 20.0)  # smallest framed view: metres along x and along y


def _default_slices(num_slices: int) -> list[int]:
    """Four slices spread over the horizon (1, 2, 3, 4 s for NAVSIM's 8 x 0.5 s)."""
    return sorted({max(0, round(num_slices * f) - 1) for f in (0.25, 0.5, 0.75, 1.0)})


def _path(trajectory) -> tuple[np.ndarray, np.ndarray]:
    """``(ys, xs)`` of a trajectory drawn from the ego origin."""
    traj = np.asarray(trajectory, dtype=np.float32)
    return np.concatenate([[0.0], traj[:, 1]]), np.concatenate([[0.0], traj[:, 0]])


def _plans(plan_or_plans) -> list:
    plans = list(plan_or_plans) if isinstance(plan_or_plans, Sequence) else [plan_or_plans]
    if not plans:
        raise ValueError("plot_plan needs at least one plan")
    return plans


def plan_view(plans, grid, margin_ahead: float = MARGIN_AHEAD, margin_side: float = MARGIN_SIDE):
    """``(x_min, x_max, y_min, y_max)`` framing every pose of ``plans`` and the field around them.

    The box holds the ego origin and every proposal and chosen pose, grows by the margins,
    is at least ``MIN_VIEW`` and stays within the grid (a little behind the ego for its marker)
    unless a pose lies outside it.
    """
    points = [np.zeros((1, 2), dtype=np.float32)]
    for plan in _plans(plans):
        points += [plan.trajectory[:, :2].numpy(), plan.proposals[..., :2].reshape(-1, 2).numpy()]
        if plan.refined:
            points.append(plan.initial_trajectory[:, :2].numpy())
    xy = np.concatenate(points)
    x0, x1 = float(xy[:, 0].min()) - 4.0, float(xy[:, 0].max()) + margin_ahead
    y0, y1 = float(xy[:, 1].min()) - margin_side, float(xy[:, 1].max()) + margin_side
    # The margins stop at the grid's edge; the poses themselves are always in view.
    low_x = min(grid.x_min - 4.0, float(xy[:, 0].min()) - 1.0)
    high_x = max(grid.x_max, float(xy[:, 0].max()) + 1.0)
    low_y = min(grid.y_min, float(xy[:, 1].min()) - 1.0)
    high_y = max(grid.y_max, float(xy[:, 1].max()) + 1.0)

    def widen(lo, hi, size, floor, ceiling):
        if hi - lo < size:
            middle = 0.5 * (lo + hi)
            lo, hi = middle - size / 2, middle + size / 2
        lo, hi = max(lo, floor), min(hi, ceiling)
        if hi - lo < size:  # pushed against the grid's edge: extend the other way
            lo, hi = (
                (floor, min(floor + size, ceiling)) if lo <= floor else (max(ceiling - size, floor), ceiling)
            )
        return lo, hi

    x0, x1 = widen(x0, x1, MIN_VIEW[0], low_x, high_x)
    y0, y1 = widen(y0, y1, MIN_VIEW[1], low_y, high_y)
    return (x0, x1, y0, y1)


def _resolve_view(view, plans, grid):
    if view is None or (isinstance(view, str) and view == "auto"):
        return plan_view(plans, grid), True
    if isinstance(view, str):
        if view != "grid":
            raise ValueError(f"view must be 'auto', 'grid' or (x_min, x_max, y_min, y_max), got {view!r}")
        return (grid.x_min, grid.x_max, grid.y_min, grid.y_max), False
    view = tuple(float(v) for v in view)
    if len(view) != 4 or view[1] <= view[0] or view[3] <= view[2]:
        raise ValueError(f"view must be (x_min, x_max, y_min, y_max) with min < max, got {view}")
    return view, True


def _field_values(plan) -> np.ndarray:
    with torch.no_grad():
        return plan.field.sample_grid()[0].detach().to("cpu", torch.float32).numpy()  # (T, H, W)


def _draw_field(ax, values: np.ndarray, grid, vmax: float, contours: bool = True):
    extent = (grid.y_min, grid.y_max, grid.x_min, grid.x_max)
    image = ax.imshow(
        values, origin="lower", extent=extent, cmap=CMAP, vmin=0.0, vmax=vmax, interpolation="nearest"
    )
    if contours:
        levels = [R0 * level for level in CONTOUR_LEVELS if R0 * level < float(values.max())]
        if levels:
            ys = grid.y_centers().numpy()
            xs = grid.x_centers().numpy()
            lines = ax.contour(
                ys,
                xs,
                values,
                levels=levels,
                colors="#e0f7fa",
                linewidths=0.7,
                linestyles=["dotted", "dashed", "solid"][: len(levels)],
            )
            ax.clabel(lines, fmt=lambda v: f"{v:.2f}", fontsize=6, inline=True)
    return image


def _setup(ax, view, labels: bool = True) -> None:
    ax.set_xlim(view[3], view[2])  # +y (left) on the left of the page
    ax.set_ylim(view[0], view[1])
    ax.set_aspect("equal")
    ax.set_facecolor("#263238")  # outside the grid (behind the ego)
    ax.tick_params(labelsize=7)
    if labels:
        ax.set_xlabel(X_LABEL, fontsize=8)
        ax.set_ylabel(Y_LABEL, fontsize=8)


def _draw_plans(ax, plans, slice_index: int | None, proposals: bool, legend: bool) -> None:
    for index, plan in enumerate(plans):
        colour = PLAN_COLOURS[index % len(PLAN_COLOURS)]
        if proposals:
            scores = plan.scores.numpy()
            top = float(scores.max()) if scores.size else 1.0
            for m, proposal in enumerate(plan.proposals.numpy()):
                ys, xs = _path(proposal)
                alpha = 0.25 + 0.75 * float(scores[m]) / max(top, 1e-12)
                label = "proposals" if m == 0 and legend else None
                ax.plot(ys, xs, color=PROPOSAL_COLOUR, linewidth=0.8, alpha=alpha, label=label)
        if plan.refined:
            ys, xs = _path(plan.initial_trajectory.numpy())
            label = "before refinement" if legend else None
            ax.plot(ys, xs, color=INITIAL_COLOUR, linestyle="--", linewidth=1.3, label=label)
        ys, xs = _path(plan.trajectory.numpy())
        label = (f"{plan.command} (chosen)" if len(plans) > 1 else "chosen") if legend else None
        # Plans of one image for several commands often share their first metres: each its own
        # dash pattern (drawn over the others) and, on the large panel, its command at its end.
        style = PLAN_STYLES[index % len(PLAN_STYLES)] if len(plans) > 1 else "-"
        ax.plot(ys, xs, color=colour, linewidth=2.0, linestyle=style, marker="o", markersize=2.5, label=label)
        if legend and len(plans) > 1:
            ax.annotate(
                plan.command,
                (ys[-1], xs[-1]),
                xytext=(4, 4 + 9 * index),
                textcoords="offset points",
                fontsize=6.5,
                color=colour,
                bbox={"facecolor": "black", "alpha": 0.55, "edgecolor": "none", "pad": 1},
            )
        if slice_index is not None and slice_index < plan.trajectory.shape[0]:
            pose = plan.trajectory[slice_index].numpy()
            ax.plot(pose[1], pose[0], marker="*", markersize=11, color=colour, markeredgecolor="black")
    ax.plot(0.0, 0.0, marker="^", markersize=8, color="white", markeredgecolor="black")


def _summary(values: np.ndarray, grid, view) -> str:
    """What the field marks inside the framed view, in numbers."""
    xs, ys = grid.x_centers().numpy(), grid.y_centers().numpy()
    rows = (xs >= view[0]) & (xs <= view[1])
    cols = (ys >= view[2]) & (ys <= view[3])
    part = values[np.ix_(rows, cols)] if rows.any() and cols.any() else values
    return (
        f"in view: mean {part.mean():.3f}, max {part.max():.3f}\n"
        f"{100.0 * (part >= 0.5 * R0).mean():.1f}% of cells at >= 0.5 R0"
    )


def _draw_inset(main, average, grid, vmax: float, view) -> None:
    """The whole grid's time-averaged field in a corner of ``main``, with the view outlined."""
    box = main.inset_axes([0.02, 0.62, 0.3, 0.36])
    _draw_field(box, average, grid, vmax, contours=False)
    box.add_patch(
        Rectangle(
            (view[2], view[0]),
            view[3] - view[2],
            view[1] - view[0],
            fill=False,
            edgecolor="white",
            linewidth=1.0,
        )
    )
    _setup(box, (grid.x_min, grid.x_max, grid.y_min, grid.y_max), labels=False)
    box.set_xticks([])
    box.set_yticks([])
    for spine in box.spines.values():
        spine.set_edgecolor("white")
    box.set_title("whole grid", fontsize=6, color="white", pad=1)


def _draw_slice_panels(fig, spec, plans, values, slices, grid, vmax: float, view) -> None:
    """One small panel per slice, with its contours, the plans' poses at that slice and axis labels
    on the outer panels."""
    small_cols = spec.ncols - 1
    small_rows = spec.nrows
    times = grid.slice_times().numpy()
    for index, k in enumerate(slices):
        ax = fig.add_subplot(spec[index // small_cols, 1 + index % small_cols])
        _draw_field(ax, values[k], grid, vmax, contours=True)
        _draw_plans(ax, plans, k, proposals=False, legend=False)
        _setup(ax, view, labels=False)
        if index // small_cols == small_rows - 1 or index + small_cols >= len(slices):  # bottom of its column
            ax.set_xlabel(X_LABEL, fontsize=7)
        if index % small_cols == 0:
            ax.set_ylabel(Y_LABEL, fontsize=7)
        ax.set_title(f"t = {times[k]:.1f} s (slice {k})", fontsize=8)


def _default_title(plans) -> str:
    """The commands, the ego speed and each plan's mean risk."""
    first = plans[0]
    commands = ", ".join(p.command for p in plans)
    refined = ", refined" if any(p.refined for p in plans) else ""
    risks = ", ".join(f"{p.mean_risk:.3f}" for p in plans)
    title = f"{commands} at {first.velocity[0]:.1f} m/s: mean risk along the plan {risks}{refined}"
    if len(plans) > 1:
        title += f" (field of {first.command})"
    return title


def plot_plan(
    plan,
    out=None,
    *,
    slices: Sequence[int] | None = None,
    view=None,
    inset: bool = True,
    title: str | None = None,
    overwrite: bool = False,
):
    """Draw one plan, or several plans of one image (one per command), on the risk field.

    Args:
        plan: a ``read_vla.planner.Plan`` or a sequence of them; the field drawn is the first's.
        out: file to write (PNG, PDF or SVG by suffix); without it the figure is returned.
        slices: slice indices of the small panels; default four spread over the horizon.
        view: ``None``/``"auto"`` frames the plans and the field around them (``plan_view``),
            ``"grid"`` shows the whole field grid, or ``(x_min, x_max, y_min, y_max)`` metres.
        inset: with a framed view, draw the whole grid's time-averaged field in a corner with
            the view outlined.
        title: figure title; default the commands, ego speed and mean risk.
        overwrite: replace an existing ``out``.

    Returns:
        The ``Figure``, or the written ``Path`` when ``out`` is given.
    """
    plans = _plans(plan)
    first = plans[0]
    grid = first.field.grid
    values = _field_values(first)  # (T, H, W)
    slices = _default_slices(grid.num_slices) if slices is None else [int(k) for k in slices]
    if not slices or any(k < 0 or k >= grid.num_slices for k in slices):
        raise ValueError(f"slices must be indices in [0, {grid.num_slices}), got {slices}")
    view, framed = _resolve_view(view, plans, grid)
    vmax = max(R0, float(values.max()))  # the scale is never stretched to a weak field
    average = values.mean(axis=0)

    aspect = (view[3] - view[2]) / (view[1] - view[0])
    panel_h = 4.6
    small_cols = min(2, len(slices))
    small_rows = math.ceil(len(slices) / small_cols)
    width = panel_h * aspect * (1 + small_cols / small_rows) + 2.2
    fig = Figure(figsize=(max(width, 7.5), panel_h + 1.0), dpi=110)
    FigureCanvasAgg(fig)
    spec = fig.add_gridspec(small_rows, 1 + small_cols, width_ratios=[small_rows] + [1] * small_cols)
    main = fig.add_subplot(spec[:, 0])
    image = _draw_field(main, average, grid, vmax)
    _draw_plans(main, plans, None, proposals=len(plans) == 1, legend=True)
    _setup(main, view)
    main.set_title("time-averaged field", fontsize=9)
    main.text(
        0.02,
        0.02,
        _summary(average, grid, view),
        transform=main.transAxes,
        fontsize=6.5,
        color="white",
        bbox={"facecolor": "black", "alpha": 0.5, "edgecolor": "none", "pad": 2},
    )
    main.legend(loc="upper right", fontsize=6.5, framealpha=0.6)
    _draw_slice_panels(fig, spec, plans, values, slices, grid, vmax, view)
    if inset and framed:
        _draw_inset(main, average, grid, vmax, view)
    fig.colorbar(
        image,
        ax=fig.axes,
        shrink=0.85,
        label=f"risk R(x, y, t)  (R0 = {R0:g}: the constraints' target)",
    )
    if title is None:
        title = _default_title(plans)
    fig.suptitle(title, fontsize=10)
    return fig if out is None else save_figure(fig, out, overwrite)
