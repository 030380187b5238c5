"""The continuous Gaussian risk field of Eq. (1)-(2).

``R(x, y, t_k) = sum_ij w_ijk G_ijk(x, y)`` with ``G_ijk`` the normalised axis-aligned 2-D
Gaussian centred on cell ``(i, j)`` with scales ``(sigma_x, sigma_y)``.

Fast path and its truncation bounds
-----------------------------------
Grid sampling cuts every Gaussian off at ``rx`` rows and ``ry`` columns from its centre.
Write ``s_x = sigma_x,max / resolution`` for the widest x-scale present. Every source of row
``i`` contributes to target ``(p, q)`` at most ``exp(-(p - i)^2 / (2 s_x^2))`` times what it
contributes to ``(i, q)``, and the sources of row ``i`` together contribute at most
``C(i, q) <= max C`` there (all terms are non-negative). Summing over the dropped rows
``|p - i| > rx``, and in the same way over the dropped columns ``|q - j| > ry`` (every source
cut off is in one set or the other):

    |C_fast - C| / max C  <=  E_grid(rx; s_x) + E_grid(ry; s_y),
    E_grid(r; s) = 2 * sum_{n > r} exp(-n^2 / (2 s^2)).

Each radius is the smallest whose ``E_grid`` is at most half the tolerance.

Point queries sum a square ``(2r+1)^2`` window of cells around the point's nearest cell.
With ``s`` the widest sigma on either axis, the dropped cells lie at least ``r + 1/2 + n``
cells away along x (``n >= 0`` counting the dropped rows outwards, on either side) or along
y. Along y, a Gaussian centred on a cell centre is monotone between two neighbouring cell
centres, so at the point's ``y`` it is at most its value at the neighbouring centre on one
side plus its value at the one on the other (at the nearest edge centre off the grid): the
sources of row ``i`` together contribute at most ``C(i, q) + C(i, q + 1) <= 2 max C`` at
``(x_i, y)``. Every source of row ``i`` contributes to the point at most
``exp(-(x - x_i)^2 / (2 s^2))`` times that, so the dropped rows add at most
``2 max C * 2 sum_{n >= 0} exp(-(r + 1/2 + n)^2 / (2 s^2))``, and the dropped columns the same
with the axes exchanged:

    |R_fast - R| / max C  <=  E_query(r) = 8 sum_{n >= 0} exp(-(r + 1/2 + n)^2 / (2 s^2)).

``truncation_radius`` returns the smallest ``r`` whose bound is at most a tolerance; the
default ``tolerance = 5e-5`` (half the 1e-4 the tests demand) gives ``rx = ry = 14`` for grid
sampling (``E_grid <= 2.5e-5`` on each axis) and ``r = 15`` for queries at ``sigma = 3 m`` on
a 1 m grid. Grid profile terms whose exponent reaches 30 are dropped and query exponents are
capped there (``_MAX_EXPONENT``), which changes either result by at most
``H W exp(-30) < 1e-9`` of the maximum. Since each ``s`` is the widest sigma actually present
(checked on construction), a field of narrow Gaussians gets smaller radii for the same
guarantee.

Grid sampling is then a batched matrix product per block of ``Ib x Jb = 8 x 8`` sources
(``_BLOCK``): the ``(Ib + 2 rx) x K`` matrix of the block's ``K = Ib Jb`` weighted x-profiles
(each source's ``2 rx + 1`` values on a band, zeros elsewhere) times the ``K x (Jb + 2 ry)``
matrix of its y-profiles gives the block's share of its target window; the windows of
neighbouring blocks overlap and are summed. Work is ``B T H W (Ib + 2 rx)(Jb + 2 ry)``
multiply-adds in BLAS (``(2r + 1) W`` per source before, with exact y-profiles). The backward
pass is analytic: two products of the same size give the gradients of both bands. Slices are
processed in chunks of a few MB on CPU, and the backward pass recomputes each chunk's
profiles instead of keeping them, so memory stays at one chunk's buffers for any batch.

With ``compiled_sampling(True)`` (``fused.py``), grid sampling on CPU instead sums each window
directly, compiled by ``torch.compile``: the same cut-off and the same bound, 3 times fewer
multiply-adds and no matrix products. It is off by default and falls back here when compiling fails.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from . import fused
from .grid import FieldGrid


# ---------------------------------------------------------------------------- the bound
def truncation_bound(radius: int, sigma: float, resolution: float, window: bool = False) -> float:
    """Bound on the error of the cut-off relative to the field's maximum (module docstring).

    Args:
        radius: cut-off radius ``r`` in cells.
        sigma: the widest Gaussian scale in metres (along x for grid sampling, on either
            axis for a query window).
        resolution: cell size in metres.
        window: ``False`` for grid sampling (``E_grid``), ``True`` for point queries (``E_query``).
    """
    s = sigma / resolution
    if not window:
        return 2.0 * sum(math.exp(-((radius + n) ** 2) / (2.0 * s * s)) for n in range(1, 400))
    tail = sum(math.exp(-((radius + 0.5 + n) ** 2) / (2.0 * s * s)) for n in range(0, 400))
    return 8.0 * tail


@lru_cache(maxsize=256)
def truncation_radius(sigma: float, resolution: float, tolerance: float = 5e-5, window: bool = False) -> int:
    """Smallest radius ``r`` (cells) whose ``truncation_bound`` is at most ``tolerance``."""
    if tolerance <= 0:
        raise ValueError(f"tolerance must be positive, got {tolerance}")
    radius = 0
    while truncation_bound(radius, sigma, resolution, window) > tolerance:
        radius += 1
    return radius


# ---------------------------------------------------------------------------- checks
def _check_params(grid: FieldGrid, weight, sigma_x, sigma_y) -> None:
    expected = (grid.num_slices, grid.height, grid.width)
    for name, tensor in (("weight", weight), ("sigma_x", sigma_x), ("sigma_y", sigma_y)):
        if not isinstance(tensor, torch.Tensor):
            raise TypeError(
                f"{name} must be a torch.Tensor of shape (B, T, H, W), got {type(tensor).__name__}"
            )
        if tensor.dim() != 4 or tuple(tensor.shape[1:]) != expected:
            raise ValueError(
                f"{name} must have shape (B, {expected[0]}, {expected[1]}, {expected[2]}) for this grid "
                f"(B, T, H, W), got {tuple(tensor.shape)}"
            )
    if not (weight.shape == sigma_x.shape == sigma_y.shape):
        raise ValueError(
            f"weight, sigma_x and sigma_y must share one shape, got {tuple(weight.shape)}, "
            f"{tuple(sigma_x.shape)}, {tuple(sigma_y.shape)}"
        )


def _check_range(name: str, tensor: torch.Tensor, low: float, high: float, slack: float) -> float:
    """Raise unless ``tensor`` lies in ``[low, high]`` (give or take ``slack``); return its max."""
    lo, hi = torch.aminmax(tensor.detach())
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} contains NaN or Inf")
    if lo < low - slack or hi > high + slack:
        raise ValueError(f"{name} must lie in [{low}, {high}], got values in [{lo:.6g}, {hi:.6g}]")
    return hi


class _ClampStraightThrough(torch.autograd.Function):
    """``clamp(low, high)`` whose gradient passes unchanged (one pass each way)."""

    @staticmethod
    def forward(ctx, tensor, low: float, high: float):
        return tensor.clamp(low, high)

    @staticmethod
    def backward(ctx, grad):
        return grad, None, None


def _clamp_straight_through(tensor: torch.Tensor, low: float, high: float) -> torch.Tensor:
    if not tensor.requires_grad:
        return tensor.clamp(low, high)
    return _ClampStraightThrough.apply(tensor, low, high)


# ---------------------------------------------------------------------------- grid sampling
# exp(-30) ~ 9e-14: a profile term whose exponent reaches 30 is set to exactly 0, so no
# denormal reaches the matrix products and the derivative of a dropped term is 0 with it.
# Each dropped term is below exp(-30) of its source's peak: H * W * exp(-30) < 1e-9 of the
# maximum in all, which the bound in the module docstring absorbs.
# (One owner: fused.py's compiled sampler uses the same cut, floor and tiny weight.)
_MAX_EXPONENT = fused.MAX_EXPONENT
_FLOOR = fused.FLOOR
# Query windows cap their exponents at 30 instead (their terms are not fed to BLAS).
# Weights below this are treated as exactly 0 (their products would be denormal).
_TINY_WEIGHT = fused.TINY_WEIGHT
# Sources per block of the grid's matrix products, (rows Ib, columns Jb). A block's product
# is (Ib + 2 rx) x (Ib Jb) times (Ib Jb) x (Jb + 2 ry): 8 x 8 blocks contract over 64 sources,
# enough for BLAS to run near its speed, and compute (8 + 2r)^2 target cells per source
# instead of the (2r + 1) W of a whole source row. On CPU 8 x 8 measured as fast as any of
# 4 x 8, 4 x 16, 8 x 16 and 16 x 4 (the products are a third of the time, see bench_field).
_BLOCK = (8, 8)
# Target size of one chunk's profiles and block matrices (CPU: a few MB, so that they stay
# in cache and the allocator reuses them chunk after chunk; GPU: few, large launches).
_CHUNK_BYTES = {"cpu": 16e6, "other": 256e6}


def _profile(alpha: torch.Tensor, radius: int, resolution: float, out: torch.Tensor) -> torch.Tensor:
    """``exp(-alpha (d res)^2)`` at offsets ``d = -r .. r`` into ``out`` ``alpha.shape + (2r+1,)``; 0 past the cut.

    ``alpha = 1 / (2 sigma^2)``. All ``2r + 1`` offsets are exponentiated: on contiguous rows
    that measured faster than exponentiating half of them and mirroring the other half.
    """
    offsets = torch.arange(-radius, radius + 1, device=alpha.device, dtype=alpha.dtype) * resolution
    arg = torch.mul(alpha.unsqueeze(-1), -(offsets**2), out=out)
    # The cap keeps exp on its fast path (far below it, exp is ~10x slower); capped terms
    # (exactly exp(-30), give or take the last bits) become 0.
    return torch.nn.functional.threshold_(arg.clamp_(min=-_MAX_EXPONENT).exp_(), _FLOOR * 1.001, 0.0)


def _squared_offsets(radius: int, resolution: float, like: torch.Tensor) -> torch.Tensor:
    """``(2r+1,)`` squared offsets ``(d res)^2`` for ``d = -r .. r``, in m^2."""
    return (torch.arange(-radius, radius + 1, device=like.device, dtype=like.dtype) * resolution) ** 2


def _band(blocks: torch.Tensor, length: int, axis: int) -> torch.Tensor:
    """The ``(n, a, b, Ib, Jb, D)`` profile entries of ``(n, a, b, Ib Jb, width)`` block matrices.

    Row ``s = (i', j')`` of block ``(a, b)`` belongs to the source ``i'`` rows and ``j'``
    columns into the block; its ``D = length`` profile entries start at column ``i'`` for the
    x-profiles (``axis = 0``: columns are target rows) or ``j'`` for the y-profiles
    (``axis = 1``: target columns). A view: writing to it fills the band, reading it picks
    the band of a product's gradient.
    """
    n, a, b, K, width = blocks.shape
    Ib, Jb = _BLOCK
    return blocks.as_strided(
        (n, a, b, Ib, Jb, length),
        (a * b * K * width, b * K * width, K * width, Jb * width + (axis == 0), width + (axis == 1), 1),
        blocks.storage_offset(),
    )


def _to_blocks(tensor: torch.Tensor, fill: float) -> torch.Tensor:
    """``(n, H, W)`` as ``(n, a, b, Ib, Jb)`` blocks, padded with ``fill`` to whole blocks (contiguous)."""
    n, H, W = tensor.shape
    Ib, Jb = _BLOCK
    a, b = -(-H // Ib), -(-W // Jb)
    if (a * Ib, b * Jb) != (H, W):
        tensor = torch.nn.functional.pad(tensor, (0, b * Jb - W, 0, a * Ib - H), value=fill)
    return tensor.reshape(n, a, Ib, b, Jb).transpose(2, 3).contiguous()


def _from_blocks(blocks: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Inverse of ``_to_blocks``: ``(n, a, b, Ib, Jb)`` -> ``(n, H, W)``."""
    n, a, b, Ib, Jb = blocks.shape
    return blocks.transpose(2, 3).reshape(n, a * Ib, b * Jb)[:, :H, :W]


def _windows(padded: torch.Tensor, radii: tuple[int, int]) -> torch.Tensor:
    """Each block's ``(Ib + 2 rx, Jb + 2 ry)`` target window of the padded grid, ``(n, a, b, M, N)`` (a view).

    Block ``(a, b)``'s window starts at padded row ``a Ib`` and column ``b Jb`` (target row
    ``a Ib - rx``, column ``b Jb - ry``); windows of neighbouring blocks overlap.
    """
    n, rows, cols = padded.shape
    rx, ry = radii
    Ib, Jb = _BLOCK
    M, N = Ib + 2 * rx, Jb + 2 * ry
    a, b = (rows - 2 * rx) // Ib, (cols - 2 * ry) // Jb
    s = padded.stride()
    return padded.as_strided(
        (n, a, b, M, N), (s[0], Ib * s[1], Jb * s[2], s[1], s[2]), padded.storage_offset()
    )


def _overlap_add(blocks: torch.Tensor, H: int, W: int, radii: tuple[int, int], work) -> torch.Tensor:
    """Sum each block's ``(M, N)`` target window ``(n, a, b, M, N)`` into the grid, ``(n, H, W)``.

    Windows of blocks ``m = ceil(M / Ib)`` apart do not overlap, so the blocks of one residue
    class ``(a mod m, b mod m)`` are added in one step: ``m^2`` in-place adds in all.
    """
    n, a, b, M, N = blocks.shape
    rx, ry = radii
    Ib, Jb = _BLOCK
    out = work("summed", (n, a * Ib + 2 * rx, b * Jb + 2 * ry)).zero_()
    windows = _windows(out, radii)
    mi, mj = -(-M // Ib), -(-N // Jb)
    for u in range(min(mi, a)):
        for v in range(min(mj, b)):
            windows[:, u::mi, v::mj] += blocks[:, u::mi, v::mj]
    return out[:, rx : rx + H, ry : ry + W]


class _Workspace:
    """Named buffers for one pass over the chunks, reused chunk after chunk.

    A chunk's tensors are a few MB: reusing them keeps them in cache, and memory the process
    has not touched yet is slow to fault in (a kept copy of every chunk's profiles costs more
    to allocate than recomputing them). Buffers asked for with ``zero=True`` are zeroed once;
    callers only ever rewrite the same entries of them.
    """

    def __init__(self, chunk: int, like: torch.Tensor) -> None:
        self.chunk, self.like, self.buffers = chunk, like, {}

    def __call__(self, name: str, shape: tuple[int, ...], zero: bool = False) -> torch.Tensor:
        if name not in self.buffers:
            full = (self.chunk, *shape[1:])
            make = self.like.new_zeros if zero else self.like.new_empty
            self.buffers[name] = make(full)
        return self.buffers[name][: shape[0]]


def _chunk_profiles(weight, sigma_x, sigma_y, radii: tuple[int, int], resolution: float, work: _Workspace):
    """Profiles and block matrices of a chunk of slices ``(n, H, W)``: ``(px, py, xs, ys, scale)``.

    In blocks ``(n, a, b, Ib, Jb, ...)``: ``px`` and ``py`` the profiles ``(..., Dx)`` and
    ``(..., Dy)`` (``_profile``), ``scale = w / (2 pi sx sy)``; ``xs`` ``(n, a, b, K, Ib + 2 rx)``
    the weighted x-profiles and ``ys`` ``(n, a, b, K, Jb + 2 ry)`` the y-profiles of each
    block's ``K = Ib Jb`` sources, zero off their bands (``_band``). ``px``, ``py``, ``xs`` and
    ``ys`` are ``work``'s buffers, valid until the next chunk.
    """
    rx, ry = radii
    Ib, Jb = _BLOCK
    # Padding sources have weight 0 and a valid scale: they add exactly 0.
    weight = _to_blocks(weight, 0.0)
    sigma_x, sigma_y = _to_blocks(sigma_x, 1.0), _to_blocks(sigma_y, 1.0)
    n, a, b = weight.shape[:3]
    weight = weight * (weight > _TINY_WEIGHT)
    # Both normalisers depend on the source cell only, so they go into the x factor.
    scale = weight / (2.0 * math.pi * sigma_x * sigma_y)
    # Exponentials of contiguous profiles (a band's rows are too short to vectorise well),
    # then one strided write into each band.
    shape = (n, a, b, Ib, Jb)
    px = _profile(0.5 / sigma_x**2, rx, resolution, work("px", (*shape, 2 * rx + 1)))
    py = _profile(0.5 / sigma_y**2, ry, resolution, work("py", (*shape, 2 * ry + 1)))
    xs = work("xs", (n, a, b, Ib * Jb, Ib + 2 * rx), zero=True)
    ys = work("ys", (n, a, b, Ib * Jb, Jb + 2 * ry), zero=True)
    torch.mul(scale.unsqueeze(-1), px, out=_band(xs, 2 * rx + 1, 0))
    _band(ys, 2 * ry + 1, 1).copy_(py)
    return px, py, xs, ys, scale


def _chunk_forward(xs, ys, H: int, W: int, radii: tuple[int, int], work: _Workspace) -> torch.Tensor:
    """Field at every cell centre, ``(n, H, W)``, from a chunk's block matrices."""
    n, a, b, K, M = xs.shape
    share = work("share", (n, a, b, M, ys.shape[-1]))  # block (a, b)'s share of its target window
    return _overlap_add(torch.matmul(xs.transpose(-1, -2), ys, out=share), H, W, radii, work)


def _chunk_backward(
    grad, sigma_x, sigma_y, radii, resolution: float, px, py, xs, ys, scale, work: _Workspace
):
    """Analytic gradients of a chunk's field with respect to weight, sigma_x and sigma_y, ``(n, H, W)`` each."""
    n, H, W = grad.shape
    rx, ry = radii
    Ib, Jb = _BLOCK
    _, a, b, K, M = xs.shape
    N = ys.shape[-1]
    padded = work("padded", (n, a * Ib + 2 * rx, b * Jb + 2 * ry), zero=True)  # only the inside is written
    padded[:, rx : rx + H, ry : ry + W] = grad
    windows = work("windows", (n, a, b, M, N)).copy_(_windows(padded, radii))
    g_xs = torch.matmul(ys, windows.transpose(-1, -2), out=work("g_xs", xs.shape))  # d/d xs
    g_ys = torch.matmul(xs, windows, out=work("g_ys", ys.shape))  # d/d ys
    # Only the bands are parameters; a dropped term (exponent past the cut) is 0 and so is
    # its derivative: d term / d arg = -term.
    gx = torch.mul(_band(g_xs, 2 * rx + 1, 0), px, out=work("gx", px.shape))  # (n, a, b, Ib, Jb, Dx)
    gy = torch.mul(_band(g_ys, 2 * ry + 1, 1), py, out=work("gy", py.shape))
    # The profile's sum and second moment in one product: (..., Dx) @ (Dx, 2).
    offsets_x = _squared_offsets(rx, resolution, gx)
    g_scale, g_inv_x = (gx @ torch.stack((torch.ones_like(offsets_x), offsets_x), dim=-1)).unbind(-1)
    g_inv_x = -g_inv_x * scale  # d/d(1 / (2 sx^2))
    g_inv_y = -(gy @ _squared_offsets(ry, resolution, gy))  # d/d(1 / (2 sy^2))
    g_scale, g_inv_x, g_inv_y, scale = (_from_blocks(t, H, W) for t in (g_scale, g_inv_x, g_inv_y, scale))
    norm = 1.0 / (2.0 * math.pi * sigma_x * sigma_y)
    g_weight = g_scale * norm  # Eq. (2) is linear in w: d/dw = G, also where w is 0
    g_sigma_x = -g_scale * scale / sigma_x - g_inv_x / sigma_x**3
    g_sigma_y = -g_scale * scale / sigma_y - g_inv_y / sigma_y**3
    return g_weight, g_sigma_x, g_sigma_y


class _SampleGrid(torch.autograd.Function):
    """Grid sampling with an analytic backward, chunk by chunk.

    The backward pass recomputes each chunk's profiles rather than keeping them: memory stays
    at one chunk's buffers whatever the batch, and on CPU recomputing measured faster than
    allocating a kept copy. Double backward is not supported.
    """

    @staticmethod
    def forward(ctx, weight, sigma_x, sigma_y, radii: tuple[int, int], resolution: float, chunk: int):
        S, H, W = weight.shape
        ctx.radii, ctx.resolution, ctx.chunk = radii, resolution, chunk
        ctx.save_for_backward(weight, sigma_x, sigma_y)
        out = weight.new_empty(S, H, W)
        work = _Workspace(min(chunk, S), weight)
        for s in range(0, S, chunk):
            part = slice(s, s + chunk)
            _, _, xs, ys, _ = _chunk_profiles(
                weight[part], sigma_x[part], sigma_y[part], radii, resolution, work
            )
            out[part] = _chunk_forward(xs, ys, H, W, radii, work)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        weight, sigma_x, sigma_y = ctx.saved_tensors
        S = weight.shape[0]
        grads = [torch.empty_like(weight), torch.empty_like(sigma_x), torch.empty_like(sigma_y)]
        work = _Workspace(min(ctx.chunk, S), weight)
        for s in range(0, S, ctx.chunk):
            part = slice(s, s + ctx.chunk)
            profiles = _chunk_profiles(
                weight[part], sigma_x[part], sigma_y[part], ctx.radii, ctx.resolution, work
            )
            values = _chunk_backward(
                grad[part], sigma_x[part], sigma_y[part], ctx.radii, ctx.resolution, *profiles, work
            )
            for out, value in zip(grads, values):
                out[part] = value
        return grads[0], grads[1], grads[2], None, None, None


def _profile_bytes(weight: torch.Tensor, radii: tuple[int, int]) -> int:
    """Bytes of one chunk's largest buffers (profiles, block matrices, their gradients) for ``weight (S, H, W)``."""
    S, H, W = weight.shape
    rx, ry = radii
    Ib, Jb = _BLOCK
    sources = S * -(-H // Ib) * Ib * -(-W // Jb) * Jb
    per_source = 2 * ((2 * rx + 1) + (2 * ry + 1) + (Ib + 2 * rx) + (Jb + 2 * ry))
    return sources * per_source * weight.element_size()


# ---------------------------------------------------------------------------- point queries
# Points per chunk: one chunk's (n, D, D) window tensors stay near a few MB.
_QUERY_ELEMENTS = 1 << 20


def _source_table(weight, sigma_x, sigma_y) -> torch.Tensor:
    """``(3, B T (H+2) (W+2))``: each source's ``scale = w / (2 pi sx sy)``, ``1 / (2 sx^2)``, ``1 / (2 sy^2)``.

    Computed once per field (``GaussianRiskField.query``), so that a query window gathers
    three contiguous rows of values instead of recomputing them per window cell. A ring of
    cells with ``scale = 0`` around each slice stands for everything off the grid: window
    cells there are clamped onto it and add exactly 0, without a mask.
    """
    B, T, H, W = weight.shape
    # Written in place into the ring's interior: no padded copies or stacking, so a field's
    # first query allocates one table and nothing else of its size.
    table = weight.new_zeros(3, B, T, H + 2, W + 2)
    scale, alpha_x, alpha_y = table[..., 1 : H + 1, 1 : W + 1].unbind(0)
    scale.copy_(weight * (weight > _TINY_WEIGHT) / (2.0 * math.pi * sigma_x * sigma_y))
    alpha_x.copy_(0.5 / sigma_x**2)
    alpha_y.copy_(0.5 / sigma_y**2)
    return table.view(3, -1)


def _query_window(points, slice_index, table, shape, grid: FieldGrid, radius: int, backward: bool = False):
    """Gaussians of the ``(2r+1)^2`` cells around each point's nearest cell.

    Args: points ``(B, n, 2)``, slice_index ``(B, n)``, ``table`` from ``_source_table`` for
    parameters of ``shape = (B, T, H, W)``; ``backward``: also say where the exponent is live.

    Returns:
        ``(scale, ax, ay, dx, dy, e, live, flat)``: the window's ``table`` rows
        ``(B, n, D, D)`` (``scale`` zero off the grid), offsets point minus centre
        ``(B, n, D, 1)`` and ``(B, n, 1, D)``, the unit-peak Gaussian ``e = exp(-ax dx^2 -
        ay dy^2)`` with the exponent capped, where it is below the cap (``None`` unless
        ``backward``), and the flat index of each window cell into the table (off the grid:
        onto its zero ring).
    """
    B, T, H, W = shape
    n = points.shape[1]
    D = 2 * radius + 1
    res = grid.resolution
    cell = grid.world_to_continuous(points)  # (B, n, 2): continuous (row, col)
    # 32-bit indices halve the index arithmetic's memory traffic wherever the table fits.
    index_dtype = torch.int32 if table.shape[1] < 2**31 else torch.int64
    nearest = torch.round(cell).to(index_dtype)
    offsets = torch.arange(-radius, radius + 1, device=points.device, dtype=index_dtype)
    rows = nearest[..., 0, None] + offsets  # (B, n, D)
    cols = nearest[..., 1, None] + offsets
    rows_c, cols_c = rows.clamp(-1, H) + 1, cols.clamp(-1, W) + 1  # in the table's ringed slice
    base = (
        torch.arange(B, device=points.device, dtype=index_dtype)[:, None] * T + slice_index.to(index_dtype)
    ) * (H + 2)  # (B, n)
    flat = ((base[..., None] + rows_c) * (W + 2))[..., :, None] + cols_c[..., None, :]  # (B, n, D, D)
    # One gather of three contiguous rows (indexing the (3, N) table along N is several times
    # faster than gathering (N, 3) rows or each parameter on its own).
    scale, ax, ay = table.index_select(1, flat.reshape(-1)).view(3, B, n, D, D)
    dx = (points[..., 0, None] - (grid.x_min + (rows.to(points.dtype) + 0.5) * res))[..., :, None]
    dy = (points[..., 1, None] - (grid.y_min + (cols.to(points.dtype) + 0.5) * res))[..., None, :]
    # -(ax dx^2 + ay dy^2), two passes over the window (the squared offsets are per row/column).
    exponent = torch.mul(ax, -(dx**2)).addcmul_(ay, -(dy**2))
    live = exponent > -_MAX_EXPONENT if backward else None  # past the cap the exponent is a constant
    e = exponent.clamp_(min=-_MAX_EXPONENT).exp_()
    return scale, ax, ay, dx, dy, e, live, flat


class _Query(torch.autograd.Function):
    """Point queries with an analytic backward, chunked over points.

    Only the inputs are kept for backward: memory stays at one chunk's windows whether a
    loss queries a few points or refinement queries tens of thousands.
    """

    @staticmethod
    def forward(ctx, points, slice_index, weight, sigma_x, sigma_y, table, grid: FieldGrid, radius: int):
        ctx.save_for_backward(points, slice_index, weight, sigma_x, sigma_y, table)
        ctx.grid, ctx.radius = grid, radius
        B, N = slice_index.shape
        chunk = max(1, _QUERY_ELEMENTS // (B * (2 * radius + 1) ** 2))
        ctx.chunk = chunk
        out = []
        for s in range(0, N, chunk):
            part = slice(s, s + chunk)
            scale, *_, e, _, _ = _query_window(
                points[:, part], slice_index[:, part], table, weight.shape, grid, radius
            )
            out.append(e.mul_(scale).sum(dim=(-2, -1)))  # e is not needed after: no temporary
        return torch.cat(out, dim=1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        points, slice_index, weight, sigma_x, sigma_y, table = ctx.saved_tensors
        need_points = ctx.needs_input_grad[0]
        need_params = any(ctx.needs_input_grad[2:5])
        N = slice_index.shape[1]
        g_points = torch.zeros_like(points) if need_points else None
        # d/d (w, sx, sy) on the ringed slices of the table: the chain rule runs on the window
        # cells (a fraction of the grid for a loss's few points), the ring is cropped at the end.
        g_params = torch.zeros_like(table) if need_params else None
        for s in range(0, N, ctx.chunk):
            part = slice(s, s + ctx.chunk)
            scale, ax, ay, dx, dy, e, live, flat = _query_window(
                points[:, part],
                slice_index[:, part],
                table,
                weight.shape,
                ctx.grid,
                ctx.radius,
                backward=True,
            )
            upstream = grad[:, part, None, None]  # (B, n, 1, 1)
            we = scale * e * upstream * live  # d value / d (-exponent), times the upstream gradient
            if need_points:  # d exponent / d x = 2 ax dx
                g_points[:, part, 0] -= 2.0 * (we * ax * dx).sum(dim=(-2, -1))
                g_points[:, part, 1] -= 2.0 * (we * ay * dy).sum(dim=(-2, -1))
            if need_params:
                # d/d scale = e on every grid cell, also where w is 0 (Eq. (2) is linear in w);
                # d/d ax = -we dx^2, d/d ay = -we dy^2. With 1 / sx = sqrt(2 ax) and
                # norm = 1 / (2 pi sx sy) = sqrt(ax ay) / pi from the table (0 on the ring):
                g_scale = e * upstream
                root_x, root_y = (2.0 * ax).sqrt(), (2.0 * ay).sqrt()
                g_w = g_scale * (root_x * root_y / (2.0 * math.pi))
                g_sx = (we * dx**2 * root_x * root_x - g_scale * scale) * root_x  # d s / d sx = -s / sx
                g_sy = (we * dy**2 * root_y * root_y - g_scale * scale) * root_y
                parts = torch.stack((g_w, g_sx, g_sy))
                g_params.index_add_(1, flat.reshape(-1).long(), parts.reshape(3, -1))
        g_w = g_sx = g_sy = None
        if need_params:
            B, T, H, W = weight.shape
            ringed = g_params.reshape(3, B, T, H + 2, W + 2)[..., 1 : H + 1, 1 : W + 1]
            g_w, g_sx, g_sy = ringed.unbind(0)
        return g_points, None, g_w, g_sx, g_sy, None, None, None


# ---------------------------------------------------------------------------- the field
class GaussianRiskField:
    """A risk field given by per-cell Gaussian weights and scales (Eq. 1-2).

    Args:
        grid: the ``FieldGrid`` the parameters live on.
        weight: ``(B, T, H, W)`` in [0, 1].
        sigma_x: ``(B, T, H, W)`` scale along x in metres, within ``[sigma_min, sigma_max]``.
        sigma_y: ``(B, T, H, W)`` scale along y in metres, within ``[sigma_min, sigma_max]``.
        sigma_min, sigma_max: the allowed sigma range. The cut-off radius follows from the widest
            sigma actually present (``sigma_max`` when ``validate=False``).
        tolerance: bound on the fast path's error relative to the field's maximum, for grid
            samples and for queries (``truncation_bound``; module docstring).
        validate: check value ranges (one host sync); shapes are always checked.

    All evaluation runs in float32 whatever the parameters' dtype (bf16 inputs are upcast).
    """

    def __init__(
        self,
        grid: FieldGrid,
        weight: torch.Tensor,
        sigma_x: torch.Tensor,
        sigma_y: torch.Tensor,
        sigma_min: float = 0.25,
        sigma_max: float = 3.0,
        tolerance: float = 5e-5,
        validate: bool = True,
    ) -> None:
        if not isinstance(grid, FieldGrid):
            raise TypeError(f"grid must be a FieldGrid, got {type(grid).__name__}")
        if not 0 < sigma_min <= sigma_max:
            raise ValueError(
                f"need 0 < sigma_min <= sigma_max, got sigma_min={sigma_min}, sigma_max={sigma_max}"
            )
        _check_params(grid, weight, sigma_x, sigma_y)
        compute = torch.float64 if weight.dtype == torch.float64 else torch.float32
        self.grid = grid
        self.weight = weight.to(compute)
        self.sigma_x = sigma_x.to(compute)
        self.sigma_y = sigma_y.to(compute)
        self.sigma_min = float(sigma_min)
        self.sigma_max = float(sigma_max)
        self.tolerance = float(tolerance)
        if validate:
            # Low-precision rounding may step just outside the ranges; anything further is a bug.
            low_precision = weight.dtype in (torch.bfloat16, torch.float16)
            slack = 1e-2 if low_precision else 1e-6
            widest_x = _check_range("sigma_x", self.sigma_x, sigma_min, sigma_max, slack * sigma_max)
            widest_y = _check_range("sigma_y", self.sigma_y, sigma_min, sigma_max, slack * sigma_max)
            _check_range("weight", self.weight, 0.0, 1.0, slack)
        else:
            widest_x = widest_y = sigma_max
        # Values are clamped into range (rounding slack), gradients pass unchanged: a plain
        # clamp would zero them exactly at the bounds, e.g. for a weight of 0.
        self.weight = _clamp_straight_through(self.weight, 0.0, 1.0)
        self.sigma_x = _clamp_straight_through(self.sigma_x, self.sigma_min, self.sigma_max)
        self.sigma_y = _clamp_straight_through(self.sigma_y, self.sigma_min, self.sigma_max)
        self._table = None  # the sources' query table (``_source_table``), made on the first query

        # The bound only depends on the widest Gaussian present (E grows with sigma), rounded up
        # to 5 cm steps so that the radius look-up stays cached.
        def widest(value: float) -> float:
            return min(math.ceil(min(value, self.sigma_max) / 0.05 - 1e-9) * 0.05, self.sigma_max)

        res = grid.resolution
        # Grid sampling cuts off along both axes: each axis gets half the tolerance (the two
        # bounds add, module docstring). A radius past the grid's extent drops nothing.
        self.radius_x = min(truncation_radius(widest(widest_x), res, self.tolerance / 2), grid.height - 1)
        self.radius_y = min(truncation_radius(widest(widest_y), res, self.tolerance / 2), grid.width - 1)
        self.query_radius = truncation_radius(
            widest(max(widest_x, widest_y)), res, self.tolerance, window=True
        )

    @property
    def batch_size(self) -> int:
        return self.weight.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.weight.device

    def parameters(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(weight, sigma_x, sigma_y)`` as used for evaluation."""
        return self.weight, self.sigma_x, self.sigma_y

    # ------------------------------------------------------------------ C = R at cell centres
    def sample_grid(self, chunk_slices: int | None = None) -> torch.Tensor:
        """The field at every cell centre, ``C`` in the paper.

        Args:
            chunk_slices: how many ``(b, t)`` slices to evaluate at once; the default keeps
                one chunk's profiles and block matrices near ``_CHUNK_BYTES`` for the device
                (a few MB on CPU, which measured fastest there). The compiled sampler
                (``compiled_sampling``, CPU) always takes ``fused.CHUNK_SLICES``.

        Returns:
            ``(B, T, H, W)`` in the compute dtype (float32 unless the parameters are float64).
        """
        B, T, H, W = self.weight.shape
        w = self.weight.reshape(B * T, H, W)
        sx = self.sigma_x.reshape(B * T, H, W)
        sy = self.sigma_y.reshape(B * T, H, W)
        if chunk_slices is None:
            budget = _CHUNK_BYTES["cpu" if w.device.type == "cpu" else "other"]
            chunk_slices = max(1, int(budget // _profile_bytes(w[:1], (self.radius_x, self.radius_y))))
        if not isinstance(chunk_slices, int) or chunk_slices < 1:
            raise ValueError(f"chunk_slices must be a positive integer, got {chunk_slices!r}")
        radii = (self.radius_x, self.radius_y)
        if fused.use_fused(w.device):
            out = fused.FusedSampleGrid.apply(w, sx, sy, radii, self.grid.resolution)
            if fused.compiled_sampling():  # else compiling failed: this once ran eagerly
                return out.reshape(B, T, H, W)
        out = _SampleGrid.apply(w, sx, sy, radii, self.grid.resolution, chunk_slices)
        return out.reshape(B, T, H, W)

    # ------------------------------------------------------------------ continuous queries
    def query(self, points: torch.Tensor, slice_index: torch.Tensor) -> torch.Tensor:
        """The field at arbitrary points of given slices.

        Args:
            points: ``(B, N, 2)`` of ``(x, y)`` in metres, anywhere (inside or outside the grid).
            slice_index: ``(B, N)`` long, slice ``k`` in ``[0, T)`` for each point.

        Returns:
            ``(B, N)``, differentiable with respect to the points and all three parameters.
        """
        B, T, H, W = self.weight.shape
        if points.dim() != 3 or points.shape[0] != B or points.shape[-1] != 2:
            raise ValueError(f"points must have shape (B={B}, N, 2), got {tuple(points.shape)}")
        N = points.shape[1]
        if slice_index.shape != (B, N):
            raise ValueError(f"slice_index must have shape (B={B}, N={N}), got {tuple(slice_index.shape)}")
        if slice_index.dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
            raise TypeError("slice_index must be an integer tensor; use query_times for continuous time")
        if N == 0:
            return points.new_zeros(B, 0, dtype=self.dtype)
        if not torch.isfinite(points).all():
            raise ValueError("points contain NaN or Inf")
        if int(slice_index.min()) < 0 or int(slice_index.max()) >= T:
            raise ValueError(
                f"slice_index must lie in [0, {T}), got values in "
                f"[{int(slice_index.min())}, {int(slice_index.max())}]"
            )
        if self._table is None:  # shared by every query of this field and their backward passes
            with torch.no_grad():
                self._table = _source_table(self.weight, self.sigma_x, self.sigma_y)
        return _Query.apply(
            points.to(self.dtype),
            slice_index.to(points.device),
            self.weight,
            self.sigma_x,
            self.sigma_y,
            self._table,
            self.grid,
            self.query_radius,
        )

    def query_times(self, points: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        """The field at points and continuous times, linear between neighbouring slices.

        Times before the first slice or after the last are clamped to it (the field has no
        slice at t = 0). Gradients flow to the points and parameters, not to ``times``.

        Args:
            points: ``(B, N, 2)``.
            times: ``(B, N)`` seconds.

        Returns:
            ``(B, N)``.
        """
        T = self.grid.num_slices
        if times.shape != points.shape[:2]:
            raise ValueError(f"times must have shape {tuple(points.shape[:2])}, got {tuple(times.shape)}")
        s = self.grid.time_to_slice(times.detach().to(self.dtype)).clamp(0.0, T - 1.0)
        lower = torch.floor(s).long().clamp(0, T - 1)
        upper = (lower + 1).clamp(max=T - 1)
        frac = s - lower.to(s.dtype)
        v_lo = self.query(points, lower)
        v_hi = self.query(points, upper)
        return v_lo * (1.0 - frac) + v_hi * frac

    def query_trajectory(self, trajectory: torch.Tensor) -> torch.Tensor:
        """Risk at each pose of ``trajectory (B, K, >=2)``, pose ``k`` at slice ``k``: ``(B, K)``."""
        B, K = trajectory.shape[:2]
        if K != self.grid.num_slices:
            raise ValueError(
                f"trajectory has {K} poses but the field has {self.grid.num_slices} slices; "
                "use query_times for other sampling"
            )
        index = torch.arange(K, device=trajectory.device).expand(B, K)
        return self.query(trajectory[..., :2], index)

    def _like(self, weight, sigma_x, sigma_y) -> GaussianRiskField:
        field = GaussianRiskField(
            self.grid,
            weight,
            sigma_x,
            sigma_y,
            self.sigma_min,
            self.sigma_max,
            self.tolerance,
            validate=False,
        )
        # A subset is no wider.
        field.radius_x, field.radius_y, field.query_radius = self.radius_x, self.radius_y, self.query_radius
        return field

    def detach(self) -> GaussianRiskField:
        """A copy whose parameters carry no autograd history."""
        return self._like(self.weight.detach(), self.sigma_x.detach(), self.sigma_y.detach())

    def __getitem__(self, index) -> GaussianRiskField:
        """The field of a subset of the batch (``index`` an int, slice or index tensor)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return self._like(self.weight[index], self.sigma_x[index], self.sigma_y[index])


def __getattr__(name: str):
    # The exact reference lives in reference.py (which imports this module); it stays
    # importable from here as it was.
    if name == "dense_field":
        from .reference import dense_field

        return dense_field
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
