"""Field plots: ego-frame orientation, overlays, safe saving, and the field demo."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from matplotlib.patches import Rectangle

from read_vla.cli import main as cli_main
from read_vla.field import FieldGrid, GaussianRiskField
from read_vla.viz.field import plot_field, plot_refinement, plot_risk_distribution, save_figure

GRID = FieldGrid(num_slices=2)


def hot_cell_values(i=60, j=10):
    values = torch.zeros(GRID.num_slices, GRID.height, GRID.width)
    values[:, i - 1 : i + 2, j - 1 : j + 2] = 1.0  # a 3 x 3 m hot spot centred on cell (i, j)
    return values


def brightest_point(fig, ax):
    """Data coordinates ``(y, x)`` of the brightest rendered pixel inside ``ax``."""
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(float)
    height = image.shape[0]
    box = ax.get_window_extent()
    rows = slice(int(height - box.y1) + 2, int(height - box.y0) - 2)
    cols = slice(int(box.x0) + 2, int(box.x1) - 2)
    patch = image[rows, cols].sum(axis=-1)
    row, col = np.unravel_index(np.argmax(patch), patch.shape)
    display = (cols.start + col + 0.5, height - (rows.start + row + 0.5))
    return ax.transData.inverted().transform(display)


def test_field_is_drawn_with_x_up_and_y_to_the_left():
    values = hot_cell_values(i=60, j=10)  # x = 60.5 m ahead, y = -21.5 m (to the right)
    fig = plot_field(values, GRID, slices=[0])
    ax = fig.axes[0]
    assert ax.get_xlim() == (GRID.y_max, GRID.y_min)  # +y on the left of the page
    assert ax.get_ylim() == (GRID.x_min, GRID.x_max)  # +x up the page
    assert "left" in ax.get_xlabel() and "forward" in ax.get_ylabel()
    y, x = brightest_point(fig, ax)
    assert abs(x - 60.5) < 2.0 and abs(y - (-21.5)) < 2.0
    # On the page: to the right of the centre (negative y) and in the upper part (large x).
    display_x, display_y = ax.transData.transform((y, x))
    box = ax.get_window_extent()
    assert display_x > 0.5 * (box.x0 + box.x1) and display_y > 0.5 * (box.y0 + box.y1)


def test_trajectories_agents_and_masks_are_overlaid_in_the_ego_frame():
    traj = torch.tensor([[2.0, 1.0, 0.0], [4.0, 3.0, 0.5]])
    boxes = torch.tensor([[[30.0, 5.0, 0.0, 4.0, 2.0]], [[32.0, 5.0, 0.0, 4.0, 2.0]]])
    mask = torch.zeros(GRID.height, GRID.width, dtype=torch.bool)
    mask[:, :4] = True
    fig = plot_field(hot_cell_values(), GRID, trajectories={"plan": traj}, agents=boxes, non_drivable=mask)
    ax = fig.axes[0]
    plan = next(line for line in ax.lines if line.get_label() == "plan")
    # Lines are drawn as (y, x) from the ego origin.
    assert plan.get_xdata().tolist() == [0.0, 1.0, 3.0]
    assert plan.get_ydata().tolist() == [0.0, 2.0, 4.0]
    corners = ax.patches[0].get_xy()[:4]  # (y, x) corners of the agent box at slice 0
    assert sorted({round(float(v), 3) for v in corners[:, 0]}) == [4.0, 6.0]
    assert sorted({round(float(v), 3) for v in corners[:, 1]}) == [28.0, 32.0]
    assert len(fig.axes) == 3  # two slice panels and the colour bar


def test_field_object_is_sampled_and_refinement_plot_shows_pose_risk(tmp_path):
    grid = FieldGrid(x_max=40.0, y_min=-16.0, y_max=16.0, num_slices=4)
    weight = torch.zeros(1, 4, grid.height, grid.width)
    weight[:, :, 20, 16] = 1.0
    sigma = torch.full_like(weight, 1.5)
    field = GaussianRiskField(grid, weight, sigma, sigma)
    times = grid.slice_times()
    before = torch.stack([8 * times, torch.zeros(4), torch.zeros(4)], -1)
    after = before + torch.tensor([0.0, -2.0, 0.0])
    fig = plot_refinement(field, before, after)
    risk_ax = fig.axes[-1]
    labels = [line.get_label() for line in risk_ax.lines]
    assert labels[:2][0].startswith("before (mean") and labels[1].startswith("after (mean")
    index = torch.arange(4)[None]
    expected = field.query(before[None, :, :2], index)[0]
    np.testing.assert_allclose(risk_ax.lines[0].get_ydata(), expected.detach().numpy(), rtol=1e-6)
    assert f"{float(expected.mean()):.3f}" in labels[0]
    out = plot_refinement(field, before, after, tmp_path / "refine.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_risk_distribution_counts_every_trajectory():
    before = torch.linspace(0.0, 0.6, 50)
    after = before * 0.3
    fig = plot_risk_distribution(before, after, rho=0.1)
    ax = fig.axes[0]
    bars = [patch for patch in ax.patches if isinstance(patch, Rectangle)]  # the "before" bars
    assert len(bars) == 40 and sum(bar.get_height() for bar in bars) == 50
    labels = ax.get_legend_handles_labels()[1]
    assert any("rho = 0.1" in label for label in labels)
    assert any(
        label.startswith("before: n=50")
        and f"{100 * float((before > 0.1).float().mean()):.1f}% > rho" in label
        for label in labels
    )
    with pytest.raises(ValueError, match="risk_after has 3 values but risk_before has 50"):
        plot_risk_distribution(before, torch.zeros(3))


def test_saving_never_overwrites_unless_asked_and_leaves_no_temporary_files(tmp_path):
    fig = plot_field(hot_cell_values(), GRID, slices=[1])
    out = save_figure(fig, tmp_path / "field.png")
    first = out.read_bytes()
    assert first[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(FileExistsError, match="pass overwrite=True"):
        save_figure(fig, out)
    assert out.read_bytes() == first
    save_figure(fig, out, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["field.png"]


def test_bad_plot_inputs_name_the_problem():
    with pytest.raises(ValueError, match="needs grid=FieldGrid"):
        plot_field(hot_cell_values())
    with pytest.raises(ValueError, match=r"field values must have shape \(T, 80, 64\)"):
        plot_field(torch.zeros(2, 64, 80), GRID)
    with pytest.raises(ValueError, match=r"slices must be indices in \[0, 2\)"):
        plot_field(hot_cell_values(), GRID, slices=[2])
    with pytest.raises(ValueError, match=r"view must be \(x_min, x_max, y_min, y_max\)"):
        plot_field(hot_cell_values(), GRID, view=(10.0, 0.0, -5.0, 5.0))


def test_field_demo_through_the_cli(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert cli_main(["field-demo", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli_main(["field-demo", "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err


def test_importing_the_package_does_not_import_matplotlib():
    code = "import sys, read_vla.viz; print('matplotlib' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_non_drivable_mark_looks_the_same_over_any_field_value_and_its_swatch_is_that_mark():
    """A hatch (not a translucent veil, which takes the field's colour) in the swatch's colour."""
    from matplotlib.colors import to_rgba

    from read_vla.viz.field import NON_DRIVABLE_COLOUR, NON_DRIVABLE_HATCH

    grid = FieldGrid(x_max=20.0, y_min=-8.0, y_max=8.0, num_slices=2)
    values = torch.zeros(2, grid.height, grid.width)
    values[:, :, : grid.width // 4] = 1.0  # a hot band and a cold band, both non-drivable
    mask = torch.zeros(grid.height, grid.width, dtype=torch.bool)
    mask[:, : grid.width // 4] = True
    mask[:, -grid.width // 4 :] = True
    trajectory = torch.stack([torch.tensor([5.0, 10.0]), torch.zeros(2), torch.zeros(2)], -1)
    sigma = torch.ones(1, 2, grid.height, grid.width)
    fig = plot_refinement(
        GaussianRiskField(grid, values[None], sigma, sigma), trajectory, trajectory, non_drivable=mask
    )
    panel = fig.axes[0]
    (hatched,) = [c for c in panel.collections if any(getattr(c, "hatches", None) or [])]
    assert hatched.hatches == [NON_DRIVABLE_HATCH]
    np.testing.assert_allclose(hatched.get_edgecolor()[0], to_rgba(NON_DRIVABLE_COLOUR))
    assert not np.asarray(hatched.get_facecolor()).any()  # unfilled: the field shows through
    (swatch,) = [
        h for h in fig.axes[-1].get_legend().legend_handles if h.get_label().startswith("non-drivable")
    ]
    assert swatch.get_hatch() == NON_DRIVABLE_HATCH
    np.testing.assert_allclose(swatch.get_edgecolor(), to_rgba(NON_DRIVABLE_COLOUR))
