import pytest
import torch

from read_vla.field import FieldGrid


def test_default_grid_matches_design():
    grid = FieldGrid()
    assert (grid.height, grid.width, grid.num_slices) == (80, 64, 8)
    centers = grid.cell_centers()
    assert centers.shape == (80, 64, 2)
    assert centers[0, 0].tolist() == [0.5, -31.5]
    assert centers[79, 63].tolist() == [79.5, 31.5]
    assert centers[3, 7].tolist() == [3.5, -24.5]
    assert torch.allclose(grid.slice_times(), 0.5 * (torch.arange(8) + 1.0))


def test_world_cell_round_trip():
    grid = FieldGrid(resolution=0.5, x_max=40.0)
    index = torch.tensor([[0, 0], [79, 127], [10, 64]])
    centers = grid.cell_to_world(index)
    assert torch.equal(grid.world_to_cell(centers), index)
    assert torch.allclose(grid.world_to_continuous(centers), index.float())
    outside = torch.tensor([[-0.1, 0.0], [40.0, 0.0], [1.0, 32.0]])
    assert not grid.contains(outside).any()
    assert grid.world_to_cell(outside)[0, 0].item() == -1


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"resolution": 0.0}, "resolution must be positive"),
        ({"resolution": 0.7}, "not a multiple of resolution"),
        ({"x_max": -1.0}, "x_max > x_min"),
        ({"num_slices": 0}, "num_slices must be a positive integer"),
        ({"slice_dt": float("nan")}, "slice_dt must be a finite number"),
    ],
)
def test_grid_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FieldGrid(**kwargs)


def test_grid_is_frozen():
    grid = FieldGrid()
    with pytest.raises(AttributeError):
        grid.resolution = 2.0
