"""Grid sampling as direct window sums, written for ``torch.compile`` on CPU.

The same field as the block products of ``gaussian.py`` and the same cut-off (every Gaussian
summed on its ``(2 rx + 1) x (2 ry + 1)`` window of cells, terms whose exponent reaches 30
dropped), computed without matrix products: a pass along the columns, then a fold along the
rows. Eagerly that is hundreds of small tensor operations; compiled, each stage below is one
loop nest over a few MB of cache-resident buffers, and the whole pass does
``B T H W (rx + 1)(2 ry + 1)`` multiply-adds forward and twice that backward (the block
products did ``(8 + 2 rx)(8 + 2 ry)`` per source and product, 3 times as many at ``r = 14``,
at BLAS's small-matrix speed).

Per slice, with ``s = w / (2 pi sx sy)``, ``ax = 1 / (2 sx^2)``, ``ay = 1 / (2 sy^2)`` of each
source ``(i, j)`` and its half profiles ``X_u = exp(-ax (u res)^2)``, ``Y_d = exp(-ay (d res)^2)``
for ``u, d >= 0``:

    R[u, i, q] = sum_{|d| <= ry} s X_u Y_|d|  (source (i, q - d))       # columns
    C[p, q]    = R[0, p, q] + sum_{u=1..rx} R[u, p - u, q] + R[u, p + u, q]   # rows, folded

A Gaussian is symmetric, so source row ``i`` sends the same row ``R[u, i]`` to target rows
``i - u`` and ``i + u``: half the profile along x. The backward pass folds the upstream
gradient ``G`` the same way, ``Gf[u, i] = G[i - u] + G[i + u]``, and reads off the three
moments of each source's window in closed form:

    U0[u, i, j] = sum_d Gf[u, i, j + d] Y_|d|,   U2 = the same with (d res)^2 Y_|d|
    dL/ds = sum_u X_u U0,  dL/dax = -s sum_u (u res)^2 X_u U0,  dL/day = -s sum_u X_u U2

and from those the gradients of ``w, sx, sy`` (``gaussian._chunk_backward``'s chain rule).

The half profiles come from one exponential per source and axis: ``X_u = q^(u^2)`` with
``q = exp(-ax res^2)``, by the recurrence ``X_u = X_{u-1} q^(2u - 1)``. ``q``'s rounding grows
``u^2``-fold, but only on terms of size ``exp(-ax (u res)^2)``: at most ``6e-8 / (e ax res^2)``
of a profile's peak, below ``5e-7`` for ``sigma <= 3`` m on a 1 m grid, a hundred times below
the cut-off's tolerance. Terms below ``exp(-30)`` are set to 0 as in the block sampler, and
every factor of the recurrence is kept at or above ``1e-17`` so that no product is denormal.

``compiled_sampling`` turns the compiled path on (``READ_VLA_FIELD_COMPILE=1`` does at import).
It is off by default: tests and CI never wait on a compiler. It runs on CPU only (GPUs keep
the block products), and each stage is compiled on first use for each radius and chunk shape:
tens of seconds in a fresh process with an empty inductor cache, a few seconds with a warm one
(``benchmarks/bench_field.py`` prints it). Where compiling fails (no C++ compiler, an
unsupported platform) the failure is reported once as a warning, the stage runs eagerly, and
``GaussianRiskField.sample_grid`` goes back to the block products from then on.
"""

from __future__ import annotations

import math
import os
import warnings

import torch
import torch.nn.functional as F

# Shared with gaussian.py's block sampler (which imports this module): the same cut and floor.
MAX_EXPONENT = 30.0
FLOOR = math.exp(-MAX_EXPONENT)
TINY_WEIGHT = 1e-20
# Slices per compiled call: the stage buffers (``(rx + 1) H (W + 2 ry)`` floats per slice,
# 1.8 MB at 4 slices and r = 14) stay small, and a fixed size means one compiled kernel per
# radius. In a training step the rest of the model frees and reallocates around the field,
# and the C allocator hands freed memory back to the system: every buffer of a larger chunk
# was then faulted in afresh each step. At 8 slices a tiny-preset step faulted 77 MB
# (~20k pages) and spent 0.28 s; at 4 slices 17 MB and 0.22 s (bench_train.py). Alone,
# 4 and 8 slices run equally fast.
CHUNK_SLICES = 4
# Smallest factor of the profile recurrence: below FLOOR, and products of two stay normal.
_CHAIN_FLOOR = 1e-17

_state = {"enabled": os.environ.get("READ_VLA_FIELD_COMPILE", "0") == "1", "failed": None}


def compiled_sampling(enabled: bool | None = None) -> bool:
    """Turn compiled grid sampling on or off (``None``: leave it); return whether it is in use.

    In use means enabled and not failed: after a compiler failure this returns ``False``.
    """
    if enabled is not None:
        _state["enabled"] = bool(enabled)
    return _state["enabled"] and _state["failed"] is None


def use_fused(device: torch.device) -> bool:
    """Whether ``sample_grid`` on ``device`` takes this module's compiled path."""
    return device.type == "cpu" and compiled_sampling()


class _Stage:
    """One stage, compiled on first use; run eagerly once compiling has failed."""

    def __init__(self, function) -> None:
        self.function, self.compiled = function, None

    def __call__(self, *args):
        if compiled_sampling():
            try:
                if self.compiled is None:
                    self.compiled = torch.compile(self.function, dynamic=False)
                return self.compiled(*args)
            except Exception as error:  # noqa: BLE001 - any compiler failure falls back
                _state["failed"] = f"{type(error).__name__}: {error}"
                warnings.warn(
                    "read_vla.field: compiling the grid sampler failed; sampling falls back to "
                    f"the uncompiled path ({_state['failed'][:200]})",
                    RuntimeWarning,
                    stacklevel=2,
                )
        return self.function(*args)


# ---------------------------------------------------------------------------- the math
def source_terms(weight, sigma_x, sigma_y):
    """``(s, ax, ay)`` of ``(n, H, W)`` sources: ``w / (2 pi sx sy)``, ``1 / (2 sx^2)``, ``1 / (2 sy^2)``."""
    weight = weight * (weight > TINY_WEIGHT)
    return weight / (2.0 * math.pi * sigma_x * sigma_y), 0.5 / sigma_x**2, 0.5 / sigma_y**2


def half_profile(alpha: torch.Tensor, radius: int, resolution: float) -> torch.Tensor:
    """``exp(-alpha (u res)^2)`` for ``u = 0 .. r``, ``(n, r + 1, H, W)`` from ``alpha (n, H, W)``; 0 past the cut."""
    # Every factor is kept at or above _CHAIN_FLOOR, so no product is denormal; a term that
    # reached it is below the cut and zeroed at the end (the chain never grows). Each step
    # reads the previous one once: the compiler's expression tree stays linear in the radius.
    q = torch.exp(-(alpha * (resolution * resolution)).clamp(max=MAX_EXPONENT))
    q2 = (q * q).clamp(min=_CHAIN_FLOOR)
    values = [torch.ones_like(q), q]
    term, ratio = q, q
    for _ in range(2, radius + 1):
        ratio = (ratio * q2).clamp(min=_CHAIN_FLOOR)  # q^(2u - 1)
        term = (term * ratio).clamp(min=_CHAIN_FLOOR)  # q^(u^2)
        values.append(term)
    profile = torch.stack(values[: radius + 1], dim=1)
    return torch.where(profile >= FLOOR * 1.001, profile, torch.zeros_like(profile))


def _forward_profiles(weight, sigma_x, sigma_y, rx: int, ry: int, resolution: float):
    """``s X_u`` and ``Y_d`` of the sources with ``ry`` zero columns each side: ``(n, r + 1, H, W + 2 ry)``."""
    # The zero columns stand for sources of weight 0 (their products are exactly 0). They are
    # concatenated to the profiles of the grid's own sources rather than padding the inputs:
    # no profile is computed for them (3 in 10 of the work at r = 14) and no lane is masked.
    scale, ax, ay = source_terms(weight, sigma_x, sigma_y)
    weighted_x = scale[:, None] * half_profile(ax, rx, resolution)
    profile_y = half_profile(ay, ry, resolution)
    return _zero_columns(weighted_x, ry), _zero_columns(profile_y, ry)


def _zero_columns(tensor, ry: int):
    """``tensor (..., W)`` with ``ry`` zero columns each side, concatenated (a pad masks every lane)."""
    zeros = tensor.new_zeros(*tensor.shape[:-1], ry)
    return torch.cat((zeros, tensor, zeros), dim=-1)


def _forward_columns(weighted_x, profile_y, ry: int):
    """``R (n, rx + 1, H, W)``: each source row's share at x-offset ``u`` in every target column."""
    W = weighted_x.shape[-1] - 2 * ry
    rows = weighted_x[..., ry : ry + W] * profile_y[:, 0, None, :, ry : ry + W]
    for d in range(1, ry + 1):  # target q gets source q - d and source q + d
        left, right = slice(ry - d, ry - d + W), slice(ry + d, ry + d + W)
        rows = rows + weighted_x[..., left] * profile_y[:, d, None, :, left]
        rows = rows + weighted_x[..., right] * profile_y[:, d, None, :, right]
    return rows


def _forward_rows(rows, rx: int):
    """``C (n, H, W)``: source row ``i``'s share at offset ``u`` lands on rows ``i - u`` and ``i + u``."""
    H = rows.shape[2]
    padded = F.pad(rows, (0, 0, rx, rx))
    values = rows[:, 0]
    for u in range(1, rx + 1):
        values = values + padded[:, u, rx - u : rx - u + H] + padded[:, u, rx + u : rx + u + H]
    return values


def _backward_profiles(weight, sigma_x, sigma_y, rx: int, ry: int, resolution: float):
    """``(s, X, Y)``: source scales ``(n, H, W)`` and half profiles ``(n, r + 1, H, W)``, recomputed."""
    scale, ax, ay = source_terms(weight, sigma_x, sigma_y)
    return scale, half_profile(ax, rx, resolution), half_profile(ay, ry, resolution)


def _backward_fold(grad, rx: int, ry: int):
    """``Gf (n, rx + 1, H, W + 2 ry)``: ``G[i - u] + G[i + u]`` (``G[i]`` at ``u = 0``), ``ry`` zero columns each side."""
    H = grad.shape[1]
    padded = F.pad(grad, (0, 0, rx, rx))
    folded = [grad] + [
        padded[:, rx + u : rx + u + H] + padded[:, rx - u : rx - u + H] for u in range(1, rx + 1)
    ]
    return _zero_columns(torch.stack(folded, dim=1), ry)


def _backward_columns(folded, profile_y, ry: int, resolution: float):
    """``(U0, U2)``, ``(n, rx + 1, H, W)``: the folded gradient on each source's columns against ``Y`` and ``(d res)^2 Y``."""
    W = folded.shape[-1] - 2 * ry
    u0 = folded[..., ry : ry + W] * profile_y[:, None, 0]
    u2 = torch.zeros_like(u0)
    for d in range(1, ry + 1):
        pair = (folded[..., ry + d : ry + d + W] + folded[..., ry - d : ry - d + W]) * profile_y[:, None, d]
        u0 = u0 + pair
        u2 = u2 + pair * ((d * resolution) ** 2)
    return u0, u2


def _backward_moments(scale, profile_x, u0, u2, sigma_x, sigma_y, rx: int, resolution: float):
    """Gradients ``(n, H, W)`` of ``w, sx, sy`` from the window moments (module docstring)."""
    offsets = (torch.arange(rx + 1, device=scale.device, dtype=scale.dtype) * resolution) ** 2
    xu = profile_x * u0
    g_scale = xu.sum(dim=1)
    g_inv_x = -scale * (xu * offsets[:, None, None]).sum(dim=1)  # d/d(1 / (2 sx^2))
    g_inv_y = -scale * (profile_x * u2).sum(dim=1)
    norm = 1.0 / (2.0 * math.pi * sigma_x * sigma_y)
    g_weight = g_scale * norm  # Eq. (2) is linear in w: d/dw = G, also where w is 0
    g_sigma_x = -g_scale * scale / sigma_x - g_inv_x / sigma_x**3
    g_sigma_y = -g_scale * scale / sigma_y - g_inv_y / sigma_y**3
    return g_weight, g_sigma_x, g_sigma_y


# A graph boundary between stages keeps each stage's output a buffer: fused into its consumer,
# a profile would be recomputed for every one of the 2 ry + 1 columns that read it.
_STAGES = {
    name: _Stage(function)
    for name, function in (
        ("forward_profiles", _forward_profiles),
        ("forward_columns", _forward_columns),
        ("forward_rows", _forward_rows),
        ("backward_profiles", _backward_profiles),
        ("backward_fold", _backward_fold),
        ("backward_columns", _backward_columns),
        ("backward_moments", _backward_moments),
    )
}


def forward_chunk(weight, sigma_x, sigma_y, radii: tuple[int, int], resolution: float) -> torch.Tensor:
    """The field at every cell centre of ``(n, H, W)`` slices, ``(n, H, W)``."""
    rx, ry = radii
    weighted_x, profile_y = _STAGES["forward_profiles"](weight, sigma_x, sigma_y, rx, ry, resolution)
    return _STAGES["forward_rows"](_STAGES["forward_columns"](weighted_x, profile_y, ry), rx)


def backward_chunk(weight, sigma_x, sigma_y, grad, radii: tuple[int, int], resolution: float):
    """Gradients of ``(grad * forward_chunk(...)).sum()`` by ``weight, sigma_x, sigma_y``, ``(n, H, W)`` each."""
    rx, ry = radii
    scale, profile_x, profile_y = _STAGES["backward_profiles"](weight, sigma_x, sigma_y, rx, ry, resolution)
    u0, u2 = _STAGES["backward_columns"](_STAGES["backward_fold"](grad, rx, ry), profile_y, ry, resolution)
    return _STAGES["backward_moments"](scale, profile_x, u0, u2, sigma_x, sigma_y, rx, resolution)


def _padded(tensors, size: int):
    """The chunk's inputs padded with zero-weight, unit-scale slices to ``size`` slices."""
    n = tensors[0].shape[0]
    if n == size:
        return tensors
    return [F.pad(t, (0, 0, 0, 0, 0, size - n), value=fill) for t, fill in zip(tensors, (0.0, 1.0, 1.0, 0.0))]


class FusedSampleGrid(torch.autograd.Function):
    """Grid sampling by direct window sums, with the closed-form backward, in chunks of ``CHUNK_SLICES``.

    The backward pass recomputes each chunk's profiles (memory stays at one chunk's buffers).
    The last chunk is padded to full size with zero-weight slices, so that every call of a
    compiled stage has one shape. Double backward is not supported.
    """

    @staticmethod
    def forward(ctx, weight, sigma_x, sigma_y, radii: tuple[int, int], resolution: float):
        ctx.radii, ctx.resolution = radii, resolution
        ctx.save_for_backward(weight, sigma_x, sigma_y)
        S = weight.shape[0]
        out = weight.new_empty(weight.shape)
        for s in range(0, S, CHUNK_SLICES):
            part = slice(s, s + CHUNK_SLICES)
            inputs = _padded([weight[part], sigma_x[part], sigma_y[part]], CHUNK_SLICES)
            out[part] = forward_chunk(*inputs, radii, resolution)[: out[part].shape[0]]
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        weight, sigma_x, sigma_y = ctx.saved_tensors
        grad = grad.contiguous()
        grads = [torch.empty_like(weight), torch.empty_like(sigma_x), torch.empty_like(sigma_y)]
        for s in range(0, weight.shape[0], CHUNK_SLICES):
            part = slice(s, s + CHUNK_SLICES)
            n = grads[0][part].shape[0]
            inputs = _padded([weight[part], sigma_x[part], sigma_y[part], grad[part]], CHUNK_SLICES)
            values = backward_chunk(*inputs[:3], inputs[3], ctx.radii, ctx.resolution)
            for out, value in zip(grads, values):
                out[part] = value[:n]
        return grads[0], grads[1], grads[2], None, None
