"""Contact sheets of scenes and the ``read-vla visualize-data`` command."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from read_vla.cli import main
from read_vla.data.synthetic import make_scene
from read_vla.viz.data import _bev, _direction_marks, contact_sheet


@pytest.fixture(scope="module")
def rows():
    return [make_scene(seed) for seed in (1, 2)]


def test_contact_sheet_draws_one_line_per_scene(rows, tmp_path):
    one = contact_sheet(rows[:1], tmp_path / "one.png")
    two = contact_sheet(rows, tmp_path / "two.png")
    small, large = Image.open(one), Image.open(two)
    assert large.size[0] == pytest.approx(small.size[0], rel=0.1)
    assert large.size[1] - small.size[1] > 250  # one more 3-inch line of 110 dpi (the legend is shared)
    pixels = np.asarray(large.convert("RGB"))
    assert pixels.std() > 20.0  # images and plots, not a blank page
    assert not list(tmp_path.glob(".*.tmp"))  # written through a temporary file


def test_contact_sheet_refuses_to_overwrite(rows, tmp_path):
    out = tmp_path / "sheet.png"
    out.write_bytes(b"keep")
    with pytest.raises(FileExistsError, match="pass overwrite=True"):
        contact_sheet(rows[:1], out)
    assert out.read_bytes() == b"keep"
    contact_sheet(rows[:1], out, overwrite=True)
    assert Image.open(out).format == "PNG"
    with pytest.raises(ValueError, match="at least one scene row"):
        contact_sheet([], tmp_path / "empty.png")


def test_bev_puts_left_on_the_left_and_forward_up():
    page = _bev(np.array([[10.0, 2.0]]))
    np.testing.assert_allclose(page, [[-2.0, 10.0]])
    marks = _direction_marks(np.array([[0.0, 0.0], [100.0, 0.0]]))
    # Every 25 m from 12.5 m, pointing along +x; the one at 87.5 m is beyond the view.
    np.testing.assert_allclose(marks, [[12.5, 0.0, 3.0, 0.0], [37.5, 0.0, 3.0, 0.0], [62.5, 0.0, 3.0, 0.0]])


def test_cli_draws_synthetic_scenes(tmp_path, capsys):
    out = tmp_path / "sheet.png"
    assert main(["visualize-data", "--out", str(out), "--num", "2", "--seed", "5"]) == 0
    assert out.is_file() and "2 scenes" in capsys.readouterr().out
    assert main(["visualize-data", "--out", str(out), "--num", "1"]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert main(["visualize-data", "--out", str(tmp_path / "x.png"), "--num", "0"]) == 2
    assert "--num must lie in [1, 50], got 0" in capsys.readouterr().err


def test_cli_draws_rows_of_a_built_dataset(tmp_path, capsys):
    from read_vla.data.builders import build_synthetic

    folder = tmp_path / "data"
    build_synthetic(folder, num_scenes=10, seed=3, progress=False)
    out = tmp_path / "sheet.png"
    assert main(["visualize-data", "--out", str(out), "--data", str(folder), "--num", "3"]) == 0
    assert "3 scenes" in capsys.readouterr().out
    args = ["visualize-data", "--out", str(out), "--data", str(folder), "--split", "test", "--overwrite"]
    assert main(args) == 0
    assert "1 scenes" in capsys.readouterr().out
    assert main(args[:-3] + ["--split", "nope", "--overwrite"]) == 2
    assert "has no split 'nope'; it has train, validation, test" in capsys.readouterr().err
    assert (
        main(["visualize-data", "--out", str(out), "--data", str(tmp_path / "missing"), "--overwrite"]) == 2
    )
    assert "does not exist" in capsys.readouterr().err


def test_cli_exports_the_drawn_scenes_front_images_to_try_infer_on(tmp_path, capsys):
    import json

    from read_vla.data.collator import row_inputs

    out, images = tmp_path / "sheet.png", tmp_path / "images"
    args = ["visualize-data", "--out", str(out), "--num", "2", "--seed", "5", "--export-images", str(images)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    scenes = json.loads((images / "scenes.json").read_text())
    assert len(scenes) == 2 and sorted(p.name for p in images.iterdir()) == sorted(
        [s["image"] for s in scenes] + ["scenes.json"]
    )
    first = make_scene(5)
    expected = np.asarray(first["image"].convert("RGB"))
    assert np.array_equal(np.asarray(Image.open(images / scenes[0]["image"])), expected)  # lossless
    inputs = row_inputs(first)
    assert scenes[0]["command"] == inputs.command and scenes[0]["velocity"] == list(inputs.velocity)
    assert f"read-vla infer --model MODEL --image {images / scenes[0]['image']} --command" in printed
    assert main([*args[:-2], "--overwrite", "--export-images", str(images)]) == 0  # replaced whole
    assert main([*args[:2], str(tmp_path / "other.png"), *args[3:]]) == 2
    assert f"--export-images {images} exists; pass --overwrite" in capsys.readouterr().err
    assert not (tmp_path / "other.png").exists()


def test_bev_legend_names_every_mark():
    from read_vla.viz.data import legend_handles

    labels = [handle.get_label() for handle in legend_handles()]
    for mark in (
        "drivable area",
        "non-drivable cells",
        "route",
        "vehicle at t = 0",
        "ego",
        "expert trajectory",
    ):
        assert any(label.startswith(mark) for label in labels), mark


def test_bev_legend_swatches_are_the_colours_drawn(rows):
    """Where non-drivable cells lie outside the drivable area, the page shows the swatch's colour."""
    from matplotlib.colors import to_rgb

    from read_vla.field.grid import FieldGrid
    from read_vla.viz.data import NON_DRIVABLE_OVERLAY, OUTSIDE_COLOUR, _draw_bev, legend_handles
    from read_vla.viz.field import _new_figure

    row = dict(rows[0], lanes=[], route=np.zeros((0, 2)), intersections=[])
    row["agents"] = {"boxes": [], "valid": [], "type": []}
    grid = FieldGrid()
    fig = _new_figure(4.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    _draw_bev(ax, row, grid)
    fig.canvas.draw()
    page = np.asarray(fig.canvas.buffer_rgba())[..., :3] / 255.0
    mask = np.asarray(row["non_drivable"], dtype=bool)
    assert mask.any() and not mask.all()
    # a non-drivable cell inside the grid's border whose neighbours are all non-drivable (no
    # outline nearby), as far to the side of the expert's path as there is one
    inner = mask.copy()
    for di, dj in ((-2, 0), (2, 0), (0, -2), (0, 2)):
        inner &= np.roll(mask, (di, dj), axis=(0, 1))
    inner[:3], inner[-3:], inner[:, :3], inner[:, -3:] = False, False, False, False
    i, j = np.nonzero(inner)
    assert len(i)
    ys = grid.y_centers().numpy()[j]
    k = int(np.argmax(np.abs(ys)))
    x, y = grid.x_centers().numpy()[i[k]], ys[k]
    px, py = ax.transData.transform(_bev(np.array([[x, y]]))[0])
    drawn = page[page.shape[0] - int(round(py)), int(round(px))]
    swatches = {
        handle.get_label(): handle.get_facecolor()[:3]
        for handle in legend_handles()
        if hasattr(handle, "get_facecolor")
    }
    np.testing.assert_allclose(drawn, swatches["non-drivable cells (field target)"], atol=2 / 255)
    assert not np.allclose(drawn, to_rgb(OUTSIDE_COLOUR), atol=10 / 255)  # and it differs from the ground
    assert NON_DRIVABLE_OVERLAY[3] < 1.0  # translucent: the map stays visible under the cells
