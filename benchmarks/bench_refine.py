"""Batched trajectory refinement: thousands of trajectories at once against one at a time.

    python benchmarks/bench_refine.py [--scenes 8] [--candidates 512] [--steps 100]

Builds ``scenes`` rule-based fields (moving agents near the route, road edges), draws
``candidates`` trajectories per scene that drive through them, and refines all of them in
one batched call (``scenes * candidates`` trajectories of 8 poses). The baseline refines a
sample of the same trajectories one call per trajectory; both use the same ``RefineConfig``,
and since every trajectory is optimised independently the results agree. Prints the time
per trajectory of both, their ratio, and the mean risk before and after.
"""

from __future__ import annotations

import argparse
import time

import torch

from read_vla.field import FieldGrid, rasterize_polygons
from read_vla.field.rule_based import rule_based_field
from read_vla.refine import RefineConfig, refine_trajectories


def make_fields(grid: FieldGrid, scenes: int, agents: int, gen: torch.Generator):
    T = grid.num_slices
    times = grid.slice_times()
    start = torch.stack(
        [
            5.0 + 60.0 * torch.rand(scenes, agents, generator=gen),
            -6.0 + 12.0 * torch.rand(scenes, agents, generator=gen),
        ],
        dim=-1,
    )  # (B, N, 2)
    heading = torch.where(torch.rand(scenes, agents, generator=gen) < 0.5, 0.0, torch.pi)
    speed = 8.0 * torch.rand(scenes, agents, generator=gen)
    velocity = torch.stack([speed * torch.cos(heading), speed * torch.sin(heading)], dim=-1)  # (B, N, 2)
    centres = start[:, None] + velocity[:, None] * times[None, :, None, None]  # (B, T, N, 2)
    boxes = torch.cat(
        [
            centres,
            heading[:, None, :, None].expand(scenes, T, agents, 1),
            torch.full((scenes, T, agents, 1), 4.8),
            torch.full((scenes, T, agents, 1), 2.0),
        ],
        dim=-1,
    )
    road = [[-10.0, -7.5], [90.0, -7.5], [90.0, 7.5], [-10.0, 7.5]]
    non_drivable = (~rasterize_polygons([road], grid))[None].expand(scenes, -1, -1).contiguous()
    return rule_based_field(grid, boxes, velocities=velocity, non_drivable=non_drivable)


def make_trajectories(grid: FieldGrid, scenes: int, candidates: int, gen: torch.Generator) -> torch.Tensor:
    times = grid.slice_times()
    speed = 4.0 + 10.0 * torch.rand(scenes, candidates, 1, generator=gen)
    lateral = -4.0 + 8.0 * torch.rand(scenes, candidates, 1, generator=gen)
    drift = 0.3 * torch.randn(scenes, candidates, 1, generator=gen)
    x = speed * times
    y = lateral * (times / times[-1]) ** 2 + drift * times
    dx = torch.gradient(x, dim=-1)[0]
    dy = torch.gradient(y, dim=-1)[0]
    return torch.stack([x, y, torch.atan2(dy, dx)], dim=-1)  # (B, M, K, 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--candidates", type=int, default=512)
    parser.add_argument("--agents", type=int, default=10)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--baseline-samples", type=int, default=16, help="trajectories refined one at a time")
    args = parser.parse_args()

    gen = torch.Generator().manual_seed(0)
    grid = FieldGrid()
    field = make_fields(grid, args.scenes, args.agents, gen)
    trajectories = make_trajectories(grid, args.scenes, args.candidates, gen)
    config = RefineConfig(steps=args.steps)
    total = args.scenes * args.candidates
    print(f"{args.scenes} scenes x {args.candidates} candidates = {total} trajectories of 8 poses,")
    print(f"{args.steps} steps, query window {2 * field.query_radius + 1}^2 cells\n")

    start = time.perf_counter()
    batched = refine_trajectories(trajectories, field, config)
    n_refined = int(batched.refined.sum())
    t_batched = (time.perf_counter() - start) / max(n_refined, 1)

    # Baseline: the same call, one trajectory at a time, on the trajectories that get refined.
    picks = batched.refined.nonzero()[: args.baseline_samples]
    start = time.perf_counter()
    for b, m in picks.tolist():
        single = refine_trajectories(trajectories[b : b + 1, m], field[b], config)
        assert torch.allclose(single.trajectories[0], batched.trajectories[b, m], atol=1e-4)
    t_single = (time.perf_counter() - start) / max(len(picks), 1)

    refined = batched.refined
    print(f"refined {n_refined} of {total} (initial mean risk above rho = {config.rho})")
    print(
        f"mean risk of refined trajectories: {batched.risk_before[refined].mean():.3f} -> "
        f"{batched.risk_after[refined].mean():.3f}"
    )
    print(
        f"batched {t_batched * 1e3:8.2f} ms per refined trajectory ({t_batched * n_refined:.1f} s in all) | "
        f"one at a time {t_single * 1e3:8.2f} ms per trajectory | speed-up {t_single / t_batched:.1f}x"
    )


if __name__ == "__main__":
    main()
