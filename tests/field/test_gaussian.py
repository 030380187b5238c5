import math

import pytest
import torch

from read_vla.field import FieldGrid, GaussianRiskField, dense_field, truncation_radius
from read_vla.field.gaussian import truncation_bound

SMALL = FieldGrid(x_max=40.0, y_min=-16.0, y_max=16.0, num_slices=2)


def random_params(grid, batch=2, sigma_min=0.25, sigma_max=3.0, seed=0, dtype=torch.float32):
    gen = torch.Generator().manual_seed(seed)
    shape = (batch, grid.num_slices, grid.height, grid.width)
    weight = torch.rand(shape, generator=gen, dtype=dtype)
    sx = sigma_min + (sigma_max - sigma_min) * torch.rand(shape, generator=gen, dtype=dtype)
    sy = sigma_min + (sigma_max - sigma_min) * torch.rand(shape, generator=gen, dtype=dtype)
    return weight, sx, sy


def test_truncation_radius_is_smallest_meeting_the_bound():
    r = truncation_radius(3.0, 1.0, 5e-5)
    assert r == 13
    assert truncation_bound(r, 3.0, 1.0) <= 5e-5 < truncation_bound(r - 1, 3.0, 1.0)
    q = truncation_radius(3.0, 1.0, 5e-5, window=True)
    assert q == 15
    assert truncation_bound(q, 3.0, 1.0, window=True) <= 5e-5 < truncation_bound(q - 1, 3.0, 1.0, window=True)
    assert truncation_radius(1.0, 1.0, 5e-5) < r
    # Grid sampling cuts off along both axes, each within half the tolerance.
    weight, sx, sy = random_params(FieldGrid(num_slices=1), batch=1)
    field = GaussianRiskField(FieldGrid(num_slices=1), weight, sx * 0 + 3.0, sy * 0 + 3.0)
    assert field.radius_x == field.radius_y == truncation_radius(3.0, 1.0, 2.5e-5) == 14


def test_single_gaussian_matches_closed_form():
    grid = SMALL
    weight = torch.zeros(1, 2, grid.height, grid.width)
    sx = torch.full_like(weight, 1.3)
    sy = torch.full_like(weight, 0.7)
    weight[0, 1, 12, 20] = 0.8  # centre (12.5, 4.5)
    field = GaussianRiskField(grid, weight, sx, sy)
    points = torch.tensor([[[12.5, 4.5], [13.7, 4.1], [10.0, 5.5], [12.5, 9.0]]])
    expected = [
        0.8
        / (2 * math.pi * 1.3 * 0.7)
        * math.exp(-((x - 12.5) ** 2) / (2 * 1.3**2) - (y - 4.5) ** 2 / (2 * 0.7**2))
        for x, y in points[0].tolist()
    ]
    values = field.query(points, torch.ones(1, 4, dtype=torch.long))
    assert torch.allclose(values[0], torch.tensor(expected), rtol=1e-5, atol=1e-9)
    grid_values = field.sample_grid()
    assert torch.allclose(grid_values[0, 1, 12, 20], torch.tensor(expected[0]), rtol=1e-5)
    assert grid_values[0, 0].abs().max() == 0


@pytest.mark.parametrize("sigma_range", [(0.25, 3.0), (0.25, 0.25), (3.0, 3.0), (0.5, 1.5)])
def test_grid_sampling_matches_dense_reference(sigma_range):
    lo, hi = sigma_range
    weight, sx, sy = random_params(SMALL, sigma_min=lo, sigma_max=hi)
    field = GaussianRiskField(SMALL, weight, sx, sy, sigma_min=0.25, sigma_max=3.0)
    fast = field.sample_grid().double()
    exact = dense_field(SMALL, weight, sx, sy)
    assert (fast - exact).abs().max() <= 1e-4 * exact.max()


def test_grid_sampling_on_grids_of_partial_blocks_matches_dense():
    # 13 x 11 cells: neither side is a whole number of the products' source blocks.
    grid = FieldGrid(x_max=13.0, y_min=-5.0, y_max=6.0, num_slices=2)
    weight, sx, sy = random_params(grid, seed=12)
    fast = GaussianRiskField(grid, weight, sx, sy).sample_grid().double()
    exact = dense_field(grid, weight, sx, sy)
    assert (fast - exact).abs().max() <= 1e-4 * exact.max()


def test_grid_sampling_on_default_grid_matches_dense():
    grid = FieldGrid(num_slices=1)
    weight, sx, sy = random_params(grid, batch=1, seed=3)
    fast = GaussianRiskField(grid, weight, sx, sy).sample_grid().double()
    exact = dense_field(grid, weight, sx, sy)
    assert (fast - exact).abs().max() <= 1e-4 * exact.max()


@pytest.mark.parametrize("lines", ["row", "column", "both"])
def test_truncation_error_is_within_tolerance_and_the_radius_is_needed(lines):
    # One line of the widest Gaussians nearly attains its axis's bound: far from the line the
    # field is all tail. The two cut-offs add up within the tolerance; a radius two cells
    # smaller across the line must break it.
    grid = FieldGrid(num_slices=1)
    weight = torch.zeros(1, 1, 80, 64)
    if lines in ("row", "both"):
        weight[0, 0, 40] = 1.0  # cut off along x
    if lines in ("column", "both"):
        weight[0, 0, :, 32] = 1.0  # cut off along y
    sigma = torch.full_like(weight, 3.0)
    exact = dense_field(grid, weight, sigma, sigma)
    field = GaussianRiskField(grid, weight, sigma, sigma)
    assert (field.radius_x, field.radius_y) == (14, 14)

    def relative_error(radius_x, radius_y):
        field.radius_x, field.radius_y = radius_x, radius_y
        return float((field.sample_grid().double() - exact).abs().max() / exact.max())

    assert relative_error(14, 14) <= field.tolerance
    if lines == "row":
        assert relative_error(12, 14) > field.tolerance
    if lines == "column":
        assert relative_error(14, 12) > field.tolerance


@pytest.mark.parametrize("line", ["row", "column"])
def test_query_truncation_error_is_within_its_bound_and_the_radius_is_needed(line):
    # A line of the widest Gaussians just outside the query window: the points sit half a
    # cell (less a hair) inside their nearest cell, towards the line, so the line lies
    # r + 1/2 cells away and is dropped whole. The error stays within E_query; three cells
    # less breaks the tolerance (the bound adds both sides, both neighbours and both axes).
    grid = FieldGrid(num_slices=1)
    weight = torch.zeros(1, 1, 80, 64)
    sigma = torch.full_like(weight, 3.0)
    if line == "row":
        weight[0, 0, 10] = 1.0  # the line x = 10.5 m
    else:
        weight[0, 0, :, 10] = 1.0  # the line y = -21.0 m
    field = GaussianRiskField(grid, weight, sigma, sigma)
    r = field.query_radius
    assert r == truncation_radius(3.0, 1.0, 5e-5, window=True) == 15

    def points(radius):
        # nearest cell radius + 1 cells from the line, the point 0.49 cells towards it
        offset = radius + 1 - 0.49
        along = torch.linspace(5.0, 60.0, 12) if line == "row" else torch.linspace(-25.0, 25.0, 12)
        across = torch.full_like(along, 10.5 + offset if line == "row" else -21.0 + offset)
        pts = torch.stack((across, along) if line == "row" else (along, across), dim=-1)
        return pts[None]

    def relative_error(radius):
        field.query_radius = radius
        pts = points(radius)
        index = torch.zeros(1, pts.shape[1], dtype=torch.long)
        exact = dense_field(grid, weight, sigma, sigma, pts, index)
        return float((field.query(pts, index).double() - exact).abs().max() / field.sample_grid().max())

    assert relative_error(r) <= truncation_bound(r, 3.0, 1.0, window=True) <= field.tolerance
    assert relative_error(r - 3) > field.tolerance


def test_query_matches_dense_inside_border_and_outside():
    weight, sx, sy = random_params(SMALL, seed=1)
    field = GaussianRiskField(SMALL, weight, sx, sy)
    pts = torch.tensor(
        [
            [0.0, 0.0],  # rear border
            [39.999, 15.999],  # front-left corner
            [20.3, -16.0],  # right border
            [-5.0, 3.0],  # behind the grid
            [44.0, -20.0],  # beyond the front-right corner
            [120.0, 0.0],  # far away: zero
            [17.21, 2.63],
            [5.5, -7.5],  # a cell centre
        ]
    )
    points = pts.expand(2, -1, -1).contiguous()
    index = torch.tensor([[0, 1, 0, 1, 0, 1, 1, 0], [1, 0, 1, 0, 1, 0, 0, 1]])
    fast = field.query(points, index).double()
    exact = dense_field(SMALL, weight, sx, sy, points, index)
    assert (fast - exact).abs().max() <= 1e-4 * field.sample_grid().max()
    assert fast[:, 5].abs().max() < 1e-12


def test_query_at_cell_centres_equals_grid_samples():
    weight, sx, sy = random_params(SMALL, batch=1, seed=2)
    field = GaussianRiskField(SMALL, weight, sx, sy)
    centers = SMALL.cell_centers().reshape(1, -1, 2)
    index = torch.ones(1, centers.shape[1], dtype=torch.long)
    assert torch.allclose(field.query(centers, index), field.sample_grid()[:, 1].reshape(1, -1), atol=1e-6)


def test_field_integrates_to_total_weight():
    grid = FieldGrid(x_max=10.0, y_min=-5.0, y_max=5.0, num_slices=1)
    weight, sx, sy = random_params(grid, batch=1, sigma_min=0.5, sigma_max=1.5, seed=4)
    field = GaussianRiskField(grid, weight, sx, sy, sigma_max=1.5)
    h = 0.2
    xs = torch.arange(-9.0, 19.0, h) + h / 2
    ys = torch.arange(-14.0, 14.0, h) + h / 2
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    points = torch.stack([gx, gy], -1).reshape(1, -1, 2)
    values = field.query(points, torch.zeros(1, points.shape[1], dtype=torch.long))
    assert torch.allclose(values.double().sum() * h * h, weight.double().sum(), rtol=1e-4)


def test_query_times_interpolates_between_slices():
    weight, sx, sy = random_params(SMALL, seed=5)
    field = GaussianRiskField(SMALL, weight, sx, sy)
    points = torch.tensor([[[10.2, 1.3], [25.0, -3.3]]]).expand(2, -1, -1)
    v0 = field.query(points, torch.zeros(2, 2, dtype=torch.long))
    v1 = field.query(points, torch.ones(2, 2, dtype=torch.long))
    at = lambda t: field.query_times(points, torch.full((2, 2), t))  # noqa: E731
    assert torch.allclose(at(0.5), v0) and torch.allclose(at(1.0), v1)
    assert torch.allclose(at(0.6), 0.8 * v0 + 0.2 * v1, atol=1e-7)
    assert torch.allclose(at(0.1), v0) and torch.allclose(at(3.0), v1)  # clamped outside the slices


def test_gradients_match_finite_differences():
    grid = FieldGrid(x_max=7.0, y_min=-2.0, y_max=2.0, num_slices=2)
    weight, sx, sy = random_params(grid, batch=1, sigma_min=0.4, sigma_max=1.9, seed=6, dtype=torch.float64)
    weight.requires_grad_()
    sx.requires_grad_()
    sy.requires_grad_()

    def grid_values(w, a, b):
        # Radii (2, 1) below (H - 1, W - 1) = (6, 3): both cut-offs are active, and the 7 x 4
        # grid is part of one source block, so the analytic backward of the fast path is tested.
        field = GaussianRiskField(grid, w, a, b, sigma_max=2.0, tolerance=4.0)
        assert (field.radius_x, field.radius_y) == (2, 1)
        return field.sample_grid(chunk_slices=1)

    assert torch.autograd.gradcheck(grid_values, (weight, sx, sy))
    # Points away from half-cell rows: the row window of the cut-off moves there.
    points = torch.tensor([[[3.3, 1.2], [6.9, -1.8], [8.2, 3.0], [-1.1, 0.3]]], dtype=torch.float64)
    points.requires_grad_()
    index = torch.tensor([[0, 1, 1, 0]])

    def queried(p, w, a, b):
        return GaussianRiskField(grid, w, a, b, sigma_max=2.0).query(p, index)

    assert torch.autograd.gradcheck(queried, (points, weight, sx, sy))

    # A window smaller than the grid, so the cut-off path of the query backward is checked.
    wide = FieldGrid(x_max=9.0, y_min=-4.0, y_max=4.0, num_slices=1)
    w2, sx2, sy2 = random_params(wide, batch=1, sigma_min=0.4, sigma_max=1.0, seed=10, dtype=torch.float64)
    inputs = [t.requires_grad_() for t in (w2, sx2, sy2)]
    pts = torch.tensor([[[2.2, 1.3], [7.9, -3.6], [4.6, 0.2]]], dtype=torch.float64, requires_grad=True)

    def windowed(p, w, a, b):
        field = GaussianRiskField(wide, w, a, b, sigma_max=1.0, tolerance=1.0)
        assert 2 * field.query_radius + 1 < wide.width
        return field.query(p, torch.zeros(1, 3, dtype=torch.long))

    assert torch.autograd.gradcheck(windowed, (pts, *inputs))


def test_chunks_of_slices_give_identical_values_and_gradients():
    # The backward pass recomputes each chunk's profiles: any chunking gives the same bits.
    weight, sx, sy = random_params(SMALL, batch=2, seed=13)
    probe = torch.randn(2, 2, SMALL.height, SMALL.width, generator=torch.Generator().manual_seed(14))

    def run(chunk):
        params = [t.clone().requires_grad_() for t in (weight, sx, sy)]
        values = GaussianRiskField(SMALL, *params).sample_grid(chunk_slices=chunk)
        (values * probe).sum().backward()
        return [values.detach()] + [p.grad for p in params]

    for one, many in zip(run(1), run(4)):
        assert torch.equal(one, many)


def assert_weight_gradient_at_zero_weight_is_the_gaussian(sample) -> None:
    """``sample(field) -> (B, T, H, W)``: its weight gradient where ``w = 0`` is ``dense_field``'s."""
    # Eq. (2) is linear in w, so d R / d w = G even where w = 0.
    grid = FieldGrid(x_max=10.0, y_min=-4.0, y_max=4.0, num_slices=1)
    shape = (1, 1, grid.height, grid.width)
    sigma = torch.full(shape, 1.2)
    probe = torch.rand(shape, generator=torch.Generator().manual_seed(11))
    weight = torch.zeros(shape, requires_grad=True)
    (sample(GaussianRiskField(grid, weight, sigma, sigma)) * probe).sum().backward()
    exact = torch.zeros(shape, dtype=torch.float64, requires_grad=True)
    (dense_field(grid, exact, sigma, sigma) * probe).sum().backward()
    assert exact.grad.abs().min() > 0
    assert torch.allclose(weight.grad.double(), exact.grad, rtol=1e-4)


def test_weight_gradient_at_zero_weight_is_the_gaussian():
    assert_weight_gradient_at_zero_weight_is_the_gaussian(lambda field: field.sample_grid())
    grid = FieldGrid(x_max=10.0, y_min=-4.0, y_max=4.0, num_slices=1)
    shape = (1, 1, grid.height, grid.width)
    sigma = torch.full(shape, 1.2)
    point = torch.tensor([[[4.3, 0.7]]])
    weight_q = torch.zeros(shape, requires_grad=True)
    GaussianRiskField(grid, weight_q, sigma, sigma).query(
        point, torch.zeros(1, 1, dtype=torch.long)
    ).sum().backward()
    exact_q = torch.zeros(shape, dtype=torch.float64, requires_grad=True)
    dense_field(grid, exact_q, sigma, sigma, point, torch.zeros(1, 1, dtype=torch.long)).sum().backward()
    assert torch.allclose(weight_q.grad.double(), exact_q.grad, atol=1e-7)


def test_float32_grid_gradients_agree_with_float64_autograd_on_dense():
    weight, sx, sy = random_params(SMALL, batch=1, seed=7, dtype=torch.float64)
    params = [t.clone().requires_grad_() for t in (weight, sx, sy)]
    probe = torch.randn(1, 2, SMALL.height, SMALL.width, dtype=torch.float64)
    (dense_field(SMALL, *params) * probe).sum().backward()
    fast = [t.float().requires_grad_() for t in (weight, sx, sy)]
    (GaussianRiskField(SMALL, *fast).sample_grid() * probe.float()).sum().backward()
    for exact, approx in zip(params, fast):
        assert (approx.grad.double() - exact.grad).abs().max() <= 1e-3 * exact.grad.abs().max()


def _lattice_sum(sigma: float, offset: float = 0.0) -> float:
    """Sum over a 1 m lattice of the unit 2-D Gaussian, seen from ``offset`` (both axes) off a node."""
    axis = sum(math.exp(-((n + offset) ** 2) / (2 * sigma**2)) for n in range(-60, 61))
    return axis**2 / (2 * math.pi * sigma**2)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_extreme_parameters_give_the_lattice_sum_in_value_and_gradient(dtype):
    # A uniform field (every cell weight w, scale s) sums, away from the edges, to w times the
    # lattice sum of one Gaussian; the gradient of the grid's total by a cell's weight is that
    # cell's Gaussian summed over the grid, the same lattice sum (also at w = 0), and by its
    # scale the lattice sum's derivative. 1, 0.25 and 3 are exact in bf16.
    shape = (1, 2, SMALL.height, SMALL.width)
    for w in (0.0, 1.0):
        for sigma in (0.25, 3.0):
            weight = torch.full(shape, w, dtype=dtype, requires_grad=True)
            s = torch.full(shape, sigma, dtype=dtype, requires_grad=True)
            field = GaussianRiskField(SMALL, weight, s, s)
            values = field.sample_grid()
            assert values.dtype == torch.float32
            r = truncation_radius(sigma, 1.0, 2.5e-5)
            inside = (slice(None), slice(None), slice(r, SMALL.height - r), slice(r, SMALL.width - r))
            lattice = _lattice_sum(sigma)
            torch.testing.assert_close(
                values[inside], torch.full_like(values[inside], w * lattice), rtol=1e-4, atol=1e-6
            )
            # A cell corner deep inside, and a point far outside the grid (nothing there).
            q = field.query(torch.tensor([[[20.0, 0.0], [300.0, 0.0]]]), torch.zeros(1, 2, dtype=torch.long))
            torch.testing.assert_close(
                q[0], torch.tensor([w * _lattice_sum(sigma, 0.5), 0.0]), rtol=1e-4, atol=1e-6
            )
            values.sum().backward()
            grad_tol = dict(rtol=1e-2, atol=1e-3) if dtype == torch.bfloat16 else dict(rtol=1e-4, atol=1e-5)
            g_w = weight.grad[inside].float()
            torch.testing.assert_close(g_w, torch.full_like(g_w, lattice), **grad_tol)
            h = 1e-4
            d_lattice = (_lattice_sum(sigma + h) - _lattice_sum(sigma - h)) / (2 * h)
            g_s = s.grad[inside].float()  # the cut-off tails move the wide scale's 0 by < 1e-4
            torch.testing.assert_close(g_s, torch.full_like(g_s, w * d_lattice), **{**grad_tol, "atol": 2e-4})


def test_bad_inputs_raise_clear_errors():
    weight, sx, sy = random_params(SMALL)
    with pytest.raises(ValueError, match=r"sigma_x must have shape \(B, 2, 40, 32\)"):
        GaussianRiskField(SMALL, weight, sx[:, :, :10], sy)
    with pytest.raises(ValueError, match=r"sigma_y must lie in \[0.25, 3.0\]"):
        GaussianRiskField(SMALL, weight, sx, sy * 0.01)
    with pytest.raises(ValueError, match=r"weight must lie in \[0.0, 1.0\]"):
        GaussianRiskField(SMALL, weight + 1.5, sx, sy)
    with pytest.raises(ValueError, match=r"for this grid"):
        GaussianRiskField(FieldGrid(), weight, sx, sy)
    field = GaussianRiskField(SMALL, weight, sx, sy)
    with pytest.raises(ValueError, match=r"points must have shape \(B=2, N, 2\)"):
        field.query(torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"slice_index must lie in \[0, 2\)"):
        field.query(torch.zeros(2, 3, 2), torch.full((2, 3), 2))
    with pytest.raises(TypeError, match="integer tensor"):
        field.query(torch.zeros(2, 3, 2), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="points contain NaN or Inf"):
        field.query(torch.full((2, 3, 2), float("inf")), torch.zeros(2, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="chunk_slices must be a positive integer"):
        field.sample_grid(chunk_slices=0)


def test_chunked_queries_match_dense_values_and_point_gradients():
    # More points than one chunk holds, so chunk boundaries are crossed.
    weight, sx, sy = random_params(SMALL, batch=1, seed=8)
    field = GaussianRiskField(SMALL, weight, sx, sy)
    gen = torch.Generator().manual_seed(9)
    points = torch.rand(1, 3000, 2, generator=gen) * torch.tensor([44.0, 36.0]) - torch.tensor([2.0, 18.0])
    index = torch.randint(0, 2, (1, 3000), generator=gen)
    fast_points = points.clone().requires_grad_()
    fast = field.query(fast_points, index)
    fast.sum().backward()
    exact_points = points.double().requires_grad_()
    exact = dense_field(SMALL, weight, sx, sy, exact_points, index)
    exact.sum().backward()
    peak = field.sample_grid().max()
    assert (fast.double() - exact).abs().max() <= 1e-4 * peak
    assert (fast_points.grad.double() - exact_points.grad).abs().max() <= 1e-3 * exact_points.grad.abs().max()


def test_narrow_fields_get_a_smaller_radius():
    weight, sx, sy = random_params(SMALL, sigma_min=0.25, sigma_max=0.8)
    narrow = GaussianRiskField(SMALL, weight, sx, sy)
    wide = GaussianRiskField(SMALL, weight, sx, sy, validate=False)
    assert narrow.radius_x < wide.radius_x == 14 and narrow.radius_y < wide.radius_y == 14
    assert (narrow[1].radius_x, narrow[1].radius_y) == (narrow.radius_x, narrow.radius_y)
    # Each axis follows its own widest sigma.
    tall = GaussianRiskField(SMALL, weight, sx * 3.0, sy)
    assert tall.radius_x == truncation_radius(2.4, 1.0, 2.5e-5) and tall.radius_y == narrow.radius_y
