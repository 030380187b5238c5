"""Stage 3, reinforcement fine-tuning: raise a trained planner's PDM score with group-relative
policy optimisation (GRPO).

    accelerate launch recipes/train_rl.py                        # the tiny demo's planner (preset rl_tiny)
    accelerate launch recipes/train_rl.py --set model.base=outputs/tiny/model --set rl.reward=epdms
    accelerate launch recipes/train_rl.py --config ... --resume auto   # continue the newest checkpoint

``model.base`` names a stage-2 planner (``recipes/train_vla.py``'s ``outputs/<preset>/model``).
Each step takes a batch of training scenes and, for each scene, samples ``rl.group_size``
trajectories from a Gaussian around the planner's proposals (``read_vla.training.rl``),
scores every sample with the PDM port (``read_vla.eval.pdm.score_group``: the scene's map,
agents and PDM-Closed reference prepared once for its group), turns each scene's rewards into
group-relative advantages, and takes ``rl.updates_per_batch`` optimiser steps on the clipped
surrogate, anchored to the frozen stage-2 policy by a KL term (``rl.kl_weight``) and/or to the
expert by its L1 (``rl.bc_weight``). The plan ``Planner.plan`` returns stays the policy's mode:
the mean of the best-scored proposal. Under ``outputs/<preset>/`` it writes what the READ
recipe writes (``config.yaml``, ``checkpoints/``, ``model/``, ``eval_results.json``, ``logs/``),
and logs the reward, the advantage spread, the KL and the mean of every sub-score.

A scene the scorer cannot judge (no map) or fails on is named, skipped and counted. A first
batch whose rewards do not vary within any group stops the run with one line: nothing would
be learned from it. SIGTERM or Ctrl-C saves a checkpoint and exits with status 0.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from read_vla.training.config import ConfigError, flatten, load_config
from read_vla.training.rl_config import RLTrainingConfig

RECIPES = Path(__file__).resolve().parent

from train_vla import (  # noqa: E402  (beside this recipe: the accelerator, threads, checkpoints)
    RunHelpers,
    check_launch_device,
    check_resume,
    export_model,
    global_batch_size,
    load_data,
    make_accelerator,
    make_collator,
    refresh_model_card,
    resume_from,
    run_evaluation,
    run_stages,
    save,
    stage_overrides,
    stage_parser,
    start_run,
    stop_agreed,
    table_columns,
    total_steps,
)

DEFAULT_CONFIG = RECIPES / "configs" / "rl_tiny.yaml"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return stage_parser(__doc__, DEFAULT_CONFIG, prefix="rl_").parse_args(argv)


def resolve_config(args: argparse.Namespace) -> RLTrainingConfig:
    """The preset with ``--set`` overrides and ``--output-dir`` applied, validated."""
    return load_config(args.config, stage_overrides(args), schema=RLTrainingConfig)


def check_run(args: argparse.Namespace) -> RLTrainingConfig:
    """The resolved configuration, once its planner, data and output folder are usable."""
    check_launch_device()
    config = resolve_config(args)
    base = Path(config.model.base)
    if not (base / "config.json").is_file():
        raise ConfigError(
            f"model.base {base}: no planner checkpoint there (no config.json); train one first "
            "(accelerate launch recipes/train_vla.py) and name its model/ folder"
        )
    if not Path(config.data.path).is_dir():
        raise ConfigError(
            f"data.path {config.data.path}: no dataset there; build it (data_prep/) or set data.path"
        )
    check_resume(config, args.resume)
    return config


# ---------------------------------------------------------------------------- rewards
def _score_groups(items):
    """``[(token, row, plans (G, 8, 3))]`` -> ``[(token, results or None, error or None)]``."""
    from read_vla.eval.pdm import score_group

    version, items = items
    out = []
    for token, row, plans in items:
        try:
            out.append((token, score_group(plans, row, version), None))
        except Exception as error:  # one scene's failure must not end the run: named, skipped, counted
            out.append((token, None, f"{type(error).__name__}: {str(error).splitlines()[0]}"))
    return out


class GroupScorer:
    """Scores each scene's group of samples, in the training process or in a worker pool."""

    def __init__(self, version: str, num_proc: int) -> None:
        self.version = version
        self.pool = None
        if num_proc > 1:
            import multiprocessing

            from read_vla.workers import start_pool

            self.pool = start_pool(multiprocessing.get_context("spawn"), num_proc)
            self.num_proc = num_proc

    def __call__(self, rows: list[dict], plans: np.ndarray) -> list[tuple]:
        items = [
            (str(row["token"]), {k: v for k, v in row.items() if k != "image"}, p)
            for row, p in zip(rows, plans)
        ]
        if self.pool is None:
            return _score_groups((self.version, items))
        chunks = [(self.version, items[i :: self.num_proc]) for i in range(self.num_proc)]
        results = self.pool.map(_score_groups, chunks)
        by_token = {token: (token, r, e) for chunk in results for token, r, e in chunk}
        return [by_token[item[0]] for item in items]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool.join()


def rewards_of(results, config: RLTrainingConfig, log) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(B, G)`` rewards, ``(B,)`` which scenes count, and every sub-score's mean over them."""
    G = config.rl.group_size
    rewards = np.zeros((len(results), G))
    keep = np.zeros(len(results), dtype=bool)
    sums: dict[str, list[float]] = {}
    for b, (token, groups, error) in enumerate(results):
        if error is not None:
            log(f"warning: scene {token!r}: the scorer failed ({error}); skipped")
            continue
        if any(np.isnan(g["score"]) for g in groups):
            continue  # not judged (no map): nothing to learn from
        keep[b] = True
        rewards[b] = [config.rl.reward_of(g) for g in groups]
        for g in groups:
            for key, value in g.items():
                sums.setdefault(key, []).append(value)
    means = {key: float(np.nanmean(values)) for key, values in sums.items()}
    return rewards, keep, means


# ---------------------------------------------------------------------------- the run
@dataclass
class RLRun(RunHelpers):
    config: RLTrainingConfig
    accelerator: object
    model: object
    reference: object  # the frozen stage-2 policy (None without a KL anchor)
    optimizer: object
    scheduler: object
    collator: object
    train_set: object
    test_set: object
    statistics: object
    scorer: object
    policy: object
    steps_total: int
    step: int = 0
    samples: int = 0
    skipped: int = 0
    written: set = field(default_factory=set)


def _make_accelerator(config: RLTrainingConfig):
    """The READ stage's accelerator, whose DDP allows parameters the step leaves unused (the score
    head of a one-proposal planner, whose categorical is certain)."""
    from accelerate.utils import DistributedDataParallelKwargs

    accelerator = make_accelerator(config)
    if accelerator.num_processes > 1:
        accelerator.ddp_handler = DistributedDataParallelKwargs(find_unused_parameters=True)
    return accelerator


def _freeze_the_field(model) -> None:
    """The reward trains the plan, not the field: the decoder keeps its stage-2 weights, except
    the coarse map a head that reads it (``head_reads_cells``) plans from."""
    if not hasattr(model, "field_decoder"):
        return
    model.field_decoder.requires_grad_(False)
    if model.config.head_reads_cells:
        for parameter in model.field_decoder.coarse_parameters():
            parameter.requires_grad_(True)


def setup(config: RLTrainingConfig, args: argparse.Namespace) -> RLRun:
    from accelerate.utils import set_seed

    from read_vla.model import ReadVLAForPlanning
    from read_vla.training.checkpoint import find_resume_checkpoint
    from read_vla.training.optim import make_optimizer, make_scheduler
    from read_vla.training.rl import GaussianTrajectoryPolicy

    accelerator = _make_accelerator(config)
    log = accelerator.print
    output_dir = start_run(config, args, accelerator)
    train_set, _, test_set, statistics = load_data(config)
    set_seed(config.seed)
    model = ReadVLAForPlanning.from_pretrained(config.model.base, is_trainable=True)
    _freeze_the_field(model)
    if config.rl.train == "head":  # the backbone and the placeholder rows keep their stage-2 weights
        for name, parameter in model.named_parameters():
            parameter.requires_grad_(name.startswith("trajectory_head."))
    reference = None
    if config.rl.kl_weight > 0:
        reference = copy.deepcopy(model).eval().requires_grad_(False).to(accelerator.device)
    collator = make_collator(config, model, with_targets=False, padding_side="left")
    optimizer, _ = make_optimizer(model, config.optim)
    steps_total = total_steps(config, len(train_set), global_batch_size(config, accelerator))
    scheduler = make_scheduler(optimizer, config.schedule, steps_total)
    model, optimizer = accelerator.prepare(model, optimizer)
    rl = config.rl
    policy = GaussianTrajectoryPolicy(rl.sigma_xy, rl.sigma_heading, rl.sample_proposal, rl.increments)
    log(
        f"GRPO on {len(train_set)} training scenes: {config.train.per_device_batch_size} scenes x {rl.group_size} "
        f"samples a step, reward {rl.reward} (PDM {rl.version}), {steps_total} steps from {config.model.base}"
    )
    run = RLRun(
        config, accelerator, model, reference, optimizer, scheduler, collator, train_set, test_set,
        statistics, GroupScorer(rl.version, rl.score_num_proc), policy, steps_total,
    )  # fmt: skip
    if args.resume is not None:
        checkpoints = output_dir / "checkpoints"
        path = find_resume_checkpoint(checkpoints, log) if args.resume == "auto" else Path(args.resume)
        if path is not None:
            run.step, run.samples = resume_from(path, config, model, optimizer, scheduler, accelerator)
    if config.logging.trackers:
        accelerator.init_trackers(config.logging.project, config=flatten(config.to_dict()))
    return run


def _batch_rows(run: RLRun) -> list[dict]:
    """The next scenes of this process, in a seeded order that a resume continues (``run.samples``)."""
    config, accelerator = run.config, run.accelerator
    per_device = config.train.per_device_batch_size
    N = len(run.train_set)
    start = run.samples + accelerator.process_index * per_device
    indices = []
    for position in range(start, start + per_device):
        epoch, offset = divmod(position, N)
        order = np.random.default_rng(config.seed + epoch).permutation(N)
        indices.append(int(order[offset]))
    return [run.train_set[i] for i in indices]


def _mean_risk(field, trajectories: torch.Tensor) -> torch.Tensor:
    """``(B, G)`` mean risk along each sample (pose ``k`` at slice ``k``) on the model's field."""
    from read_vla.refine import trajectory_risk

    return trajectory_risk(field, trajectories[..., :2].float()).mean(-1)


def _sample(run: RLRun, proposals: torch.Tensor, scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each scene's group, drawn from a generator seeded by the run's seed and the scene's place in
    the stream: the same samples whatever the number of processes, and again after a resume."""
    per_device = run.config.train.per_device_batch_size
    first = run.samples + run.accelerator.process_index * per_device
    drawn = []
    for b in range(proposals.shape[0]):
        generator = torch.Generator(device=proposals.device)
        generator.manual_seed(run.config.seed * 1_000_003 + first + b)
        drawn.append(
            run.policy.sample(proposals[b : b + 1], scores[b : b + 1], run.config.rl.group_size, generator)
        )
    return torch.cat([d[0] for d in drawn]), torch.cat([d[1] for d in drawn])


def grpo_step(run: RLRun, rows: list[dict]) -> dict[str, float] | None:
    """Sample, score, and update on one batch; the logged values, or None when no scene counted."""
    from read_vla.training.rl import bc_loss, group_advantages, policy_loss
    from read_vla.training.runtime import to_device

    config, accelerator, policy, rl = run.config, run.accelerator, run.policy, run.config.rl
    batch = to_device(run.collator(rows), accelerator.device)
    with torch.no_grad():
        old = run.model(**batch)
        samples, index = _sample(run, old.proposals.double(), old.scores.double())
        old_log_prob = policy.log_prob(old.proposals.double(), old.scores.double(), samples, index)
        reference = run.reference(**batch) if run.reference is not None else None
    started = time.perf_counter()
    results = run.scorer(rows, samples.cpu().numpy())
    score_seconds = time.perf_counter() - started
    rewards, keep, means = rewards_of(results, config, run.log)
    run.skipped += int((~keep).sum())
    rewards = torch.as_tensor(rewards, device=samples.device)
    if rl.risk_weight > 0 and old.field is not None:
        rewards = rewards - rl.risk_weight * _mean_risk(old.field, samples).double()
    keep = torch.as_tensor(keep, device=samples.device)
    if not keep.any():
        return None
    advantages = group_advantages(rewards[keep])
    varying = int((advantages.abs().sum(-1) > 0).sum())
    if run.step == 0 and varying == 0:
        raise ConfigError(
            f"the reward ({rl.reward}) does not vary across any group of the first batch: every sample of a scene "
            f"scores alike; raise rl.sigma_xy (now {rl.sigma_xy}) or choose a reward that depends on the plan"
        )
    experts = None
    if rl.bc_weight > 0:
        experts = torch.stack(
            [torch.as_tensor(np.asarray(r["trajectory"]), dtype=torch.float32) for r in rows]
        )
        experts = experts.to(samples.device)
    stats: dict[str, float] = {}
    for _ in range(rl.updates_per_batch):
        output = run.model(**batch)
        log_prob = policy.log_prob(output.proposals.double(), output.scores.double(), samples, index)
        kl = None
        if reference is not None:
            kl = policy.kl(
                output.proposals.double(),
                output.scores.double(),
                reference.proposals.double(),
                reference.scores.double(),
            )[keep]
        loss, stats = policy_loss(log_prob[keep], old_log_prob[keep], advantages, rl.clip, kl, rl.kl_weight)
        if rl.bc_weight > 0:
            loss = loss + rl.bc_weight * bc_loss(output.trajectory.float(), experts)
        run.optimizer.zero_grad(set_to_none=True)
        accelerator.backward(loss)
        if config.optim.max_grad_norm > 0:
            accelerator.clip_grad_norm_(run.model.parameters(), config.optim.max_grad_norm)
        run.optimizer.step()
    stats.update(
        {
            "reward": float(rewards[keep].mean()),
            "reward_spread": float(rewards[keep].std(dim=1, unbiased=False).mean()),
            "advantage_abs": float(advantages.abs().mean()),
            "varying_groups": float(varying),
            "score_seconds": score_seconds,
            **{
                f"subscore/{k}": v
                for k, v in means.items()
                if k not in ("multiplicative_metrics_prod", "weighted_metrics")
            },
        }
    )
    return stats


def train(run: RLRun) -> bool:
    """GRPO steps to ``steps_total``, logging and checkpointing; ``True`` when stopped early."""
    from tqdm.auto import tqdm

    from read_vla.training.runtime import MeanMeter
    from read_vla.training.signals import StopRequest

    config, accelerator = run.config, run.accelerator
    meter, run_steps, stopped = MeanMeter(), 0, False
    progress = tqdm(
        total=run.steps_total, initial=run.step, disable=not accelerator.is_local_main_process, desc="rl"
    )
    run.model.train()
    with StopRequest(run.log) as stop:
        while run.step < run.steps_total:
            started = time.perf_counter()
            stats = grpo_step(run, _batch_rows(run))
            run.scheduler.step()
            run.step, run_steps = run.step + 1, run_steps + 1
            run.samples += global_batch_size(config, accelerator)
            if stats is not None:
                meter.add({f"rl/{k}": v for k, v in stats.items()})
            meter.add({"time/step_s": time.perf_counter() - started})
            progress.update(1)
            if stats is not None:
                progress.set_postfix(reward=f"{stats['reward']:.3f}")
            if run.step % config.train.log_every_steps == 0 or run.step == run.steps_total:
                values = meter.means(accelerator)
                accelerator.log(values, step=run.step)
                shown = ("rl/reward", "rl/reward_spread", "rl/kl", "rl/clipped_fraction", "time/step_s")
                run.log(
                    f"step {run.step}/{run.steps_total} "
                    + " ".join(f"{k.split('/')[-1]}={values[k]:.4f}" for k in shown if k in values)
                )
            stop_now = stop_agreed(run, stop.requested or run_steps == config.train.exit_after_steps)
            every = config.checkpoint.every_steps
            if stop_now or run.step == run.steps_total or (every and run.step % every == 0):
                save(
                    config,
                    run.model,
                    run.optimizer,
                    run.scheduler,
                    accelerator,
                    run.step,
                    run.samples,
                    run.steps_total,
                    run.written,
                )
            if stop_now and run.step < run.steps_total:
                stopped = True
                break
    progress.close()
    run.scorer.close()
    if run.skipped:
        run.log(f"{run.skipped} scene(s) skipped: not judged by the PDM scorer or failed (named above)")
    return stopped


def finish(run: RLRun) -> None:
    """Export the fine-tuned planner and score it on the test split (eval_results.json)."""
    from read_vla.eval import format_table, write_eval_results
    from read_vla.model import ReadVLAForPlanning

    config, accelerator, model, output_dir = run.config, run.accelerator, run.model, run.output_dir
    if config.checkpoint.export_final:
        export_model(
            model,
            accelerator,
            output_dir / "model",
            lambda: ReadVLAForPlanning.from_pretrained(config.model.base),
        )
    if run.test_set is None or not config.eval.final:
        return
    model.eval()
    results = run_evaluation(
        model, run.test_set, config.eval.test_scenes, run.collator, accelerator, config
    ).results()
    if accelerator.is_main_process:
        path = write_eval_results(
            results,
            output_dir / "eval_results.json",
            split=config.data.test_split,
            step=run.step,
            start=str(config.model.base),
        )
        run.log(
            f"test split ({results['num_scenes']} scenes), written to {path}:\n{format_table(results, table_columns(config))}"
        )
        if config.checkpoint.export_final:
            refresh_model_card(accelerator.unwrap_model(model), output_dir / "model")


def main(argv: list[str] | None = None) -> int:
    try:
        return run_stages("train_rl", parse_args(argv), check_run, setup, train, finish)
    except ConfigError as error:  # found once the run has started (a reward that cannot teach)
        print(f"train_rl: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
