"""Time of one reinforcement (GRPO) step and the share spent scoring, beside a READ (stage 2) step.

    python benchmarks/bench_rl.py [--batch 8] [--group-size 8] [--repeats 5]

On the tiny preset's planner (``recipes/configs/tiny.yaml``'s model settings, a tiny random
Qwen3-VL) and ``--batch`` synthetic scenes, in one process on one thread, times the median of
``--repeats`` rounds (after a warm-up) of:

1. the stage-2 step (the baseline): forward with the field's targets, backward, AdamW;
2. the GRPO step as ``recipes/train_rl.py`` takes it, by part:
   - ``sample``: the policy's forward without gradients, the frozen reference's forward, and
     ``--group-size`` samples per scene (``read_vla.training.rl``);
   - ``score``: every scene's group scored by the PDM port (``read_vla.eval.pdm.score_group``);
   - ``update``: ``rl.updates_per_batch`` (2) forward + backward + AdamW steps on the clipped
     surrogate with the KL anchor.

Prints seconds per step, the GRPO step's ratio to the stage-2 step, and scoring's share.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics as stats
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8, help="scenes per step (default: 8, the presets')")
    parser.add_argument("--group-size", type=int, default=8, help="samples per scene (default: 8)")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds after one warm-up (default: 5)")
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np
    import torch
    import yaml

    torch.set_num_threads(1)
    from read_vla.data.collator import ReadVLACollator
    from read_vla.data.synthetic import make_scene
    from read_vla.eval.pdm import score_group
    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning
    from read_vla.testing import make_tiny_base
    from read_vla.training.rl import GaussianTrajectoryPolicy, group_advantages, policy_loss

    settings = yaml.safe_load((ROOT / "recipes" / "configs" / "tiny.yaml").read_text())["model"]["config"]
    settings = {k: v for k, v in settings.items() if k in ReadVLAConfig().to_dict()}
    with tempfile.TemporaryDirectory() as tmp:
        model = ReadVLAForPlanning.from_base(make_tiny_base(Path(tmp) / "base"), ReadVLAConfig(**settings))
    reference = copy.deepcopy(model).eval().requires_grad_(False)
    rows = [make_scene(seed) for seed in range(args.batch)]

    def collator(with_targets: bool) -> ReadVLACollator:
        return ReadVLACollator(
            model.processor, model.config.num_risk_tokens, model.config.num_queries, grid=model.config.grid,
            padding_side="right" if with_targets else "left", with_targets=with_targets,
        )  # fmt: skip

    train_batch, plan_batch = collator(True)(rows), collator(False)(rows)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    policy = GaussianTrajectoryPolicy()
    scoring_rows = [{k: v for k, v in row.items() if k != "image"} for row in rows]

    def stage2() -> None:
        output = model(**train_batch)
        optimizer.zero_grad(set_to_none=True)
        output.loss.backward()
        optimizer.step()

    def grpo() -> dict[str, float]:
        parts, started = {}, time.perf_counter()
        with torch.no_grad():
            old = model(**plan_batch)
            ref = reference(**plan_batch)
            samples, index = policy.sample(old.proposals.double(), old.scores.double(), args.group_size)
            old_log_prob = policy.log_prob(old.proposals.double(), old.scores.double(), samples, index)
        parts["sample"] = time.perf_counter() - started
        started = time.perf_counter()
        plans = samples.numpy()
        rewards = np.array([[g["score"] for g in score_group(p, row)] for p, row in zip(plans, scoring_rows)])
        parts["score"] = time.perf_counter() - started
        started = time.perf_counter()
        advantages = group_advantages(torch.as_tensor(rewards))
        for _ in range(2):
            output = model(**plan_batch)
            log_prob = policy.log_prob(output.proposals.double(), output.scores.double(), samples, index)
            kl = policy.kl(
                output.proposals.double(), output.scores.double(), ref.proposals.double(), ref.scores.double()
            )
            loss, _ = policy_loss(log_prob, old_log_prob, advantages, kl=kl, kl_weight=0.05)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        parts["update"] = time.perf_counter() - started
        return parts

    model.train()
    stage2(), grpo()  # warm-up
    baseline, rounds = [], []
    for _ in range(args.repeats):
        started = time.perf_counter()
        stage2()
        baseline.append(time.perf_counter() - started)
        rounds.append(grpo())
    base = stats.median(baseline)
    parts = {name: stats.median(r[name] for r in rounds) for name in rounds[0]}
    total = stats.median(sum(r.values()) for r in rounds)
    print(f"tiny preset planner, {args.batch} scenes a step, {args.group_size} samples per scene, one thread")
    print("\n| step | s per step | vs stage-2 step | share of the GRPO step |")
    print("| --- | ---: | ---: | ---: |")
    print(f"| stage 2 (READ), the baseline | {base:.3f} | 1.00x | |")
    print(f"| GRPO (stage 3) | {total:.3f} | {total / base:.2f}x | 100% |")
    for name, seconds in parts.items():
        print(f"| - {name} | {seconds:.3f} | {seconds / base:.2f}x | {100 * seconds / total:.0f}% |")


if __name__ == "__main__":
    main()
