"""Speed and peak memory of the risk field: the fast path against the dense reference.

    python benchmarks/bench_field.py [--batch 8] [--repeats 5]

Prints, for a batch on the default 80 x 64 grid with 8 slices and sigma drawn in
[0.25, 3] m: time and peak memory of ``sample_grid`` and of querying 64 points per sample,
fast path against ``dense_field`` evaluated in the same float32 precision, and their ratios;
then the forward+backward time of the field plus all five constraints, with the forward pass's
Gaussian profiles kept for backward (a training batch) against recomputing them (larger
batches).

Peak memory is the rise of the process's resident high-water mark (``VmHWM``, reset before
each measurement through ``/proc/self/clear_refs``), so it counts every allocation.
"""

from __future__ import annotations

import argparse
import gc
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
    gaussian,
)
from read_vla.field.targets import rasterize_boxes


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/self/status")


def measure(fn, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` seconds and peak resident-memory rise in MB of ``fn()``."""
    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    base = _status_kb("VmRSS")
    fn()
    peak_mb = (_status_kb("VmHWM") - base) / 1024
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), peak_mb


def row(name: str, fast: tuple[float, float], dense: tuple[float, float]) -> None:
    (tf, mf), (td, md) = fast, dense
    print(
        f"{name:<22} fast {tf * 1e3:9.1f} ms {mf:8.1f} MB | dense {td * 1e3:9.1f} ms {md:8.1f} MB | "
        f"speed-up {td / tf:7.1f}x  memory {md / max(mf, 0.1):6.1f}x less"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--points", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dense-repeats", type=int, default=1)
    args = parser.parse_args()

    torch.manual_seed(0)
    grid = FieldGrid()
    B, T, H, W = args.batch, grid.num_slices, grid.height, grid.width
    shape = (B, T, H, W)
    weight = torch.rand(shape)
    sigma_x = 0.25 + 2.75 * torch.rand(shape)
    sigma_y = 0.25 + 2.75 * torch.rand(shape)
    field = GaussianRiskField(grid, weight, sigma_x, sigma_y)
    points = torch.rand(B, args.points, 2) * torch.tensor([80.0, 64.0]) - torch.tensor([0.0, 32.0])
    index = torch.randint(0, T, (B, args.points))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch {B}, grid {T}x{H}x{W}")
    print(f"cut-off radius {field.radius} rows (truncation bound {field.tolerance:g} of the field maximum)\n")

    with torch.no_grad():
        fast = measure(field.sample_grid, args.repeats)
        dense = measure(
            lambda: dense_field(grid, weight, sigma_x, sigma_y, dtype=torch.float32), args.dense_repeats
        )
        row("sample_grid", fast, dense)
        fast_q = measure(lambda: field.query(points, index), args.repeats)
        dense_q = measure(
            lambda: dense_field(grid, weight, sigma_x, sigma_y, points, index, dtype=torch.float32),
            args.repeats,
        )
        row(f"query {B}x{args.points} points", fast_q, dense_q)
        error = (
            field.sample_grid()[:1].double() - dense_field(grid, weight[:1], sigma_x[:1], sigma_y[:1])
        ).abs()
        print(
            f"\nmax |fast - exact| / max field on sample 0: {float(error.max()) / float(field.sample_grid()[0].max()):.2e}"
        )

    # ---- field + all five constraints, forward and backward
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
    targets = FieldTargets(trajectory, velocity, torch.full((T,), 2.0), non_drivable, occupancy)
    params = [t.clone().requires_grad_() for t in (weight, sigma_x, sigma_y)]

    def step():
        total, _ = field_loss(GaussianRiskField(grid, *params), targets, FieldLossWeights())
        total.backward()

    t_step, m_step = measure(step, args.repeats)
    # Baseline: the backward pass recomputing every chunk's profiles (what larger batches do).
    keep = gaussian._KEEP_PROFILE_BYTES
    gaussian._KEEP_PROFILE_BYTES = 0
    try:
        t_recompute, m_recompute = measure(step, args.repeats)
    finally:
        gaussian._KEEP_PROFILE_BYTES = keep
    target = 0.250
    print(
        f"\nfield + five losses, forward+backward, batch {B}: {t_step * 1e3:.1f} ms, peak {m_step:.1f} MB "
        f"(target {target * 1e3:.0f} ms: {t_step / target:.2f}x of it)"
    )
    print(
        f"  the same with the profiles recomputed in backward: {t_recompute * 1e3:.1f} ms, peak "
        f"{m_recompute:.1f} MB; keeping them is {t_recompute / t_step:.2f}x faster"
    )


if __name__ == "__main__":
    main()
