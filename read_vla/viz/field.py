"""Plots of risk fields, refined trajectories and risk distributions.

BEV panels are drawn in the ego frame as a driver sees it: x forward runs up the page and
y left runs to the left of the page (so the horizontal axis decreases to the right). Figures
are built on matplotlib's Agg canvas directly, without pyplot, so nothing here touches a
display or global plotting state. A figure is written to a temporary file beside ``out`` and
renamed into place, and an existing ``out`` is only replaced when ``overwrite=True``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon

from read_vla.field.grid import FieldGrid
from read_vla.files import atomic_file

X_LABEL = "y left (m)"  # the axis runs right to left: +y is to the left of the page
Y_LABEL = "x forward (m)"
CMAP = "magma"
# Line styles for trajectories drawn without an explicit style: (colour, line style).
_STYLES = [("#4dd0e1", "--"), ("#76ff03", "-"), ("#ffeb3b", "-."), ("#ff4081", ":")]


# ---------------------------------------------------------------------------- saving
def save_figure(fig: Figure, out, overwrite: bool = False) -> Path:
    """Write ``fig`` to ``out`` (format from the suffix) through a temporary file, atomically.

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is False.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    fmt = out.suffix.lstrip(".").lower() or "png"
    with atomic_file(out) as tmp:  # savefig creates it: the umask sets its mode
        fig.savefig(tmp, format=fmt, dpi=fig.dpi, bbox_inches="tight")
    return out


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _finish(fig: Figure, out, overwrite: bool):
    return fig if out is None else save_figure(fig, out, overwrite)


# ---------------------------------------------------------------------------- inputs
def _numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().to("cpu", torch.float32).numpy()
    return np.asarray(value, dtype=np.float32)


def _field_values(field, grid: FieldGrid | None, sample: int) -> tuple[np.ndarray, FieldGrid]:
    """``(T, H, W)`` values and the grid from a field object or an array."""
    if hasattr(field, "sample_grid"):
        grid = grid or field.grid
        with torch.no_grad():
            values = _numpy(field.sample_grid()[sample])
    else:
        values = _numpy(field)
        if values.ndim == 4:
            values = values[sample]
        if values.ndim == 2:
            values = values[None]
    if grid is None:
        raise ValueError("plotting an array of field values needs grid=FieldGrid(...)")
    if values.ndim != 3 or values.shape[1:] != (grid.height, grid.width):
        raise ValueError(
            f"field values must have shape (T, {grid.height}, {grid.width}) for this grid, got {values.shape}"
        )
    return values, grid


def _trajectory_items(trajectories) -> list[tuple[str, np.ndarray, str, str]]:
    """Normalise trajectories to ``[(label, (K, 3) array, colour, line style)]``."""
    if trajectories is None:
        return []
    if isinstance(trajectories, Mapping):
        named = list(trajectories.items())
    else:
        array = _numpy(trajectories)
        if array.ndim == 2:
            array = array[None]
        named = [(f"trajectory {m}", array[m]) for m in range(array.shape[0])]
    items = []
    for index, (label, traj) in enumerate(named):
        traj = _numpy(traj)
        if traj.ndim != 2 or traj.shape[-1] < 2:
            raise ValueError(f"trajectory {label!r} must have shape (K, 3), got {traj.shape}")
        colour, style = _STYLES[index % len(_STYLES)]
        items.append((str(label), traj, colour, style))
    return items


# ---------------------------------------------------------------------------- drawing
def _view(grid: FieldGrid, view) -> tuple[float, float, float, float]:
    """``(x_min, x_max, y_min, y_max)`` shown, default the whole grid."""
    if view is None:
        return (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    view = tuple(float(v) for v in view)
    if len(view) != 4 or view[1] <= view[0] or view[3] <= view[2]:
        raise ValueError(f"view must be (x_min, x_max, y_min, y_max) with min < max, got {view}")
    return view


def _panel_size(view) -> tuple[float, float]:
    height = 3.6
    return height, height * (view[3] - view[2]) / (view[1] - view[0]) + 0.7


def _setup_axes(ax, view) -> None:
    ax.set_xlim(view[3], view[2])  # y left points to the left of the page
    ax.set_ylim(view[0], view[1])
    ax.set_aspect("equal")
    ax.set_xlabel(X_LABEL, fontsize=8)
    ax.set_ylabel(Y_LABEL, fontsize=8)
    ax.tick_params(labelsize=7)


def _draw_values(ax, values: np.ndarray, grid: FieldGrid, vmax: float):
    # Rows run along x (origin at the bottom), columns along y; the x-limits set in
    # _setup_axes flip the horizontal axis so +y is on the left.
    return ax.imshow(
        values,
        origin="lower",
        extent=(grid.y_min, grid.y_max, grid.x_min, grid.x_max),
        cmap=CMAP,
        vmin=0.0,
        vmax=vmax,
        interpolation="nearest",
    )


# Non-drivable cells are hatched and outlined in one colour: the field stays visible
# underneath, and the mark looks the same over any field value (a translucent veil would
# take the colour of the field below it, so no legend swatch could match it). Blue-grey
# stands out over both ends of the colour map.
NON_DRIVABLE_COLOUR = "#78909c"
NON_DRIVABLE_HATCH = "////"


def _draw_mask(ax, mask: np.ndarray, grid: FieldGrid) -> None:
    # Cell centres plus the grid's own edges (the border cells' values repeated), so the
    # marks reach the grid's border instead of stopping half a cell short.
    ys = np.concatenate([[grid.y_min], _numpy(grid.y_centers()), [grid.y_max]])
    xs = np.concatenate([[grid.x_min], _numpy(grid.x_centers()), [grid.x_max]])
    values = np.pad(mask.astype(np.float32), 1, mode="edge")
    if values.any():
        hatched = ax.contourf(ys, xs, values, levels=[0.5, 1.5], colors="none", hatches=[NON_DRIVABLE_HATCH])
        hatched.set_edgecolor(NON_DRIVABLE_COLOUR)  # the hatch's colour
        hatched.set_linewidth(0.0)
    ax.contour(ys, xs, values, levels=[0.5], colors=NON_DRIVABLE_COLOUR, linewidths=0.8)


def non_drivable_handle(label: str = "non-drivable (hatched)") -> Patch:
    """The legend swatch of ``_draw_mask``'s mark: its hatch and colour over the field's zero colour."""
    return Patch(
        facecolor=matplotlib.colormaps[CMAP](0.0),
        edgecolor=NON_DRIVABLE_COLOUR,
        hatch=NON_DRIVABLE_HATCH,
        label=label,
    )


def _box_corners(box: np.ndarray) -> np.ndarray:
    x, y, heading, length, width = box[:5]
    c, s = math.cos(heading), math.sin(heading)
    local = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]) * [length, width]
    xs = x + local[:, 0] * c - local[:, 1] * s
    ys = y + local[:, 0] * s + local[:, 1] * c
    return np.stack([ys, xs], axis=-1)  # plotted as (y, x)


def _draw_boxes(ax, boxes: np.ndarray, velocities: np.ndarray | None) -> None:
    for n, box in enumerate(boxes):
        ax.add_patch(Polygon(_box_corners(box), closed=True, fill=False, edgecolor="white", linewidth=1.0))
        x, y, heading, length = box[:4]
        nose = (y + 0.5 * length * math.sin(heading), x + 0.5 * length * math.cos(heading))
        ax.plot([y, nose[0]], [x, nose[1]], color="white", linewidth=1.0)
        if velocities is not None and np.linalg.norm(velocities[n]) > 0.1:
            vx, vy = velocities[n]
            ax.annotate(
                "",
                xy=(y + vy, x + vx),
                xytext=(y, x),
                arrowprops={"arrowstyle": "->", "color": "#80deea", "linewidth": 1.0},
            )


def _draw_trajectories(ax, items, slice_index: int | None, legend: bool) -> None:
    for label, traj, colour, style in items:
        ys = np.concatenate([[0.0], traj[:, 1]])
        xs = np.concatenate([[0.0], traj[:, 0]])
        ax.plot(ys, xs, linestyle=style, color=colour, linewidth=1.6, marker="o", markersize=2.5, label=label)
        if slice_index is not None and slice_index < len(traj):
            ax.plot(
                traj[slice_index, 1],
                traj[slice_index, 0],
                marker="*",
                markersize=10,
                color=colour,
                markeredgecolor="black",
                markeredgewidth=0.5,
            )
    ax.plot(0.0, 0.0, marker="^", markersize=8, color="white", markeredgecolor="black")
    if legend and items:
        ax.legend(loc="upper right", fontsize=7, framealpha=0.6)


def _draw_panels(
    fig: Figure,
    axes: Sequence,
    values: np.ndarray,
    grid: FieldGrid,
    slices: Sequence[int],
    vmax: float,
    items,
    agents,
    agent_valid,
    agent_velocities,
    non_drivable,
    view,
    legend: bool,
) -> None:
    image = None
    times = _numpy(grid.slice_times())
    for panel, (ax, k) in enumerate(zip(axes, slices)):
        image = _draw_values(ax, values[k], grid, vmax)
        if non_drivable is not None:
            _draw_mask(ax, non_drivable, grid)
        if agents is not None:
            keep = agent_valid[k] if agent_valid is not None else np.ones(agents.shape[1], dtype=bool)
            velocities = agent_velocities[keep] if agent_velocities is not None else None
            _draw_boxes(ax, agents[k][keep], velocities)
        _draw_trajectories(ax, items, k, legend=legend and panel == 0)
        _setup_axes(ax, view)
        ax.set_title(f"t = {times[k]:.1f} s (slice {k})", fontsize=9)
        if panel > 0:
            ax.set_ylabel("")
    if legend and non_drivable is not None and len(axes):
        handles, _ = axes[0].get_legend_handles_labels()
        axes[0].legend(
            handles=[*handles, non_drivable_handle()], loc="upper right", fontsize=7, framealpha=0.6
        )
    if image is not None:
        fig.colorbar(image, ax=list(axes), shrink=0.8, label="risk R(x, y, t)")


def _check_slices(slices, num_slices: int) -> list[int]:
    slices = list(range(num_slices)) if slices is None else [int(k) for k in slices]
    if not slices or any(k < 0 or k >= num_slices for k in slices):
        raise ValueError(f"slices must be indices in [0, {num_slices}), got {slices}")
    return slices


def _overlays(agents, agent_valid, agent_velocities, non_drivable, grid: FieldGrid, num_slices: int):
    agents = None if agents is None else _numpy(agents)
    if agents is not None and (agents.ndim != 3 or agents.shape[0] != num_slices or agents.shape[-1] != 5):
        raise ValueError(f"agents must have shape (T={num_slices}, N, 5), got {agents.shape}")
    valid = None if agent_valid is None else _numpy(agent_valid).astype(bool)
    velocities = None if agent_velocities is None else _numpy(agent_velocities)
    mask = None if non_drivable is None else _numpy(non_drivable).astype(bool)
    if mask is not None and mask.shape != (grid.height, grid.width):
        raise ValueError(f"non_drivable must have shape ({grid.height}, {grid.width}), got {mask.shape}")
    return agents, valid, velocities, mask


# ---------------------------------------------------------------------------- public plots
def plot_field(
    field,
    grid: FieldGrid | None = None,
    *,
    sample: int = 0,
    slices: Sequence[int] | None = None,
    trajectories=None,
    agents=None,
    agent_valid=None,
    agent_velocities=None,
    non_drivable=None,
    view=None,
    vmax: float | None = None,
    title: str | None = None,
    out=None,
    overwrite: bool = False,
):
    """Draw field slices in the ego frame (x forward up, y left to the left).

    Args:
        field: an object with ``sample_grid()`` and ``grid`` (e.g. ``GaussianRiskField``), or
            values ``(T, H, W)``, ``(H, W)`` or ``(B, T, H, W)`` with ``grid`` given.
        grid: the field grid (taken from ``field.grid`` when omitted).
        sample: batch index to draw.
        slices: slice indices to draw, default all.
        trajectories: ``(K, 3)``, ``(M, K, 3)`` or a mapping label -> ``(K, 3)``; drawn on every
            panel from the ego origin, with pose ``k`` starred on the panel of slice ``k``.
        agents: optional ``(T, N, 5)`` boxes drawn per slice; ``agent_valid (T, N)`` selects them.
        agent_velocities: optional ``(N, 2)`` m/s, drawn as 1 s arrows.
        non_drivable: optional ``(H, W)`` bool, hatched and outlined (named in the legend).
        view: ``(x_min, x_max, y_min, y_max)`` in metres to show, default the whole grid.
        vmax: top of the colour scale, default ``max(1, max value)``.
        title: figure title.
        out: file to write (PNG, PDF or SVG by suffix); without it the figure is returned.
        overwrite: replace an existing ``out``.

    Returns:
        The ``Figure``, or the written ``Path`` when ``out`` is given.
    """
    values, grid = _field_values(field, grid, sample)
    slices = _check_slices(slices, values.shape[0])
    agents, valid, velocities, mask = _overlays(
        agents, agent_valid, agent_velocities, non_drivable, grid, values.shape[0]
    )
    items = _trajectory_items(trajectories)
    view = _view(grid, view)
    ncols = min(4, len(slices))
    nrows = math.ceil(len(slices) / ncols)
    panel_h, panel_w = _panel_size(view)
    fig = _new_figure(panel_w * ncols + 1.0, panel_h * nrows + 0.6)
    axes = fig.subplots(nrows, ncols, squeeze=False).reshape(-1)
    for ax in axes[len(slices) :]:
        ax.set_visible(False)
    vmax = vmax if vmax is not None else max(1.0, float(values.max()))
    _draw_panels(
        fig,
        axes[: len(slices)],
        values,
        grid,
        slices,
        vmax,
        items,
        agents,
        valid,
        velocities,
        mask,
        view,
        True,
    )
    if title:
        fig.suptitle(title, fontsize=11)
    return _finish(fig, out, overwrite)


def _pose_risk(field, trajectory: np.ndarray, sample: int) -> np.ndarray:
    """``(K,)`` risk of pose ``k`` at slice ``k`` for one sample, through ``field.query``."""
    B = int(getattr(field, "batch_size", sample + 1))
    K = trajectory.shape[0]
    points = torch.as_tensor(trajectory[:, :2], dtype=torch.float32).expand(B, K, 2).contiguous()
    index = torch.arange(K).expand(B, K)
    with torch.no_grad():
        return _numpy(field.query(points, index)[sample])


def _draw_pose_risk(
    ax, field, grid, sample, before, after, before_style, after_style, with_agents, with_mask
):
    """The risk at every pose before and after refinement, and the legend of every mark drawn above."""
    risk_before = _pose_risk(field, before, sample)
    risk_after = _pose_risk(field, after, sample)
    times = _numpy(grid.slice_times())[: len(risk_before)]
    for label, risk, (colour, style) in (
        ("before", risk_before, before_style),
        ("after", risk_after, after_style),
    ):
        ax.plot(
            times, risk, marker="o", linestyle=style, color=colour, label=f"{label} (mean {risk.mean():.3f})"
        )
    ax.set_xlabel("pose time t_k (s)", fontsize=8)
    ax.set_ylabel("risk at pose k, slice k", fontsize=8)
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    handles, _ = ax.get_legend_handles_labels()
    handles.append(
        Line2D(
            [], [], marker="*", linestyle="none", color="grey", markersize=9, label="pose at the slice drawn"
        )
    )
    if with_agents:
        handles.append(Patch(facecolor="none", edgecolor="black", label="agent box (arrow: 1 s of motion)"))
    if with_mask:
        handles.append(non_drivable_handle())
    ax.legend(handles=handles, fontsize=8, loc="upper left")


def plot_refinement(
    field,
    before,
    after,
    out=None,
    *,
    sample: int = 0,
    slices: Sequence[int] | None = None,
    agents=None,
    agent_valid=None,
    agent_velocities=None,
    non_drivable=None,
    view=None,
    title: str | None = None,
    overwrite: bool = False,
):
    """Field slices with a trajectory before and after refinement, and the risk at every pose.

    Args:
        field: a field with ``sample_grid()``, ``grid`` and ``query`` (e.g. ``GaussianRiskField``).
        before, after: ``(K, 3)`` trajectories of sample ``sample`` (or ``(B, K, 3)``).
        out: file to write; without it the figure is returned.
        sample: batch index of the field to draw.
        slices: slices to draw, default four spread over the horizon.
        agents, agent_valid, agent_velocities, non_drivable, view: as for ``plot_field``.
        title: figure title.
        overwrite: replace an existing ``out``.

    Returns:
        The ``Figure``, or the written ``Path`` when ``out`` is given.
    """
    values, grid = _field_values(field, None, sample)
    T = values.shape[0]
    before, after = _numpy(before), _numpy(after)
    if before.ndim == 3:
        before, after = before[sample], after[sample]
    if before.shape != after.shape or before.ndim != 2:
        raise ValueError(
            f"before and after must both have shape (K, 3), got {before.shape} and {after.shape}"
        )
    if slices is None:
        slices = sorted({max(0, math.ceil(T * f) - 1) for f in (0.25, 0.5, 0.75, 1.0)})
    slices = _check_slices(slices, T)
    agents, valid, velocities, mask = _overlays(agents, agent_valid, agent_velocities, non_drivable, grid, T)
    before_style, after_style = ("#00bcd4", "--"), ("#64dd17", "-")
    items = [("before", before, *before_style), ("after", after, *after_style)]

    view = _view(grid, view)
    n = len(slices)
    panel_h, panel_w = _panel_size(view)
    fig = _new_figure(max(panel_w * n + 1.0, 7.0), panel_h + 2.6)
    spec = fig.add_gridspec(2, n, height_ratios=[panel_h, 1.6], hspace=0.35)
    axes = [fig.add_subplot(spec[0, i]) for i in range(n)]
    vmax = max(1.0, float(values.max()))
    _draw_panels(fig, axes, values, grid, slices, vmax, items, agents, valid, velocities, mask, view, False)

    ax = fig.add_subplot(spec[1, :])
    _draw_pose_risk(
        ax,
        field,
        grid,
        sample,
        before,
        after,
        before_style,
        after_style,
        agents is not None,
        mask is not None,
    )
    ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=11)
    return _finish(fig, out, overwrite)


def plot_risk_distribution(
    risk_before,
    risk_after=None,
    *,
    rho: float | None = None,
    bins: int = 40,
    title: str | None = None,
    out=None,
    overwrite: bool = False,
):
    """Histogram of per-trajectory risk, e.g. mean risk before and after refinement.

    Args:
        risk_before: ``(N,)`` (any shape, flattened) risk values.
        risk_after: optional values of the same count, drawn over the first.
        rho: optional refinement threshold, drawn as a vertical line.
        bins: number of histogram bins over the common range.
        title: axes title.
        out: file to write; without it the figure is returned.
        overwrite: replace an existing ``out``.

    Returns:
        The ``Figure``, or the written ``Path`` when ``out`` is given.
    """
    before = _numpy(risk_before).reshape(-1)
    after = None if risk_after is None else _numpy(risk_after).reshape(-1)
    if before.size == 0:
        raise ValueError("risk_before is empty")
    if after is not None and after.size != before.size:
        raise ValueError(f"risk_after has {after.size} values but risk_before has {before.size}")
    if not np.isfinite(before).all() or (after is not None and not np.isfinite(after).all()):
        raise ValueError("risk values contain NaN or Inf")
    high = max(float(before.max()), float(after.max()) if after is not None else 0.0, rho or 0.0)
    edges = np.linspace(0.0, high if high > 0 else 1.0, bins + 1)
    fig = _new_figure(6.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)

    def label(name: str, values: np.ndarray) -> str:
        text = f"{name}: n={values.size}, mean {values.mean():.3f}"
        if rho is not None:
            text += f", {100.0 * (values > rho).mean():.1f}% > rho"
        return text

    ax.hist(before, bins=edges, color="#00838f", alpha=0.55, label=label("before", before))
    if after is not None:
        ax.hist(
            after, bins=edges, histtype="step", color="#33691e", linewidth=1.8, label=label("after", after)
        )
    if rho is not None:
        ax.axvline(rho, color="#c62828", linestyle=":", label=f"rho = {rho:g}")
    ax.set_yscale("log")
    ax.set_xlabel("mean risk along the trajectory", fontsize=9)
    ax.set_ylabel("trajectories", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    return _finish(fig, out, overwrite)


# ---------------------------------------------------------------------------- demo
def demo_scene() -> dict:
    """A hand-made two-lane road: a slower lead car ahead, an oncoming car, road edges.

    Returns:
        A dict with ``grid``, ``boxes (1, T, N, 5)``, ``valid (1, T, N)``,
        ``velocities (1, N, 2)``, ``non_drivable (1, H, W)`` and the ego's straight
        constant-speed plan ``trajectory (1, K, 3)`` at 8 m/s.
    """
    grid = FieldGrid()
    times = grid.slice_times()  # (T,)
    # (x, y, heading, length, width) at t = 0 and (vx, vy): lead car in the ego lane at
    # 5 m/s, oncoming car in the left lane at 10 m/s.
    start = torch.tensor([[14.0, 0.0, 0.0, 4.6, 1.9], [45.0, 3.5, math.pi, 4.8, 2.0]])
    velocities = torch.tensor([[5.0, 0.0], [-10.0, 0.0]])
    boxes = start.expand(grid.num_slices, 2, 5).clone()
    boxes[..., :2] += velocities[None] * times[:, None, None]
    # Drivable: the ego lane y in [-1.75, 1.75], the oncoming lane up to 5.25 m and a 1.75 m
    # shoulder on the right; everything beyond is off-road.
    ys = grid.y_centers()
    off_road = (ys < -3.5) | (ys > 5.25)
    non_drivable = off_road.expand(grid.height, grid.width).clone()
    speed = 8.0
    trajectory = torch.stack([speed * times, torch.zeros_like(times), torch.zeros_like(times)], dim=-1)
    return {
        "grid": grid,
        "boxes": boxes[None],
        "valid": torch.ones(1, grid.num_slices, 2, dtype=torch.bool),
        "velocities": velocities[None],
        "non_drivable": non_drivable[None],
        "trajectory": trajectory[None],
    }


def field_demo(out_path, overwrite: bool = False) -> Path:
    """Rule-based field of ``demo_scene`` with its straight plan refined around the risk.

    Args:
        out_path: PNG file to write.
        overwrite: replace an existing file.

    Returns:
        The written path.
    """
    from read_vla.field.rule_based import rule_based_field
    from read_vla.refine import RefineConfig, refine_trajectories

    scene = demo_scene()
    field = rule_based_field(
        scene["grid"], scene["boxes"], scene["valid"], scene["velocities"], scene["non_drivable"]
    )
    result = refine_trajectories(scene["trajectory"], field, RefineConfig())
    title = (
        "Rule-based risk field: lead car (5 m/s), oncoming car (10 m/s), road edges; "
        f"straight 8 m/s plan refined, mean risk {float(result.risk_before[0]):.3f} -> "
        f"{float(result.risk_after[0]):.3f}"
    )
    return plot_refinement(
        field,
        scene["trajectory"][0],
        result.trajectories[0],
        out_path,
        agents=scene["boxes"][0],
        agent_valid=scene["valid"][0],
        agent_velocities=scene["velocities"][0],
        non_drivable=scene["non_drivable"][0],
        view=(0.0, 48.0, -12.0, 12.0),
        title=title,
        overwrite=overwrite,
    )
