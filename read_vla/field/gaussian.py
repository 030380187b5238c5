"""The continuous Gaussian risk field of Eq. (1)-(2).

``R(x, y, t_k) = sum_ij w_ijk G_ijk(x, y)`` with ``G_ijk`` the normalised axis-aligned 2-D
Gaussian centred on cell ``(i, j)`` with scales ``(sigma_x, sigma_y)``.

Fast path and its truncation bounds
-----------------------------------
Grid sampling evaluates every Gaussian **exactly along y** (all ``W`` columns) and cuts it
off along x at ``r`` rows from its centre. Write ``s = sigma_x,max / resolution`` for the
widest x-scale present. Every source of row ``i`` contributes to target ``(p, q)`` at most
``exp(-(p - i)^2 / (2 s^2))`` times what it contributes to ``(i, q)``, and the sources of row
``i`` together contribute at most ``C(i, q) <= max C`` there (all terms are non-negative).
Summing over the dropped rows ``|p - i| > r``:

    |C_fast - C| / max C  <=  E_grid(r) = 2 * sum_{n > r} exp(-n^2 / (2 s^2)).

Point queries sum a square ``(2r+1)^2`` window of cells around the point's nearest cell.
With ``s`` the widest sigma on either axis, the dropped cells lie at least ``r + 1/2`` cells
away along x or along y; each source is at most its own peak ``w / (2 pi sigma_x sigma_y)``,
which is at most ``max C`` (attained at its own centre, a grid cell), times its decay, so

    |R_fast - R| / max C  <=  E_query(r) = 2 * [2 sum_{n >= 0} exp(-(r + 1/2 + n)^2 / (2 s^2))]
                                           * (1 + sqrt(2 pi) s)

(the bracket bounds the decay summed over the dropped rows, the last factor the unit-peak
profile summed over all columns; the leading 2 takes the union of the two axes).
``truncation_radius`` returns the smallest ``r`` whose bound is at most ``tolerance``; the
default ``tolerance = 5e-5`` (half the 1e-4 the tests demand) gives ``r = 13`` for grid
sampling and ``r = 16`` for queries at ``sigma = 3 m`` on a 1 m grid. Grid profile terms whose
exponent reaches 30 are dropped and query exponents are capped there (``_MAX_EXPONENT``), which
changes either result by at most ``H W exp(-30) < 1e-9`` of the maximum. Since
``s`` is the widest sigma actually present (checked on construction), a field of narrow
Gaussians gets a smaller radius for the same guarantee.

Grid sampling is then one batched matrix product per source row: for source row ``i`` the
``(2r+1, W)`` matrix of weighted x-profiles times the ``(W, W)`` matrix of y-profiles gives
the contribution to target rows ``i - r .. i + r``. Work is ``B T H (2r+1) W^2`` multiply-adds
in BLAS. Slices are processed in chunks and the backward pass is analytic. It reuses the
forward pass's profiles while they are small (up to ``_KEEP_PROFILE_BYTES``, 256 MB: a training
batch of 8 scenes on the default grid keeps 119 MB) and otherwise recomputes them chunk by
chunk, so memory stays near one chunk's profiles (a few MB) for large batches.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from .grid import FieldGrid

_SQRT_2PI = math.sqrt(2.0 * math.pi)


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
    return 2.0 * (2.0 * tail) * (1.0 + _SQRT_2PI * s)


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


def _clamp_straight_through(tensor: torch.Tensor, low: float, high: float) -> torch.Tensor:
    if not tensor.requires_grad:
        return tensor.clamp(low, high)
    return tensor + (tensor.clamp(low, high) - tensor).detach()


# ---------------------------------------------------------------------------- grid sampling
# exp(-30) ~ 9e-14: a profile term whose exponent reaches 30 is set to exactly 0, so no
# denormal reaches the matrix products and the derivative of a dropped term is 0 with it.
# Each dropped term is below exp(-30) of its source's peak: H * W * exp(-30) < 1e-9 of the
# maximum in all, which the bound in the module docstring absorbs.
_MAX_EXPONENT = 30.0
_FLOOR = math.exp(-_MAX_EXPONENT)
# Query windows cap their exponents at 30 instead (their terms are not fed to BLAS).
# Weights below this are treated as exactly 0 (their products would be denormal).
_TINY_WEIGHT = 1e-20
# Target size of one chunk's (n, H, W, W) y-profile tensor.
_CHUNK_BYTES = 3e6
# Profiles up to this size are kept from the forward pass for the backward pass instead of
# being recomputed (their exponentials are most of the work); larger batches recompute.
_KEEP_PROFILE_BYTES = 256e6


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


# ---------------------------------------------------------------------------- point queries
# Points per chunk: one chunk's (n, D, D) window tensors stay near a few MB.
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

        # The bound only depends on the widest Gaussian present (E grows with sigma), rounded up
        # to 5 cm steps so that the radius look-up stays cached.
        def widest(value: float) -> float:
            return min(math.ceil(min(value, self.sigma_max) / 0.05 - 1e-9) * 0.05, self.sigma_max)

        res = grid.resolution
        self.radius = min(truncation_radius(widest(widest_x), res, self.tolerance), grid.height - 1)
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
                one chunk's y-profiles within ``_CHUNK_BYTES`` (about a core's L2 cache), which
                measured fastest on CPU.

        Returns:
            ``(B, T, H, W)`` in the compute dtype (float32 unless the parameters are float64).
        """
        B, T, H, W = self.weight.shape
        w = self.weight.reshape(B * T, H, W)
        sx = self.sigma_x.reshape(B * T, H, W)
        sy = self.sigma_y.reshape(B * T, H, W)
        if chunk_slices is None:
            chunk_slices = max(1, int(_CHUNK_BYTES // (H * W * W * w.element_size())))
        if not isinstance(chunk_slices, int) or chunk_slices < 1:
            raise ValueError(f"chunk_slices must be a positive integer, got {chunk_slices!r}")
        out = _SampleGrid.apply(w, sx, sy, self.radius, self.grid.resolution, chunk_slices)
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
        return _Query.apply(
            points.to(self.dtype),
            slice_index.to(points.device),
            self.weight,
            self.sigma_x,
            self.sigma_y,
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
        field.radius, field.query_radius = self.radius, self.query_radius  # a subset is no wider
        return field

    def detach(self) -> GaussianRiskField:
        """A copy whose parameters carry no autograd history."""
        return self._like(self.weight.detach(), self.sigma_x.detach(), self.sigma_y.detach())

    def __getitem__(self, index) -> GaussianRiskField:
        """The field of a subset of the batch (``index`` an int, slice or index tensor)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return self._like(self.weight[index], self.sigma_x[index], self.sigma_y[index])


# ---------------------------------------------------------------------------- exact reference
def dense_field(
    grid: FieldGrid,
    weight: torch.Tensor,
    sigma_x: torch.Tensor,
    sigma_y: torch.Tensor,
    points: torch.Tensor | None = None,
    slice_index: torch.Tensor | None = None,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Exact Eq. (2): every Gaussian summed at every point, one slice at a time.

    Args:
        grid, weight, sigma_x, sigma_y: as for ``GaussianRiskField`` (no range checks).
        points: optional ``(B, N, 2)``; when omitted the field is evaluated at every cell centre.
        slice_index: ``(B, N)`` long, required with ``points``.
        dtype: evaluation dtype; float64 (the default) is the reference, float32 serves as
            the like-for-like baseline in ``benchmarks/bench_field.py``.

    Returns:
        ``(B, T, H, W)`` without points, ``(B, N)`` with them; in ``dtype``, differentiable.
    """
    _check_params(grid, weight, sigma_x, sigma_y)
    B, T, H, W = weight.shape
    w = weight.to(dtype).reshape(B, T, H * W)
    sx = sigma_x.to(dtype).reshape(B, T, H * W)
    sy = sigma_y.to(dtype).reshape(B, T, H * W)
    centers = grid.cell_centers(device=weight.device, dtype=dtype).reshape(H * W, 2)
    # The same exponent cap as the fast path keeps exp off its slow underflow path; in float64
    # the cap of 80 (exp(-80) ~ 2e-35 of a source's peak) leaves the reference exact.
    cap = 80.0 if dtype == torch.float64 else _MAX_EXPONENT

    def evaluate(query: torch.Tensor, b: int, t: int) -> torch.Tensor:  # query (P, 2) -> (P,)
        dx = query[:, None, 0] - centers[None, :, 0]
        dy = query[:, None, 1] - centers[None, :, 1]
        exponent = (0.5 * ((dx / sx[b, t]) ** 2 + (dy / sy[b, t]) ** 2)).clamp(max=cap)
        return (torch.exp(-exponent) / (2 * math.pi * sx[b, t] * sy[b, t])) @ w[b, t]

    if points is None:
        out = [[evaluate(centers, b, t) for t in range(T)] for b in range(B)]
        return torch.stack([torch.stack(row) for row in out]).reshape(B, T, H, W)
    if slice_index is None:
        raise ValueError("dense_field needs slice_index (B, N) together with points")
    pts = points.to(dtype)
    values = []
    for b in range(B):
        row = pts.new_zeros(pts.shape[1])
        for t in range(T):
            sel = slice_index[b] == t
            if sel.any():
                row = row.index_put((sel.nonzero().squeeze(1),), evaluate(pts[b][sel], b, t))
        values.append(row)
    return torch.stack(values)
