"""Contact sheets of scene rows: the front image beside a BEV plot of the same scene.

The BEV panel (x forward up the page, y left to the left) shows the drivable area, the
non-drivable raster, lanes (on-route lanes highlighted), intersections and red-light stop
zones, the agents' boxes at t = 0 with their future centres, the route, the expert's
trajectory and the ego's box, so a person can check that picture and geometry agree. A
legend under the sheet names every mark.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon

from read_vla.conventions import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH
from read_vla.data.schema import decode_row, red_lights_at
from read_vla.field.grid import FieldGrid
from read_vla.viz.field import save_figure

TYPE_COLOURS = {
    "vehicle": "#1e88e5",
    "pedestrian": "#e53935",
    "bicycle": "#8e24aa",
}
STATIC_COLOUR = "#fb8c00"
DRIVABLE_COLOUR = "#eeeeee"
OUTSIDE_COLOUR = "#d7ccc8"
NON_DRIVABLE_OVERLAY = (0.35, 0.2, 0.1, 0.28)  # translucent brown over the map, one value per cell
X_RANGE = (-20.0, 85.0)  # metres shown along x (forward)
Y_RANGE = (-40.0, 40.0)  # and along y (left)


def _corners(box: np.ndarray) -> np.ndarray:
    """``(4, 2)`` corners of one ``(x, y, heading, length, width)`` box."""
    x, y, heading, length, width = box
    c, s = np.cos(heading), np.sin(heading)
    along = np.array([0.5, -0.5, -0.5, 0.5]) * length
    across = np.array([0.5, 0.5, -0.5, -0.5]) * width
    return np.stack([x + along * c - across * s, y + along * s + across * c], axis=1)


def _bev(points: np.ndarray) -> np.ndarray:
    """Ego-frame ``(N, 2)`` points as page coordinates: (-y, x), so left is left and forward is up."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.stack([-points[:, 1], points[:, 0]], axis=1)


def _direction_marks(centerline: np.ndarray, spacing: float = 25.0, size: float = 3.0) -> np.ndarray:
    """``(M, 4)`` arrows ``(x, y, dx, dy)`` every ``spacing`` metres along a lane, inside the view."""
    if len(centerline) < 2:
        return np.zeros((0, 4))
    steps = np.linalg.norm(np.diff(centerline, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    at = np.arange(spacing / 2, s[-1], spacing)
    x, y = np.interp(at, s, centerline[:, 0]), np.interp(at, s, centerline[:, 1])
    ahead = np.minimum(at + 1.0, s[-1])
    dx, dy = np.interp(ahead, s, centerline[:, 0]) - x, np.interp(ahead, s, centerline[:, 1]) - y
    norm = np.maximum(np.hypot(dx, dy), 1e-9)
    inside = (x > X_RANGE[0]) & (x < X_RANGE[1]) & (y > Y_RANGE[0]) & (y < Y_RANGE[1])
    return np.stack([x, y, size * dx / norm, size * dy / norm], axis=1)[inside]


def over(rgba, background) -> tuple[float, float, float]:
    """The opaque colour of ``rgba`` drawn over ``background`` (alpha compositing)."""
    *colour, alpha = to_rgba(rgba)
    return tuple(alpha * c + (1.0 - alpha) * b for c, b in zip(colour, to_rgb(background)))


def _draw_lanes(ax, lanes) -> None:
    """Lane centrelines (the route's in green) with small arrows along their direction of travel."""
    arrows = []
    for lane in lanes:
        centerline = np.asarray(lane["centerline"], dtype=np.float64)
        line = _bev(centerline)
        if lane["on_route"]:
            ax.plot(line[:, 0], line[:, 1], color="#43a047", lw=0.9, alpha=0.8, zorder=2)
        else:
            ax.plot(line[:, 0], line[:, 1], color="#9e9e9e", lw=0.5, ls="--", zorder=2)
        arrows.append(_direction_marks(centerline))
    if arrows:
        # Small arrows along every lane show its direction of travel.
        marks = np.concatenate(arrows)
        if len(marks):
            start, step = _bev(marks[:, :2]), _bev(marks[:, 2:])
            ax.quiver(
                start[:, 0],
                start[:, 1],
                step[:, 0],
                step[:, 1],
                color="#616161",
                angles="xy",
                scale_units="xy",
                scale=1.0,
                width=0.004,
                headwidth=4,
                zorder=2,
            )


def _draw_agents(ax, agents) -> None:
    """Each agent's box at t = 0, its future path and its last box, coloured by kind."""
    for boxes, valid, kind in zip(agents["boxes"], agents["valid"], agents["type"]):
        colour = TYPE_COLOURS.get(kind, STATIC_COLOUR)
        if valid[0]:
            ax.add_patch(
                Polygon(_bev(_corners(boxes[0])), closed=True, facecolor=colour, alpha=0.85, zorder=4)
            )
        future = _bev(boxes[1:, :2][valid[1:]])
        if len(future) and np.ptp(future, axis=0).max() > 0.3:
            ax.plot(future[:, 0], future[:, 1], color=colour, lw=0.8, marker=".", ms=2.5, zorder=4)
            ax.add_patch(
                Polygon(
                    _bev(_corners(boxes[-1])),
                    closed=True,
                    facecolor="none",
                    edgecolor=colour,
                    lw=0.6,
                    ls="--",
                    zorder=4,
                )
            )


def _draw_bev(ax, row: Mapping, grid: FieldGrid) -> None:
    ax.set_facecolor(OUTSIDE_COLOUR)
    for polygon in row["drivable_area"]:
        ax.add_patch(
            Polygon(_bev(polygon), closed=True, facecolor=DRIVABLE_COLOUR, edgecolor="#9e9e9e", lw=0.6)
        )
    for polygon in row["intersections"]:
        ax.add_patch(
            Polygon(_bev(polygon), closed=True, facecolor="none", edgecolor="#616161", lw=0.8, ls="--")
        )
    # The raster, drawn over the polygons: hatched cells are the non-drivable targets.
    non_drivable = np.asarray(row["non_drivable"], dtype=bool)
    overlay = np.zeros(non_drivable.shape + (4,))
    overlay[non_drivable] = NON_DRIVABLE_OVERLAY
    extent = (-grid.y_max, -grid.y_min, grid.x_min, grid.x_max)
    # Rows run along +x (up the page), columns along +y (to the left): flip both for imshow.
    ax.imshow(overlay[::-1, ::-1], extent=extent, origin="upper", interpolation="nearest", zorder=1)
    ax.add_patch(
        Polygon(
            _bev(
                _corners(
                    np.array(
                        [
                            (grid.x_min + grid.x_max) / 2,
                            (grid.y_min + grid.y_max) / 2,
                            0.0,
                            grid.x_max - grid.x_min,
                            grid.y_max - grid.y_min,
                        ]
                    )
                )
            ),
            closed=True,
            facecolor="none",
            edgecolor="#795548",
            lw=0.6,
            ls=":",
            zorder=1,
        )
    )
    _draw_lanes(ax, row["lanes"])
    for polygon in red_lights_at(row, 0):
        ax.add_patch(Polygon(_bev(polygon), closed=True, facecolor="#e53935", alpha=0.6, zorder=3))
    route = _bev(row["route"])
    if len(route):
        ax.plot(route[:, 0], route[:, 1], color="#1565c0", lw=1.2, alpha=0.6, zorder=3, label="route")
    _draw_agents(ax, row["agents"])
    ego = np.array([EGO_REAR_TO_CENTER, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH])
    ax.add_patch(Polygon(_bev(_corners(ego)), closed=True, facecolor="#212121", zorder=5))
    trajectory = np.asarray(row["trajectory"])
    path = _bev(np.concatenate([np.zeros((1, 2)), trajectory[:, :2]]))
    ax.plot(path[:, 0], path[:, 1], color="#d81b60", lw=1.4, marker="o", ms=2.8, zorder=6, label="expert")
    if row.get("has_history"):
        history = _bev(np.asarray(row["ego_history"])[:, :2])
        ax.plot(history[:, 0], history[:, 1], color="#d81b60", lw=0.8, marker="x", ms=3, alpha=0.6, zorder=6)
    ax.set_xlim(-Y_RANGE[1], -Y_RANGE[0])
    ax.set_ylim(*X_RANGE)
    ax.set_aspect("equal")
    ax.set_xticks(np.arange(-40, 41, 20), [f"{-t:g}" for t in np.arange(-40, 41, 20)])
    ax.tick_params(labelsize=6)
    ax.set_xlabel("y left (m)", fontsize=6)
    ax.set_ylabel("x forward (m)", fontsize=6)


def legend_handles() -> list:
    """One handle per kind of mark the BEV panel draws, in drawing order."""
    return [
        Patch(facecolor=DRIVABLE_COLOUR, edgecolor="#9e9e9e", label="drivable area"),
        Patch(facecolor=OUTSIDE_COLOUR, edgecolor="none", label="outside the drivable area"),
        # The overlay as it looks where it lies (outside the drivable area), not over the legend's white.
        Patch(
            facecolor=over(NON_DRIVABLE_OVERLAY, OUTSIDE_COLOUR),
            edgecolor="none",
            label="non-drivable cells (field target)",
        ),
        Patch(facecolor="none", edgecolor="#795548", linestyle=":", label="field grid (80 x 64 m)"),
        Patch(facecolor="none", edgecolor="#616161", linestyle="--", label="intersection"),
        Line2D([], [], color="#43a047", lw=0.9, label="lane on the route"),
        Line2D([], [], color="#9e9e9e", lw=0.5, ls="--", label="other lane (arrows: direction)"),
        Patch(facecolor="#e53935", alpha=0.6, label="red-light stop zone"),
        Line2D([], [], color="#1565c0", lw=1.2, alpha=0.6, label="route"),
        *(
            Patch(facecolor=colour, alpha=0.85, label=f"{kind} at t = 0")
            for kind, colour in TYPE_COLOURS.items()
        ),
        Patch(facecolor=STATIC_COLOUR, alpha=0.85, label="static object at t = 0"),
        Line2D(
            [],
            [],
            color="#757575",
            lw=0.8,
            marker=".",
            ms=4,
            ls="--",
            label="agent's future path and 4 s box",
        ),
        Patch(facecolor="#212121", label="ego (NAVSIM box)"),
        Line2D([], [], color="#d81b60", lw=1.4, marker="o", ms=3, label="expert trajectory (0.5 .. 4 s)"),
        Line2D([], [], color="#d81b60", lw=0.8, marker="x", ms=3, alpha=0.6, label="ego history"),
    ]


def contact_sheet(rows: Sequence[Mapping], out_path, overwrite: bool = False, grid: FieldGrid | None = None):
    """Draw each row as its front image beside its BEV geometry, one scene per line, into a PNG.

    Args:
        rows: schema rows (as ``make_scene`` returns them or as read back from a dataset).
        out_path: the image file to write (written atomically).
        overwrite: replace ``out_path`` if it exists.
        grid: the grid of the ``non_drivable`` raster; the default ``FieldGrid()``.

    Returns:
        The path written.

    Raises:
        ValueError: when ``rows`` is empty.
        FileExistsError: when ``out_path`` exists and ``overwrite`` is False.
    """
    rows = [decode_row(row) for row in rows]
    if not rows:
        raise ValueError("contact_sheet needs at least one scene row")
    grid = grid or FieldGrid()
    fig = Figure(figsize=(9.0, 3.0 * len(rows) + 1.1), dpi=110)
    FigureCanvasAgg(fig)
    widths = [2.0, 1.0]
    axes = fig.subplots(len(rows), 2, squeeze=False, gridspec_kw={"width_ratios": widths})
    for (image_ax, bev_ax), row in zip(axes, rows):
        image = row["image"]
        image = image if hasattr(image, "size") and not isinstance(image, np.ndarray) else np.asarray(image)
        image_ax.imshow(image, interpolation="bilinear")
        image_ax.set_axis_off()
        speed = float(np.hypot(*row["ego_velocity"]))
        accel = float(row["ego_acceleration"][0])
        image_ax.set_title(
            f"{row['command']}  |  {speed:.1f} m/s, {accel:+.1f} m/s²  |  {row['token']}",
            fontsize=8,
            loc="left",
        )
        _draw_bev(bev_ax, row, grid)
        kinds = ", ".join(
            f"{k}: {row['agents']['type'].count(k)}" for k in sorted(set(row["agents"]["type"]))
        )
        bev_ax.set_title(kinds or "no agents", fontsize=6)
    legend_height = 1.1 / (3.0 * len(rows) + 1.1)  # of the figure: the legend's strip at the bottom
    fig.tight_layout(rect=(0.0, legend_height, 1.0, 1.0))
    fig.legend(
        handles=legend_handles(),
        loc="lower center",
        ncol=4,
        fontsize=6,
        frameon=False,
        title="bird's-eye view (x forward up, y left to the left)",
        title_fontsize=7,
    )
    return save_figure(fig, out_path, overwrite=overwrite)
