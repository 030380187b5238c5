"""The exact reference of Eq. (2): every Gaussian summed at every point, no cut-off.

``dense_field`` is what the fast paths of ``gaussian.py`` (grid sampling, point queries) and
``fused.py`` are tested against (``tests/field``) and the like-for-like baseline of
``benchmarks/bench_field.py`` and ``bench_gpu.py`` (in float32). It costs ``H W`` Gaussians
per point: minutes for a whole batch on the 80 x 64 grid, so it is never on a training path.
"""

from __future__ import annotations

import math

import torch

from .gaussian import _MAX_EXPONENT, _check_params
from .grid import FieldGrid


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
