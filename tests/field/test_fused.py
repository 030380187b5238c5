"""The window-sum sampler of ``fused.py``, run eagerly (no compiler) unless said otherwise.

``READ_VLA_TEST_COMPILE=1`` also runs it compiled (tens of seconds of compiling): CI does not.
"""

import os

import pytest
import torch

from read_vla.field import FieldGrid, GaussianRiskField, dense_field, fused

from .test_gaussian import assert_weight_gradient_at_zero_weight_is_the_gaussian, random_params

SMALL = FieldGrid(x_max=40.0, y_min=-16.0, y_max=16.0, num_slices=2)


@pytest.fixture(autouse=True)
def compiler_state():
    saved = dict(fused._state)
    yield
    fused._state.update(saved)


def fused_values(field: GaussianRiskField) -> torch.Tensor:
    """``field.sample_grid()`` through the window sums (eager while compiling is off)."""
    B, T, H, W = field.weight.shape
    flat = [t.reshape(B * T, H, W) for t in field.parameters()]
    radii = (field.radius_x, field.radius_y)
    return fused.FusedSampleGrid.apply(*flat, radii, field.grid.resolution).reshape(B, T, H, W)


def test_half_profile_is_the_gaussian_cut_at_the_floor():
    sigma = torch.tensor([0.25, 0.4, 0.7, 1.0, 1.9, 3.0]).reshape(1, 1, 6)
    alpha = 0.5 / sigma**2
    profile = fused.half_profile(alpha, 14, 1.0)[0, :, 0]  # (15, 6)
    u = torch.arange(15.0)[:, None]
    exact = torch.exp(-alpha[0, 0].double() * u.double() ** 2)
    kept = exact >= fused.FLOOR * 1.001
    assert torch.equal(profile > 0, kept)  # cut where the exponent reaches 30, nowhere else
    # The recurrence's rounding is far below the truncation tolerance (module docstring).
    assert (profile.double() - exact * kept).abs().max() <= 5e-7


@pytest.mark.parametrize("sigma_range", [(0.25, 3.0), (0.25, 0.25), (3.0, 3.0)])
def test_window_sums_match_dense_reference(sigma_range):
    weight, sx, sy = random_params(SMALL, sigma_min=sigma_range[0], sigma_max=sigma_range[1])
    field = GaussianRiskField(SMALL, weight, sx, sy)
    exact = dense_field(SMALL, weight, sx, sy)
    assert (fused_values(field).double() - exact).abs().max() <= 1e-4 * exact.max()


def test_window_sums_match_block_products_on_partial_blocks_and_odd_slices():
    # 13 x 11 cells and 3 slices: a chunk padded with empty slices, no whole 8 x 8 block.
    grid = FieldGrid(x_max=13.0, y_min=-5.0, y_max=6.0, num_slices=3)
    weight, sx, sy = random_params(grid, batch=1, seed=12)
    field = GaussianRiskField(grid, weight, sx, sy)
    torch.testing.assert_close(fused_values(field), field.sample_grid(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("lines", ["row", "column"])
def test_window_sums_keep_the_cut_off_and_need_its_radius(lines):
    # The block sampler's worst case: a line of the widest Gaussians, all tail far from it.
    grid = FieldGrid(num_slices=1)
    weight = torch.zeros(1, 1, 80, 64)
    if lines == "row":
        weight[0, 0, 40] = 1.0
    else:
        weight[0, 0, :, 32] = 1.0
    sigma = torch.full_like(weight, 3.0)
    exact = dense_field(grid, weight, sigma, sigma)
    field = GaussianRiskField(grid, weight, sigma, sigma)

    def relative_error(radius_x, radius_y):
        field.radius_x, field.radius_y = radius_x, radius_y
        return float((fused_values(field).double() - exact).abs().max() / exact.max())

    assert relative_error(14, 14) <= field.tolerance
    assert relative_error(*((12, 14) if lines == "row" else (14, 12))) > field.tolerance


def test_window_sum_gradients_pass_gradcheck():
    grid = FieldGrid(x_max=7.0, y_min=-2.0, y_max=2.0, num_slices=2)
    weight, sx, sy = random_params(grid, batch=1, sigma_min=0.4, sigma_max=1.9, seed=6, dtype=torch.float64)
    inputs = [t.requires_grad_() for t in (weight, sx, sy)]

    def values(w, a, b):
        field = GaussianRiskField(grid, w, a, b, sigma_max=2.0, tolerance=4.0)
        assert (field.radius_x, field.radius_y) == (2, 1)  # both cut-offs active
        return fused_values(field)

    assert torch.autograd.gradcheck(values, inputs)


def test_window_sum_gradients_match_block_products():
    weight, sx, sy = random_params(SMALL, seed=7)
    probe = torch.randn(weight.shape, generator=torch.Generator().manual_seed(8))

    def gradients(sample):
        params = [t.clone().requires_grad_() for t in (weight, sx, sy)]
        (sample(GaussianRiskField(SMALL, *params)) * probe).sum().backward()
        return [p.grad for p in params]

    for window, block in zip(gradients(fused_values), gradients(lambda f: f.sample_grid())):
        assert (window - block).abs().max() <= 1e-5 * block.abs().max()


def test_weight_gradient_at_zero_weight_is_the_gaussian():
    assert_weight_gradient_at_zero_weight_is_the_gaussian(fused_values)


def test_sample_grid_takes_the_window_sums_only_when_compiled_sampling_is_on(monkeypatch):
    calls = []
    real = fused.FusedSampleGrid.apply
    monkeypatch.setattr(fused.FusedSampleGrid, "apply", lambda *a: calls.append(1) or real(*a))
    weight, sx, sy = random_params(SMALL, batch=1)
    field = GaussianRiskField(SMALL, weight, sx, sy)
    fused.compiled_sampling(False)
    field.sample_grid()
    assert calls == []
    # A compiler that fails: one warning, the values of the block products, and off from then on.
    fused.compiled_sampling(True)
    monkeypatch.setattr(fused._STAGES["forward_profiles"], "compiled", None)

    def broken(function, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch, "compile", broken)
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        values = field.sample_grid()
    assert calls == [1] and not fused.compiled_sampling()
    fused.compiled_sampling(False)
    torch.testing.assert_close(values, field.sample_grid(), rtol=0, atol=0)
    fused._state["failed"] = None


@pytest.mark.skipif(
    os.environ.get("READ_VLA_TEST_COMPILE") != "1", reason="compiles: READ_VLA_TEST_COMPILE=1"
)
def test_compiled_window_sums_match_eager_values_and_gradients():
    grid = FieldGrid(num_slices=1)
    weight, sx, sy = random_params(grid, batch=3, seed=5)  # 3 slices: one padded chunk
    probe = torch.randn(weight.shape, generator=torch.Generator().manual_seed(9))

    def run(compiled: bool):
        fused.compiled_sampling(compiled)
        params = [t.clone().requires_grad_() for t in (weight, sx, sy)]
        values = GaussianRiskField(grid, *params).sample_grid()
        (values * probe).sum().backward()
        assert fused.compiled_sampling() == compiled  # no fallback happened
        return [values.detach()] + [p.grad for p in params]

    for compiled, eager in zip(run(True), run(False)):
        assert (compiled - eager).abs().max() <= 1e-5 * eager.abs().max()
