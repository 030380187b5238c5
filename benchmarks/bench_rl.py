"""Time of one reinforcement (GRPO) step and the share spent scoring, beside a READ (stage 2) step.

    python benchmarks/bench_rl.py [--batch 8] [--group-size 8] [--repeats 5]
    python benchmarks/bench_rl.py --shape-2b [--batch-2b 1] [--repeats-2b 2]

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

``--shape-2b`` also times both steps at the real Qwen3-VL-2B architecture
(``../shared/qwen3_vl_2b_shape.json``, random weights, fp32, LoRA r=16 and the planner settings
of ``qwen3vl_2b_navsim.yaml``, as ``bench_train.py`` builds it) on ``--batch-2b`` scenes, also on
one thread. A plan is one forward of the prompt (prefill only: the planner generates no tokens).
The frozen reference's forward is timed on the policy itself without gradients, which costs the
same as the recipe's copy and spares another 8.8 GB here.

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
    parser.add_argument(
        "--shape-2b", action="store_true", help="also time both steps at the Qwen3-VL-2B shape"
    )
    parser.add_argument("--shape", default=str(ROOT.parent / "shared" / "qwen3_vl_2b_shape.json"))
    parser.add_argument(
        "--batch-2b", type=int, default=1, help="scenes per step at the 2B shape (default: 1)"
    )
    parser.add_argument("--repeats-2b", type=int, default=2, help="timed rounds at the 2B shape (default: 2)")
    return parser.parse_args()


def time_steps(
    model, reference, rows, group_size: int, repeats: int, shape=None
) -> tuple[float, dict, float]:
    """Median seconds of the stage-2 step, of each GRPO part, and of the GRPO step, on ``rows``.

    ``reference`` ``None``: the reference's forward runs on ``model`` without gradients. ``shape``
    (the 2B config): the batches' vision token ids are mapped to its vocabulary.
    """
    import numpy as np
    import torch

    from read_vla.data.collator import ReadVLACollator
    from read_vla.eval.pdm import score_group
    from read_vla.training.rl import GaussianTrajectoryPolicy, group_advantages, policy_loss

    def collate(with_targets: bool) -> dict:
        batch = ReadVLACollator(
            model.processor, model.config.num_risk_tokens, model.config.num_queries, grid=model.config.grid,
            padding_side="right" if with_targets else "left", with_targets=with_targets,
        )(rows)  # fmt: skip
        if shape is not None:
            from bench_train import remap_vision_ids

            batch = remap_vision_ids(batch, model.processor.tokenizer, shape)
        return batch

    train_batch, plan_batch = collate(True), collate(False)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    policy = GaussianTrajectoryPolicy()
    scoring_rows = [{k: v for k, v in row.items() if k != "image"} for row in rows]
    frozen = reference if reference is not None else model

    def stage2() -> None:
        output = model(**train_batch)
        optimizer.zero_grad(set_to_none=True)
        output.loss.backward()
        optimizer.step()

    def grpo() -> dict[str, float]:
        parts, started = {}, time.perf_counter()
        with torch.no_grad():
            old = model(**plan_batch)
            ref = frozen(**plan_batch)
            samples, index = policy.sample(old.proposals.double(), old.scores.double(), group_size)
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
    for _ in range(repeats):
        started = time.perf_counter()
        stage2()
        baseline.append(time.perf_counter() - started)
        rounds.append(grpo())
    parts = {name: stats.median(r[name] for r in rounds) for name in rounds[0]}
    return stats.median(baseline), parts, stats.median(sum(r.values()) for r in rounds)


def print_table(title: str, base: float, parts: dict, total: float) -> None:
    print(title)
    print("\n| step | s per step | vs stage-2 step | share of the GRPO step |")
    print("| --- | ---: | ---: | ---: |")
    print(f"| stage 2 (READ), the baseline | {base:.3f} | 1.00x | |")
    print(f"| GRPO (stage 3) | {total:.3f} | {total / base:.2f}x | 100% |")
    for name, seconds in parts.items():
        print(f"| - {name} | {seconds:.3f} | {seconds / base:.2f}x | {100 * seconds / total:.0f}% |")


def main() -> None:
    args = parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch
    import yaml

    torch.set_num_threads(1)
    from read_vla.data.synthetic import make_scene
    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning
    from read_vla.testing import make_tiny_base

    settings = yaml.safe_load((ROOT / "recipes" / "configs" / "tiny.yaml").read_text())["model"]["config"]
    settings = {k: v for k, v in settings.items() if k in ReadVLAConfig().to_dict()}
    with tempfile.TemporaryDirectory() as tmp:
        model = ReadVLAForPlanning.from_base(make_tiny_base(Path(tmp) / "base"), ReadVLAConfig(**settings))
    reference = copy.deepcopy(model).eval().requires_grad_(False)
    rows = [make_scene(seed) for seed in range(args.batch)]
    base, parts, total = time_steps(model, reference, rows, args.group_size, args.repeats)
    print_table(
        f"tiny preset planner, {args.batch} scenes a step, {args.group_size} samples per scene, one thread",
        base, parts, total,
    )  # fmt: skip
    if args.shape_2b:
        import json
        import sys

        sys.path.insert(0, str(ROOT / "benchmarks"))
        from bench_train import qwen3_vl_2b_planner, statistics_of

        from read_vla.training.config import load_config

        shape_path = Path(args.shape)
        if not shape_path.is_file():
            raise SystemExit(f"bench_rl: no 2B shape file at {shape_path}; pass --shape")
        full = load_config(ROOT / "recipes" / "configs" / "qwen3vl_2b_navsim.yaml").model.config
        full = {k: v for k, v in full.items() if k not in ("backbone_dtype", "gradient_checkpointing")}
        big_rows = [make_scene(seed) for seed in range(max(args.batch_2b, 8))]
        big, _ = qwen3_vl_2b_planner(shape_path, full, statistics_of(big_rows))
        base, parts, total = time_steps(
            big,
            None,
            big_rows[: args.batch_2b],
            args.group_size,
            args.repeats_2b,
            json.loads(shape_path.read_text()),
        )
        print()
        print_table(
            f"Qwen3-VL-2B shape (fp32, LoRA r=16), {args.batch_2b} scene(s) a step, {args.group_size} samples "
            f"per scene, one thread",
            base, parts, total,
        )  # fmt: skip


if __name__ == "__main__":
    main()
