"""Scoring speed of the PDM score against the open-loop scorer, and the expert's PDM score.

    python benchmarks/bench_eval.py [--scenes 1000] [--versions v1,v2] [--num-proc 1]

Builds ``--scenes`` synthetic test scenes (``make_scene`` on the builder's test seeds; the
rendering is not timed), then on the same rows and in the same run times

1. the open-loop scorer (``OpenLoopScorer``: ADE, FDE, collision, off-road) on the expert's
   and the constant-velocity plans: the baseline;
2. ``score_dataset`` (NAVSIM's PDM score: PDM-Closed, LQR + bicycle simulation of the plan,
   the human filter, every sub-score) on the same plans, per version,

and prints scenes per second per process for each (from the process's CPU time, so a busy
machine does not distort it, and from the wall clock), the ratio of the PDM score's rate to
the open-loop scorer's, and the mean score and sub-scores of the expert (a sanity row: the
logged expert should score high) and of constant velocity.

3. a policy's group, the reinforcement stage's reward: ``--group-size`` noisy samples of the
   expert on each of the first ``--group-scenes`` scenes, scored by ``score_group`` (the
   scene prepared once) against the same plans scored one by one (``score_scene``, as many
   scenes would be) and against scoring the scene's expert alone, per version.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=1000, help="synthetic test scenes to score")
    parser.add_argument("--versions", default="v1,v2", help="PDM versions to time, comma-separated")
    parser.add_argument("--num-proc", type=int, default=1, help="processes of the PDM scorer")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the synthetic test split")
    parser.add_argument("--group-size", type=int, default=16, help="samples per scene of the group timing")
    parser.add_argument("--group-scenes", type=int, default=20, help="scenes of the group timing")
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from read_vla.data.builders import scene_seed
    from read_vla.data.synthetic import make_scene
    from read_vla.eval import OpenLoopScorer, baseline_trajectories, scene_from_row, score_dataset

    start = time.perf_counter()
    rows = []
    for index in range(args.scenes):
        row = make_scene(scene_seed(args.seed, "test", index))
        row.pop("image")
        rows.append(row)
    scenes = [scene_from_row(row) for row in rows]
    print(f"built {len(rows)} synthetic test scenes in {time.perf_counter() - start:.1f} s (not timed below)")

    plans = {"expert": np.stack([s.trajectory for s in scenes])}
    plans.update(baseline_trajectories(["constant_velocity"], scenes))

    open_loop = OpenLoopScorer()
    cpu, wall = time.process_time(), time.perf_counter()
    for trajectories in plans.values():
        open_loop(trajectories, scenes)
    count = len(plans) * len(scenes)
    open_loop_rate = count / (time.process_time() - cpu)
    print(
        f"\nopen-loop scorer (baseline): {open_loop_rate:,.0f} scenes/s per process (CPU time), "
        f"{count / (time.perf_counter() - wall):,.0f} wall"
    )

    print("\n| scorer | planner | scenes/s per process (CPU) | wall | vs open loop | score | sub-scores |")
    print("| --- | --- | ---: | ---: | ---: | ---: | --- |")
    for version in args.versions.split(","):
        for name, trajectories in plans.items():
            cpu, wall = time.process_time(), time.perf_counter()
            table = score_dataset(trajectories, rows, version=version, num_proc=args.num_proc, progress=False)
            wall_rate = len(rows) / (time.perf_counter() - wall) / max(1, args.num_proc)
            # With workers the parent's CPU time misses theirs: fall back to the wall clock.
            rate = len(rows) / (time.process_time() - cpu) if args.num_proc == 1 else wall_rate
            means = table.means()
            subs = ", ".join(
                f"{k} {v:.3f}"
                for k, v in means.items()
                if k
                not in (
                    "score",
                    "num_scenes",
                    "num_judged",
                    "multiplicative_metrics_prod",
                    "weighted_metrics",
                )
            )
            label = "PDMS" if version == "v1" else "EPDMS"
            print(
                f"| {label} ({version}) | {name} | {rate:.1f} | {wall_rate:.1f} | {rate / open_loop_rate:.4f} | "
                f"{means['score']:.3f} | {subs} |"
            )

    time_groups(rows, args)


def time_groups(rows, args) -> None:
    """CPU seconds per scene: a group of samples, the same plans one by one, and one plan."""
    from read_vla.eval.pdm import score_group, score_scene

    rng = np.random.default_rng(args.seed)
    scenes = rows[: args.group_scenes]
    groups = [
        np.asarray(row["trajectory"], dtype=np.float64)
        + rng.normal(0.0, [0.5, 0.5, 0.05], size=(args.group_size, 8, 3))
        for row in scenes
    ]
    G = args.group_size
    print(
        f"\n| {G} samples of one scene ({len(scenes)} scenes) | one plan | group | {G} plans one by one "
        "| group / one plan | one by one / group |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for version in args.versions.split(","):
        cpu = time.process_time()
        for row in scenes:
            score_scene(row["trajectory"], row, version)
        one = (time.process_time() - cpu) / len(scenes)
        cpu = time.process_time()
        for row, plans in zip(scenes, groups):
            score_group(plans, row, version)
        group = (time.process_time() - cpu) / len(scenes)
        cpu = time.process_time()
        for row, plans in zip(scenes, groups):
            for plan in plans:
                score_scene(plan, row, version)
        alone = (time.process_time() - cpu) / len(scenes)
        print(
            f"| {version} (CPU ms per scene) | {1000 * one:.1f} | {1000 * group:.1f} | {1000 * alone:.1f} | "
            f"{group / one:.2f}x | {alone / group:.1f}x |"
        )


if __name__ == "__main__":
    main()
