"""Speed and peak memory of the risk field against today's baseline and the dense reference.

    python benchmarks/bench_field.py [--batch 8] [--repeats 5] [--dense-grid]

For a batch on the default 80 x 64 grid with 8 slices and sigma drawn in [0.25, 3] m, prints
in one run, each figure beside its baseline measured in the same interleaved rounds:

- field + all five constraints, forward + backward (a training batch), and ``sample_grid``
  alone, forward + backward and forward: the block-product sampler against the row-product
  sampler it replaced (``baseline`` below, the implementation at commit c10f5dd, kept here
  verbatim);
- the continuous point query of 64 points per sample against ``dense_field`` evaluated in
  the same float32 precision;
- the maximum error of ``sample_grid`` against the exact float64 ``dense_field`` on the first
  sample, beside the stated bound (the tolerance, module docstring of ``gaussian.py``);
- with ``--dense-grid``, ``dense_field`` over the whole batch (minutes on two cores).

Times are the minimum over ``--repeats`` rounds (``--query-repeats`` for the point query, a
few milliseconds each) after a warm-up round; each round runs every variant once, so all of
them see the same machine load. Peak memory is the rise of the
process's resident high-water mark (``VmHWM``, reset before each measurement through
``/proc/self/clear_refs``), so it counts every allocation.
"""

from __future__ import annotations

import argparse
import gc
import math
import time
from pathlib import Path

import torch

from read_vla.field import (
    FieldGrid,
    FieldLossWeights,
    FieldTargets,
    GaussianRiskField,
    dense_field,
    field_loss,
    fused,
    truncation_radius,
)
from read_vla.field.gaussian import _FLOOR, _MAX_EXPONENT, _TINY_WEIGHT
from read_vla.field.targets import rasterize_boxes

TARGET_STEP_S = 0.100  # field + five losses, forward + backward, batch 8 (issue 25)
TARGET_QUERY_SPEEDUP = 5.0  # point query against dense_field


# ---------------------------------------------------------------------------- baseline
# The row-product sampler and the query it came with, as of commit c10f5dd: every Gaussian
# exact along y, cut off along x at r rows; one (2r+1, W) x (W, W) product per source row.
_KEEP_PROFILE_BYTES = 256e6
_CHUNK_BYTES = 3e6


def _profile(squared_offsets: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``exp(-offsets / (2 sigma^2))`` for every source, ``(n, H, W, len(offsets))``; 0 past the cut."""
    arg = squared_offsets * (0.5 / sigma**2).unsqueeze(-1)
    # The cap keeps exp on its fast path (far below it, exp is ~10x slower); capped terms
    # (exactly exp(-30), give or take the last bits) become 0.
    return torch.nn.functional.threshold_(arg.clamp_(max=_MAX_EXPONENT).neg_().exp_(), _FLOOR * 1.001, 0.0)


def _offsets(length: int, radius: int | None, resolution: float, like: torch.Tensor) -> torch.Tensor:
    """Squared row offsets ``(2r+1,)`` (``radius`` given) or column offsets ``(W, W)`` in m^2."""
    if radius is not None:
        return (torch.arange(-radius, radius + 1, device=like.device, dtype=like.dtype) * resolution) ** 2
    cols = torch.arange(length, device=like.device, dtype=like.dtype) * resolution
    return (cols[None, :] - cols[:, None]) ** 2  # [j, q] = (y_q - y_j)^2


def _shift_add(out: torch.Tensor, radius: int) -> torch.Tensor:
    """``(n, H, D, W)`` shares of source row ``i`` at offset ``d`` summed into target rows ``i + d - r``."""
    n, H, D, W = out.shape
    cols = out.permute(0, 2, 1, 3).reshape(n, D, H * W)  # kernel index d, block (i, q)
    summed = torch.nn.functional.fold(cols, output_size=(H + 2 * radius, W), kernel_size=(D, 1))
    return summed[:, 0, radius : radius + H]


def _chunk_forward(weight, sigma_x, sigma_y, radius: int, resolution: float):
    """Field at every cell centre for a chunk of slices, ``(n, H, W)``, and the profiles used."""
    n, H, W = weight.shape
    weight = weight * (weight > _TINY_WEIGHT)
    # Both normalisers depend on the source cell only, so they go into the small factor.
    scale = weight / (2.0 * math.pi * sigma_x * sigma_y)  # (n, H, W)
    px = _profile(_offsets(H, radius, resolution, weight), sigma_x)  # (n, H, W, D)
    py = _profile(_offsets(W, None, resolution, weight), sigma_y)  # (n, H, W_src, W_dst)
    a = (scale.unsqueeze(-1) * px).transpose(2, 3)  # (n, H, D, W): [source row i, offset d, source col j]
    out = torch.matmul(a, py)  # (n, H, D, W_dst): source row i's share of target row i + d - r
    return _shift_add(out, radius), px, py


def _chunk_backward(weight, sigma_x, sigma_y, grad, radius: int, resolution: float, px=None, py=None):
    """Analytic gradients of ``_chunk_forward`` with respect to its three inputs, ``(n, H, W)`` each.

    ``px`` and ``py`` are the forward pass's profiles when it kept them; otherwise they are
    recomputed."""
    _, H, W = weight.shape
    D = 2 * radius + 1
    w0 = weight * (weight > _TINY_WEIGHT)
    norm = 1.0 / (2.0 * math.pi * sigma_x * sigma_y)
    scale = w0 * norm  # (n, H, W)
    row_offsets = _offsets(H, radius, resolution, weight)
    col_offsets = _offsets(W, None, resolution, weight)
    if px is None:
        px = _profile(row_offsets, sigma_x)
        py = _profile(col_offsets, sigma_y)
    # A dropped term (exponent past the cut) is 0 and so is its derivative: d term / d arg = -term.
    g_out = torch.nn.functional.pad(grad, (0, 0, radius, radius)).unfold(1, D, 1)  # (n, H, W_dst, D)
    g_out = g_out.transpose(2, 3)  # (n, H, D, W_dst): [i, d, q] = grad[i + d - r, q]
    g_a = torch.matmul(g_out, py.transpose(-1, -2))  # (n, H, D, W_src)
    g_m = torch.matmul(g_out, (py * col_offsets).transpose(-1, -2))  # (n, H, D, W_src)
    a = scale.unsqueeze(-2) * px.transpose(2, 3)  # (n, H, D, W)
    g_inv_y = -(a * g_m).sum(dim=2)  # (n, H, W): d/d(1 / (2 sy^2))
    g_scale = (g_a * px.transpose(2, 3)).sum(dim=2)  # (n, H, W)
    g_inv_x = -(g_a.transpose(2, 3) * (px * row_offsets)).sum(dim=-1) * scale  # (n, H, W)
    g_weight = g_scale * norm  # Eq. (2) is linear in w: d/dw = G, also where w is 0
    g_sigma_x = -g_scale * scale / sigma_x - g_inv_x / sigma_x**3
    g_sigma_y = -g_scale * scale / sigma_y - g_inv_y / sigma_y**3
    return g_weight, g_sigma_x, g_sigma_y


class _SampleGrid(torch.autograd.Function):
    """Grid sampling with an analytic backward, chunk by chunk.

    The profiles are kept for backward when they are small (``_KEEP_PROFILE_BYTES``; a tiny
    training batch) and recomputed chunk by chunk otherwise, so memory stays at one chunk's
    profiles for large batches whether or not gradients are needed. Double backward is not
    supported.
    """

    @staticmethod
    def forward(ctx, weight, sigma_x, sigma_y, radius: int, resolution: float, chunk: int):
        S, H, W = weight.shape
        profile_bytes = S * H * W * (W + 2 * radius + 1) * weight.element_size()
        keep = any(ctx.needs_input_grad[:3]) and profile_bytes <= _KEEP_PROFILE_BYTES
        ctx.radius, ctx.resolution, ctx.chunk = radius, resolution, chunk
        parts, profiles = [], []
        for s in range(0, S, chunk):
            field, px, py = _chunk_forward(
                weight[s : s + chunk], sigma_x[s : s + chunk], sigma_y[s : s + chunk], radius, resolution
            )
            parts.append(field)
            if keep:
                profiles += [px, py]
        ctx.save_for_backward(weight, sigma_x, sigma_y, *profiles)
        return torch.cat(parts, dim=0)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        weight, sigma_x, sigma_y, *profiles = ctx.saved_tensors
        grad = grad.contiguous()
        grads = [torch.empty_like(weight), torch.empty_like(sigma_x), torch.empty_like(sigma_y)]
        c = ctx.chunk
        for k, s in enumerate(range(0, weight.shape[0], c)):
            px, py = (profiles[2 * k], profiles[2 * k + 1]) if profiles else (None, None)
            parts = _chunk_backward(
                weight[s : s + c],
                sigma_x[s : s + c],
                sigma_y[s : s + c],
                grad[s : s + c],
                ctx.radius,
                ctx.resolution,
                px,
                py,
            )
            for out, part in zip(grads, parts):
                out[s : s + c] = part
        return grads[0], grads[1], grads[2], None, None, None


_QUERY_ELEMENTS = 1 << 20


def _query_window(points, slice_index, weight, sigma_x, sigma_y, grid: FieldGrid, radius: int):
    """Gaussians of the ``(2r+1)^2`` cells around each point's nearest cell.

    Args: points ``(B, n, 2)``, slice_index ``(B, n)``, parameters ``(B, T, H, W)``.

    Returns:
        ``(w, sx, sy, dx, dy, g, capped, flat, inside)``: window tensors ``(B, n, D, D)``
        (``w`` zero outside the grid), offsets point minus centre, unit-weight Gaussian
        values ``g`` with the exponent capped, where it was capped, the flat index of each
        window cell into ``(B, T, H, W)`` and whether the cell lies on the grid.
    """
    B, T, H, W = weight.shape
    res = grid.resolution
    cell = grid.world_to_continuous(points)  # (B, n, 2): continuous (row, col)
    nearest = torch.round(cell).long()
    offsets = torch.arange(-radius, radius + 1, device=points.device)
    rows = nearest[..., 0, None] + offsets  # (B, n, D)
    cols = nearest[..., 1, None] + offsets
    inside = ((rows >= 0) & (rows < H))[..., :, None] & ((cols >= 0) & (cols < W))[..., None, :]
    rows_c, cols_c = rows.clamp(0, H - 1), cols.clamp(0, W - 1)
    b_idx = torch.arange(B, device=points.device)[:, None, None, None]
    k_idx = slice_index[..., None, None]
    flat = ((b_idx * T + k_idx) * H + rows_c[..., :, None]) * W + cols_c[..., None, :]  # (B, n, D, D)
    w = weight.reshape(-1)[flat]
    sx = sigma_x.reshape(-1)[flat]
    sy = sigma_y.reshape(-1)[flat]
    w = w * (inside & (w > _TINY_WEIGHT))
    x_src = grid.x_min + (rows_c.to(points.dtype) + 0.5) * res  # (B, n, D)
    y_src = grid.y_min + (cols_c.to(points.dtype) + 0.5) * res
    dx = (points[..., 0, None] - x_src)[..., :, None]  # (B, n, D, 1)
    dy = (points[..., 1, None] - y_src)[..., None, :]  # (B, n, 1, D)
    exponent = 0.5 * ((dx / sx) ** 2 + (dy / sy) ** 2)
    capped = exponent >= _MAX_EXPONENT
    g = torch.exp(-exponent.clamp(max=_MAX_EXPONENT)) / (2.0 * math.pi * sx * sy)
    return w, sx, sy, dx, dy, g, capped, flat, inside


class _Query(torch.autograd.Function):
    """Point queries with an analytic backward, chunked over points.

    Only the inputs are kept for backward: memory stays at one chunk's windows whether a
    loss queries a few points or refinement queries tens of thousands.
    """

    @staticmethod
    def forward(ctx, points, slice_index, weight, sigma_x, sigma_y, grid: FieldGrid, radius: int):
        ctx.save_for_backward(points, slice_index, weight, sigma_x, sigma_y)
        ctx.grid, ctx.radius = grid, radius
        B, N = slice_index.shape
        chunk = max(1, _QUERY_ELEMENTS // (B * (2 * radius + 1) ** 2))
        ctx.chunk = chunk
        out = []
        for s in range(0, N, chunk):
            w, *_, g, _, _, _ = _query_window(
                points[:, s : s + chunk],
                slice_index[:, s : s + chunk],
                weight,
                sigma_x,
                sigma_y,
                grid,
                radius,
            )
            out.append((w * g).sum(dim=(-2, -1)))
        return torch.cat(out, dim=1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        points, slice_index, weight, sigma_x, sigma_y = ctx.saved_tensors
        need_points, _, need_w, need_sx, need_sy = ctx.needs_input_grad[:5]
        N = slice_index.shape[1]
        g_points = torch.zeros_like(points) if need_points else None
        g_w = torch.zeros_like(weight).reshape(-1) if need_w else None
        g_sx = torch.zeros_like(sigma_x).reshape(-1) if need_sx else None
        g_sy = torch.zeros_like(sigma_y).reshape(-1) if need_sy else None
        for s in range(0, N, ctx.chunk):
            part = slice(s, s + ctx.chunk)
            w, sx, sy, dx, dy, g, capped, flat, inside = _query_window(
                points[:, part], slice_index[:, part], weight, sigma_x, sigma_y, ctx.grid, ctx.radius
            )
            upstream = grad[:, part, None, None]  # (B, n, 1, 1)
            wg = w * g * upstream  # d value / d log-Gaussian, times the upstream gradient
            live = ~capped  # the capped exponent is constant
            if need_points:
                g_points[:, part, 0] -= (wg * live * dx / sx**2).sum(dim=(-2, -1))
                g_points[:, part, 1] -= (wg * live * dy / sy**2).sum(dim=(-2, -1))
            if need_w:  # Eq. (2) is linear in w: d/dw = G on every grid cell, also where w is 0
                g_w.index_add_(0, flat.reshape(-1), (g * upstream * inside).reshape(-1))
            if need_sx:
                d_sx = wg * (live * dx**2 / sx**3 - 1.0 / sx)
                g_sx.index_add_(0, flat.reshape(-1), d_sx.reshape(-1))
            if need_sy:
                d_sy = wg * (live * dy**2 / sy**3 - 1.0 / sy)
                g_sy.index_add_(0, flat.reshape(-1), d_sy.reshape(-1))
        shape = weight.shape
        return (
            g_points,
            None,
            g_w.reshape(shape) if need_w else None,
            g_sx.reshape(shape) if need_sx else None,
            g_sy.reshape(shape) if need_sy else None,
            None,
            None,
        )


class BaselineField(GaussianRiskField):
    """``GaussianRiskField`` sampled and queried the way it was before the block products."""

    def __init__(self, grid: FieldGrid, weight, sigma_x, sigma_y, **kwargs) -> None:
        super().__init__(grid, weight, sigma_x, sigma_y, **kwargs)
        step = 0.05  # the radius look-up's rounding of the widest sigma, as the library's
        widest = min(math.ceil(float(sigma_x.detach().max()) / step - 1e-9) * step, self.sigma_max)
        self.radius = min(truncation_radius(widest, grid.resolution, self.tolerance), grid.height - 1)

    def sample_grid(self, chunk_slices: int | None = None) -> torch.Tensor:
        B, T, H, W = self.weight.shape
        w, sx, sy = (t.reshape(B * T, H, W) for t in self.parameters())
        chunk = max(1, int(_CHUNK_BYTES // (H * W * W * w.element_size())))
        return _SampleGrid.apply(w, sx, sy, self.radius, self.grid.resolution, chunk).reshape(B, T, H, W)

    def query(self, points: torch.Tensor, slice_index: torch.Tensor) -> torch.Tensor:
        weight, sigma_x, sigma_y = self.parameters()
        return _Query.apply(
            points.to(self.dtype), slice_index, weight, sigma_x, sigma_y, self.grid, self.query_radius
        )


# ---------------------------------------------------------------------------- measuring
def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/self/status")


def peak_mb(fn) -> float:
    """Peak resident-memory rise in MB of one call of ``fn()``."""
    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    base = _status_kb("VmRSS")
    fn()
    return max(0.0, (_status_kb("VmHWM") - base) / 1024)


def interleaved(variants: dict, repeats: int) -> dict[str, float]:
    """Minimum seconds of each variant over ``repeats`` rounds after a warm-up round."""
    times: dict[str, list[float]] = {name: [] for name in variants}
    for round_index in range(repeats + 1):
        for name, fn in variants.items():
            start = time.perf_counter()
            fn()
            if round_index:
                times[name].append(time.perf_counter() - start)
    return {name: min(values) for name, values in times.items()}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--points", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--query-repeats", type=int, default=30, help="rounds of the point-query figure (milliseconds each)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1, as in CI)")
    parser.add_argument("--no-compile", action="store_true", help="leave out the compiled sampler")
    parser.add_argument("--dense-grid", action="store_true", help="also time dense_field over the batch")
    return parser.parse_args()


def with_sampler(kind, use_compiled: bool, fn):
    """``fn(kind)`` with the compiled sampler on or off."""

    def run():
        fused.compiled_sampling(use_compiled)
        try:
            return fn(kind)
        finally:
            fused.compiled_sampling(False)

    return run


def variants(fn, compiled: bool) -> dict:
    """The compiled sampler (when it compiled), the block products and the baseline, each running ``fn``."""
    out = {"new": with_sampler(GaussianRiskField, True, fn)} if compiled else {}
    out["block"] = with_sampler(GaussianRiskField, False, fn)
    out["baseline"] = with_sampler(BaselineField, False, fn)
    return out


def line(title: str, times: dict[str, float], target: float | None = None) -> str:
    new = times.get("new", times["block"])
    parts = [f"{title}: {new * 1e3:.1f} ms" + ("" if "new" in times else " (block products)")]
    if "new" in times:
        parts.append(f"block products {times['block'] * 1e3:.1f} ms ({times['block'] / new:.2f}x)")
    parts.append(
        f"baseline (c10f5dd row products) {times['baseline'] * 1e3:.1f} ms ({times['baseline'] / new:.2f}x faster)"
    )
    if target is not None:
        parts.append(f"target {target * 1e3:.0f} ms: {new / target:.2f}x of it")
    return " | ".join(parts)


def compile_sampler(grid, params) -> bool:
    """Compile the fused sampler for this radius (the first call); whether it compiled."""
    fused.compiled_sampling(True)
    start = time.perf_counter()  # the first call compiles every stage for this radius
    GaussianRiskField(grid, *params).sample_grid().sum().backward()
    first_s = time.perf_counter() - start
    compiled = fused.compiled_sampling()
    state = "compiled" if compiled else f"compiling FAILED ({fused._state['failed'][:120]})"
    print(
        f"compiled sampler: {state}; first forward+backward {first_s:.1f} s (compiles; inductor cache reused)"
    )
    fused.compiled_sampling(False)
    return compiled


def loss_targets(grid, B: int) -> FieldTargets:
    """Two boxes on a road with non-drivable sides, and a gently curving trajectory at 8 m/s."""
    T, H, W = grid.num_slices, grid.height, grid.width
    non_drivable = torch.zeros(B, H, W, dtype=torch.bool)
    non_drivable[:, :, :20] = True
    non_drivable[:, :, 44:] = True
    boxes = torch.tensor([[[20.0, 3.5, 0.0, 4.8, 2.0], [35.0, -3.5, 3.1, 4.8, 2.0]]]).repeat(T, 1, 1)
    occupancy = rasterize_boxes(boxes, grid)[None].expand(B, -1, -1, -1).contiguous()
    times = grid.slice_times()
    trajectory = torch.zeros(B, T, 3)
    trajectory[..., 0] = 8.0 * times
    trajectory[..., 1] = 0.2 * times**2
    velocity = torch.tensor([[8.0, 0.0]]).repeat(B, 1)
    return FieldTargets(trajectory, velocity, torch.full((T,), 2.0), non_drivable, occupancy)


def time_sampling(grid, params, fields, compiled: bool, repeats: int) -> None:
    """The field and its five losses, then sample_grid alone, forward and backward and forward only."""
    B = fields[0].shape[0]
    targets = loss_targets(grid, B)

    def loss_step(kind):
        total, _ = field_loss(kind(grid, *params), targets, FieldLossWeights())
        total.backward()

    steps = interleaved(variants(loss_step, compiled), repeats)
    memory = {name: peak_mb(fn) for name, fn in variants(loss_step, compiled).items()}
    print(
        "\n"
        + line(f"field + five losses, forward+backward, batch {B}", steps, TARGET_STEP_S)
        + " | peak MB "
        + ", ".join(f"{name} {mb:.1f}" for name, mb in memory.items())
    )

    def grid_step(kind):
        kind(grid, *params).sample_grid().sum().backward()

    print(
        line(f"sample_grid forward+backward, batch {B}", interleaved(variants(grid_step, compiled), repeats))
    )

    def grid_forward(kind):
        with torch.no_grad():
            kind(grid, *fields).sample_grid()

    print(line(f"sample_grid forward, batch {B}", interleaved(variants(grid_forward, compiled), repeats)))


@torch.no_grad()
def time_queries(grid, fields, field, baseline, points, index, repeats: int) -> None:
    queries = interleaved(
        {
            "new": lambda: field.query(points, index),
            "baseline": lambda: baseline.query(points, index),
            "dense": lambda: dense_field(grid, *fields, points, index, dtype=torch.float32),
        },
        repeats,
    )
    B, P = points.shape[:2]
    print(
        f"query {B}x{P} points: {queries['new'] * 1e3:.2f} ms | dense_field (float32) "
        f"{queries['dense'] * 1e3:.2f} ms: {queries['dense'] / queries['new']:.1f}x faster "
        f"(target {TARGET_QUERY_SPEEDUP:.0f}x) | baseline query {queries['baseline'] * 1e3:.2f} ms "
        f"({queries['dense'] / queries['baseline']:.1f}x dense)"
    )


@torch.no_grad()
def check_accuracy(grid, fields, tolerance: float, compiled: bool, dense_grid: bool) -> None:
    """The sampler's largest error against ``dense_field`` on sample 0, beside the stated bound."""
    first = [t[:1] for t in fields]
    exact = dense_field(grid, *first)
    print()
    for name, use in (("compiled", True), ("block products", False)):
        if use and not compiled:
            continue
        fused.compiled_sampling(use)
        values = GaussianRiskField(grid, *first).sample_grid()
        fused.compiled_sampling(False)
        error = float((values.double() - exact).abs().max() / exact.max())
        verdict = "within" if error <= tolerance else "OUTSIDE"
        print(
            f"max |sample_grid - dense_field| / max field on sample 0, {name}: {error:.2e}, {verdict} "
            f"the stated bound {tolerance:g} (E_grid(rx) + E_grid(ry))"
        )
    if dense_grid:
        start = time.perf_counter()
        dense_field(grid, *fields, dtype=torch.float32)
        print(f"dense_field (float32) over the batch: {time.perf_counter() - start:.1f} s")


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    grid = FieldGrid()
    B, T, H, W = args.batch, grid.num_slices, grid.height, grid.width
    shape = (B, T, H, W)
    weight = torch.rand(shape)
    sigma_x = 0.25 + 2.75 * torch.rand(shape)
    sigma_y = 0.25 + 2.75 * torch.rand(shape)
    fields = (weight, sigma_x, sigma_y)
    field = GaussianRiskField(grid, *fields)
    baseline = BaselineField(grid, *fields)
    points = torch.rand(B, args.points, 2) * torch.tensor([80.0, 64.0]) - torch.tensor([0.0, 32.0])
    index = torch.randint(0, T, (B, args.points))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch {B}, grid {T}x{H}x{W}")
    print(
        f"cut-off radii {field.radius_x} rows x {field.radius_y} columns (baseline: {baseline.radius} rows, "
        f"exact along y); query window {2 * field.query_radius + 1}^2 cells"
    )
    # the samplers: compiled window sums (fused.py), block products, the c10f5dd baseline
    params = [t.clone().requires_grad_() for t in fields]
    compiled = False if args.no_compile else compile_sampler(grid, params)
    time_sampling(grid, params, fields, compiled, args.repeats)
    time_queries(grid, fields, field, baseline, points, index, args.query_repeats)
    check_accuracy(grid, fields, field.tolerance, compiled, args.dense_grid)


if __name__ == "__main__":
    main()
