"""Train a READ VLA planner with Accelerate, from a laptop demo to many GPUs.

    accelerate launch recipes/train_vla.py                      # the tiny CPU demo (preset tiny)
    accelerate launch recipes/train_vla.py --config recipes/configs/debug.yaml --set train.max_steps=4
    accelerate launch --config_file recipes/accelerate/multi_gpu.yaml recipes/train_vla.py \\
        --config recipes/configs/qwen3vl_2b_navsim.yaml --set data.path=/data/navsim_scenes
    accelerate launch recipes/train_vla.py --config ... --resume auto   # continue the newest checkpoint

Without arguments (the tiny preset) it builds (or reuses) a small synthetic dataset and a tiny
random Qwen3-VL, trains, evaluates on held-out scenes against the constant-velocity baseline
and writes, under ``outputs/<preset>/``:

    config.yaml            the resolved configuration
    checkpoints/step-*/    resumable checkpoints (see read_vla.training.checkpoint)
    model/                 the final planner (ReadVLAForPlanning.save_pretrained; read-vla infer --model)
    eval_results.json      one entry per planner: ADE, FDE, collision and off-road rates
    logs/                  TensorBoard (and W&B when asked for) scalars

Only presets that opt in build missing inputs (``data.build_synthetic``,
``model.build_tiny_base``: the debug and tiny presets); for any other, a missing dataset or
local backbone stops the run with one line naming the key (``train_inputs.py``).

SIGTERM or Ctrl-C finishes the current step, saves a checkpoint and exits with status 0;
``--resume auto`` then continues exactly where it stopped.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from train_inputs import ensure_inputs, preflight, read_vla_config  # beside this recipe

from read_vla.training.config import ConfigError, TrainingConfig, flatten, load_config
from read_vla.training.runtime import check_launch_device, global_batch_size, is_sharded

RECIPES = Path(__file__).resolve().parent

DEFAULT_CONFIG = RECIPES / "configs" / "tiny.yaml"


# ---------------------------------------------------------------------------- command line
def stage_parser(
    doc: str, default_config: Path, prefix: str = "", exclude_prefix=None
) -> argparse.ArgumentParser:
    """Every stage's command line: ``--config`` (its presets listed in ``--help``), ``--output-dir``,
    ``--resume`` and ``--set`` (the stage's presets are those whose name starts with ``prefix``)."""
    from read_vla.training.config import preset_summaries

    parser = argparse.ArgumentParser(
        description=doc.splitlines()[0],
        formatter_class=argparse.RawTextHelpFormatter,
        epilog="presets (--config recipes/configs/NAME.yaml):\n"
        + preset_summaries(RECIPES / "configs", prefix=prefix, exclude_prefix=exclude_prefix),
    )
    parser.add_argument(
        "--config", default=str(default_config), help=f"preset (YAML); default: {Path(default_config).stem}"
    )
    parser.add_argument("--output-dir", help="where everything is written (default: outputs/<preset>)")
    parser.add_argument(
        "--resume", help="'auto' (newest complete checkpoint of --output-dir) or a checkpoint folder"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (dotted key; repeat)",
    )
    return parser


def stage_overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` items, then ``--output-dir`` as ``output_dir=...``."""
    return list(args.set) + ([f"output_dir={args.output_dir}"] if args.output_dir else [])


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return stage_parser(__doc__, DEFAULT_CONFIG, exclude_prefix=("qa_", "rl_")).parse_args(argv)


def resolve_config(args: argparse.Namespace) -> TrainingConfig:
    overrides = stage_overrides(args)
    return load_config(args.config, overrides)


def present_splits(config: TrainingConfig) -> list[str] | None:
    """The splits the dataset holds (or a synthetic build will hold); ``None`` when unknown."""
    import json

    path = Path(config.data.path)
    if path.exists() and not path.is_dir():
        raise ConfigError(
            f"data.path {path} is a file; give the dataset folder a data_prep builder wrote "
            "(or, with data.build_synthetic, a new folder to build into)"
        )
    if not path.exists():
        if not config.data.build_synthetic:
            return None
        from read_vla.data.builders import split_sizes

        sizes = split_sizes(config.data.num_scenes, config.data.val_fraction, config.data.test_fraction)
        return [name for name, count in sizes.items() if count]
    if (path / "dataset_dict.json").is_file():
        try:
            return list(json.loads((path / "dataset_dict.json").read_text()).get("splits", []))
        except (OSError, ValueError):
            return None
    if (path / "state.json").is_file():
        return ["train"]
    return sorted(p.name for p in path.iterdir() if p.is_dir() and any(p.glob("*.parquet"))) or None


def fit_evaluation_to_splits(config: TrainingConfig, log=print) -> None:
    """Evaluate on the splits that exist: a missing test split falls back to validation (one line
    says so), and an evaluation with no split to run on is skipped with one line.

    Only the standard split names fall back; a custom name that is missing stays an error.
    """
    present = present_splits(config)
    if present is None:
        return
    data, evaluation = config.data, config.eval
    where = config.data.path
    if evaluation.final and data.test_split not in present and data.test_split == "test":
        if "validation" in present:
            log(f"note: {where} has no 'test' split; the final evaluation runs on 'validation' instead")
            data.test_split = "validation"
        else:
            log(
                f"note: {where} has no 'test' or 'validation' split (it has {', '.join(present)}); skipping "
                "the final evaluation (rebuild with --test-fraction above 0 to get one)"
            )
            evaluation.final = False
    if evaluation.every_steps > 0 and data.eval_split not in present and data.eval_split == "validation":
        log(f"note: {where} has no 'validation' split; skipping the periodic evaluation")
        evaluation.every_steps = 0


# ---------------------------------------------------------------------------- setup
def make_accelerator(config: TrainingConfig):
    from accelerate import Accelerator
    from accelerate.utils import GradientAccumulationPlugin, ProjectConfiguration

    output_dir = config.resolved_output_dir
    return Accelerator(
        mixed_precision=config.train.mixed_precision,
        gradient_accumulation_plugin=GradientAccumulationPlugin(
            num_steps=config.train.gradient_accumulation_steps, sync_with_dataloader=False
        ),
        log_with=config.logging.trackers or None,
        project_config=ProjectConfiguration(
            project_dir=str(output_dir), logging_dir=str(output_dir / "logs")
        ),
    )


def set_cpu_threads(requested: int, accelerator, keep_freed_memory: bool = False) -> int | None:
    """Set torch's intra-op threads on CPU (``train.cpu_threads``) and, asked, let the C library
    keep freed memory for reuse (``train.cpu_keep_freed_memory``); the count, or None on GPU."""
    if accelerator.device.type != "cpu":
        return None
    if keep_freed_memory:
        from read_vla.training.runtime import keep_freed_memory as keep

        keep()
    if requested == 0:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        local = int(os.environ.get("LOCAL_WORLD_SIZE", accelerator.num_processes))
        requested = max(1, cores // max(1, local))
    torch.set_num_threads(requested)
    return requested


def load_data(config: TrainingConfig):
    """``(train, validation, test, statistics)``; validation/test are ``None`` when unused."""
    from read_vla.data.io import load_scenes

    splits, statistics = load_scenes(config.data.path)

    def split(name: str, needed: bool):
        return splits[name] if needed else None

    train = splits[config.data.train_split]
    validation = split(config.data.eval_split, config.eval.every_steps > 0)
    test = split(config.data.test_split, config.eval.final)
    return train, validation, test, statistics


def build_model(config: TrainingConfig, statistics):
    from read_vla.model import ReadVLAForPlanning

    model_config = read_vla_config(config)
    stats = {**statistics.to_dict(), **statistics.tensors()}
    planner = ReadVLAForPlanning.from_base(
        model_config.base_model_name_or_path, model_config, statistics=stats
    )
    if config.data.min_pixels is not None or config.data.max_pixels is not None:
        # The image budget the model trains on is part of the model: written into the processor
        # saved with it, so Planner and `read-vla infer` resize images as training did.
        processor = planner.processor.image_processor
        processor.size = {
            "shortest_edge": config.data.min_pixels or processor.size["shortest_edge"],
            "longest_edge": config.data.max_pixels or processor.size["longest_edge"],
        }
    return planner


def make_collator(config: TrainingConfig, model, with_targets: bool, padding_side: str):
    from read_vla.data.collator import ReadVLACollator

    return ReadVLACollator(
        model.processor,
        model.config.num_risk_tokens,
        model.config.num_queries,
        grid=model.config.grid,
        min_pixels=config.data.min_pixels,  # None: the processor's own budget
        max_pixels=config.data.max_pixels,
        padding_side=padding_side,
        with_targets=with_targets,
        # the rule-based control (field_weight_dense > 0) regresses the rule-based field
        rule_based_target=with_targets and model.config.field_weight_dense > 0,
    )


def make_train_loader(config: TrainingConfig, dataset, collator, accelerator, start_sample: int):
    from torch.utils.data import DataLoader

    from read_vla.training.sampling import StreamBatchSampler

    sampler = StreamBatchSampler(
        len(dataset),
        config.train.per_device_batch_size,
        accelerator.num_processes,
        accelerator.process_index,
        seed=config.seed,
        start_sample=start_sample,
    )
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collator,
        num_workers=config.data.num_workers,
        persistent_workers=config.data.num_workers > 0,
        # A private generator: creating the iterator must not draw from the global RNG that
        # dropout uses, or a resumed run would see different dropout masks.
        generator=torch.Generator().manual_seed(config.seed),
    )


def total_steps(config: TrainingConfig, num_train: int, global_batch: int) -> int:
    if config.train.max_steps is not None:
        return config.train.max_steps
    return max(1, math.ceil(config.train.epochs * num_train / global_batch))


# ---------------------------------------------------------------------------- one optimizer step
def train_step(
    model, micro_batches, optimizer, accelerator, max_grad_norm: float
) -> tuple[dict, float | None]:
    """Forward and backward over the micro-batches of one optimizer step, then update.

    Args:
        micro_batches: ``gradient_accumulation_steps`` batches already on the device.

    Returns:
        ``(losses, grad_norm)``: every loss part averaged over the micro-batches of this
        process, and the gradient norm before clipping (``None`` without clipping).
    """
    losses: dict[str, float] = {}
    grad_norm = None
    for batch in micro_batches:
        with accelerator.accumulate(model):
            output = model(**batch)
            accelerator.backward(output.loss)  # scaled by 1 / accumulation steps inside
            if accelerator.sync_gradients and max_grad_norm > 0:
                # Returns None under DeepSpeed, which clips by its own gradient_clipping setting.
                norm = accelerator.clip_grad_norm_(model.parameters(), max_norm=max_grad_norm)
                grad_norm = None if norm is None else float(norm)
            optimizer.step()  # skipped by Accelerate until the last micro-batch
            optimizer.zero_grad(set_to_none=True)
        for name, value in {"loss": output.loss.detach(), **output.loss_dict}.items():
            losses[name] = losses.get(name, 0.0) + float(value) / len(micro_batches)
    return losses, grad_norm


# ---------------------------------------------------------------------------- evaluation
def planning_model(model, collator, accelerator):
    """``read_vla.eval.PlanningModel`` of the model being trained: the module DDP wraps is called
    (its wrapper would sync buffers on every call), FSDP/DeepSpeed's wrapper itself."""
    from read_vla.eval import PlanningModel

    plain = accelerator.unwrap_model(model)
    return PlanningModel(model if is_sharded(accelerator) else plain, collator, accelerator.device, plain)


def run_evaluation(model, dataset, limit, collator, accelerator, config: TrainingConfig):
    """Score the model and the baselines on the first ``limit`` scenes of ``dataset``: a
    ``ScoreReport`` without a headline score (open-loop, per command, and the PDM score when
    ``eval.pdm``); every process plans its share of the rows."""
    from read_vla.eval import OpenLoopScorer, PDMScorer, RowShard, evaluate_checkpoint
    from read_vla.eval.command_following import CommandScorer
    from read_vla.training.runtime import gather_rows, shard_rows

    total = len(dataset) if limit is None else min(limit, len(dataset))
    mine = shard_rows(total, accelerator.num_processes, accelerator.process_index)
    scorers = [OpenLoopScorer(), CommandScorer()]
    if config.eval.pdm:
        scorers.append(PDMScorer(version=config.eval.pdm_version, num_proc=config.eval.pdm_num_proc))
    return evaluate_checkpoint(
        planning_model(model, collator, accelerator),
        dataset,
        limit=total,
        baselines=[*config.eval.baselines, "expert"],
        version=None,
        scorers=scorers,
        batch_size=config.eval.batch_size,
        shard=RowShard(mine, lambda plans, count: gather_rows(accelerator, plans, count)),
    )


def table_columns(config: TrainingConfig) -> tuple[str, ...]:
    """Columns of the logged evaluation tables: the PDM score first when it is computed."""
    open_loop = ("ade", "fde", "collision_rate", "offroad_rate")
    if not config.eval.pdm:
        return open_loop
    return ("pdms" if config.eval.pdm_version == "v1" else "epdms", *open_loop)


def run_input_checks(model, dataset, target_collator, accelerator, config: TrainingConfig) -> dict:
    """``read_vla.eval.input_checks`` on the first test rows (``eval.input_check_scenes``).

    Every process computes the same numbers (a sharded model needs them all in each forward).
    """
    from read_vla.eval.input_checks import input_checks

    limit = config.eval.input_check_scenes or config.eval.test_scenes
    total = len(dataset) if limit is None else min(limit, len(dataset))
    return input_checks(
        planning_model(model, target_collator, accelerator),
        [dataset[i] for i in range(total)],
        batch_size=config.eval.batch_size,
        border=config.eval.field_border,
        seed=config.seed,
    )


# ---------------------------------------------------------------------------- checkpoints
def checkpoint_payload(
    config, model, optimizer, scheduler, accelerator, step: int, samples: int, steps_total: int
):
    from read_vla.training.checkpoint import CheckpointPayload, trainable_state_dict
    from read_vla.training.serialization import rng_state

    sharded = is_sharded(accelerator)
    trainer_state = {
        "step": step,
        "samples_seen": samples,
        "total_steps": steps_total,
        "world_size": accelerator.num_processes,
        "per_device_batch_size": config.train.per_device_batch_size,
        "gradient_accumulation_steps": config.train.gradient_accumulation_steps,
        "global_batch_size": global_batch_size(config, accelerator),
    }
    return CheckpointPayload(
        model_state=None if sharded else trainable_state_dict(accelerator.unwrap_model(model)),
        optimizer_state=None if sharded else optimizer.state_dict(),
        scheduler_state=scheduler.state_dict(),
        trainer_state=trainer_state,
        config_yaml=config.to_yaml(),
        rng_state=rng_state(),
    )


def save(config, model, optimizer, scheduler, accelerator, step, samples, steps_total, written=None) -> Path:
    from read_vla.training.checkpoint import save_checkpoint

    payload = checkpoint_payload(config, model, optimizer, scheduler, accelerator, step, samples, steps_total)
    writer = (lambda folder: accelerator.save_state(str(folder))) if is_sharded(accelerator) else None
    folder = save_checkpoint(
        config.resolved_output_dir / "checkpoints",
        step,
        payload,
        accelerator,
        config.checkpoint.keep_last,
        writer,
        written=written,
        log=accelerator.print,
    )
    accelerator.print(f"saved checkpoint {folder}")
    return folder


def resume_from(path, config, model, optimizer, scheduler, accelerator) -> tuple[int, int]:
    """Restore everything from a checkpoint; returns ``(step, samples_seen)``."""
    import yaml

    from read_vla.training.checkpoint import load_checkpoint, load_trainable_state
    from read_vla.training.serialization import set_rng_state

    loaded = load_checkpoint(path, accelerator.process_index)
    saved = flatten(yaml.safe_load(loaded.config_yaml))
    changed = [
        k
        for k, v in flatten(config.to_dict()).items()
        if saved.get(k, v) != v and not k.startswith("train.exit")
    ]
    if changed:
        accelerator.print(f"warning: resuming with changed settings: {', '.join(changed)}")
    if loaded.engine_dir is not None:
        accelerator.load_state(str(loaded.engine_dir))
    else:
        load_trainable_state(accelerator.unwrap_model(model), loaded.model_state, str(path))
        optimizer.load_state_dict(loaded.optimizer_state)
    scheduler.load_state_dict(loaded.scheduler_state)
    if loaded.rng_state is not None:
        set_rng_state(loaded.rng_state)
    else:
        accelerator.print(
            f"warning: {path} has no RNG state for process {accelerator.process_index} (world size changed)"
        )
    accelerator.print(f"resumed from {path} at step {loaded.step}")
    return loaded.step, int(loaded.trainer_state["samples_seen"])


def export_model(model, accelerator, folder: Path, rebuild) -> None:
    """``save_pretrained`` of the trained planner into ``folder`` (this run's own export).

    Under FSDP/DeepSpeed the weights are sharded: every process takes part in gathering the
    full state dict, which the first process loads into a fresh CPU copy (``rebuild()``).
    """
    state = accelerator.get_state_dict(model) if is_sharded(accelerator) else None
    if accelerator.is_main_process:
        planner = accelerator.unwrap_model(model)
        if state is not None:
            planner = rebuild()
            result = planner.load_state_dict(state, strict=False)
            if result.unexpected_keys:
                raise RuntimeError(f"gathered weights do not fit the planner: {result.unexpected_keys[:3]}")
        planner.save_pretrained(folder, overwrite=True)
        print(f"exported the planner to {folder} (read-vla infer --model {folder})")
    accelerator.wait_for_everyone()


def refresh_model_card(model, folder: Path) -> None:
    """Rewrite the export's model card once ``eval_results.json`` exists (the export comes first)."""
    from read_vla.model.hub import card_for

    (folder / "README.md").write_text(card_for(model, folder, None))


# ---------------------------------------------------------------------------- main
def _is_main_process() -> bool:
    """Before the Accelerator exists: whether this is the first process (launchers set RANK)."""
    return os.environ.get("RANK", "0") == "0" and os.environ.get("LOCAL_RANK", "0") == "0"


# ---------------------------------------------------------------------------- the run
class RunHelpers:
    """What every stage's run state offers: its output folder and a main-process ``log``."""

    @property
    def output_dir(self) -> Path:
        return self.config.resolved_output_dir

    def log(self, *args) -> None:
        self.accelerator.print(*args)


def check_resume(config, resume: str | None) -> None:
    """A ``--resume`` checkpoint must be whole, and a new run needs a folder without checkpoints.

    Raises:
        ConfigError: saying which, and what to pass instead.
    """
    from read_vla.training.checkpoint import list_checkpoints, verify_checkpoint

    if resume not in (None, "auto"):
        problem = verify_checkpoint(resume)
        if problem is not None:
            raise ConfigError(
                f"--resume {resume}: the checkpoint is damaged ({problem}); pass --resume auto to "
                "continue from the newest complete checkpoint, or another checkpoint folder"
            )
    output_dir = config.resolved_output_dir
    if resume is None and list_checkpoints(output_dir / "checkpoints"):
        raise ConfigError(
            f"{output_dir} already holds checkpoints of a run; pass --resume auto to continue it "
            "or --output-dir to start a new one"
        )


def run_stages(name: str, args, check_run, setup, train, finish) -> int:
    """A recipe's run: checks (one line and status 2 on a ``ConfigError``), set-up, training, and
    the export and evaluation, or after an early stop the line that says how to continue."""
    try:
        config = check_run(args)
    except ConfigError as error:
        print(f"{name}: error: {error}", file=sys.stderr)
        return 2
    run = setup(config, args)
    if train(run):
        run.log(
            f"stopped at step {run.step}/{run.steps_total}; continue with --resume auto --output-dir {run.output_dir}"
        )
    else:
        finish(run)
    run.accelerator.end_training()
    return 0


@dataclass
class Run(RunHelpers):
    """Everything the training loop and the final evaluation share (``setup`` builds it)."""

    config: TrainingConfig
    accelerator: object
    model: object
    optimizer: object
    scheduler: object
    collator: object  # with targets, right-padded: training batches
    eval_collator: object  # without targets, left-padded: planning
    train_set: object
    validation_set: object
    test_set: object
    statistics: object
    steps_total: int
    step: int = 0
    samples: int = 0
    written: set = field(
        default_factory=set
    )  # checkpoints of this run: the only ones the rotation may delete


def check_run(args: argparse.Namespace) -> TrainingConfig:
    """The resolved configuration, once everything that can be checked before loading is fine.

    Raises:
        ConfigError: naming the key, path or flag and what to do.
    """
    check_launch_device()
    config = resolve_config(args)
    fit_evaluation_to_splits(config, log=print if _is_main_process() else lambda _: None)
    preflight(config, args.resume)
    check_resume(config, args.resume)
    return config


def start_run(config, args, accelerator) -> Path:
    """What every stage does first: CPU threads (and the allocator), the output folder with the
    resolved ``config.yaml``, and that configuration in the log. Returns the output folder."""
    log = accelerator.print
    threads = set_cpu_threads(config.train.cpu_threads, accelerator, config.train.cpu_keep_freed_memory)
    if threads is not None:
        log(f"{threads} CPU threads per process (train.cpu_threads={config.train.cpu_threads})")
    output_dir = config.resolved_output_dir
    if accelerator.is_main_process:
        output_dir.mkdir(parents=True, exist_ok=True)
        (output_dir / "config.yaml").write_text(config.to_yaml())
    log(f"# resolved configuration ({args.config})\n{config.to_yaml()}")
    return output_dir


def _set_up_runtime(config: TrainingConfig, accelerator) -> None:
    """The compiled field sampler, and a warning for a CPU launch that started one process."""
    log = accelerator.print
    if config.train.field_compile and accelerator.device.type == "cpu":
        from read_vla.field import compiled_sampling

        compiled_sampling(True)
        log(
            "the risk field samples with compiled kernels on CPU (train.field_compile; compiling takes ~1 min)"
        )
    if (
        accelerator.num_processes == 1
        and os.environ.get("MASTER_ADDR")
        and os.environ.get("ACCELERATE_USE_CPU") == "True"
    ):
        # `accelerate launch --cpu --num_processes N` starts N processes only through MPI.
        log(
            "warning: only one process started; without MPI (--mpirun_hostfile) `accelerate launch --cpu "
            "--num_processes N` runs one process. For N gloo processes on this machine run: "
            "ACCELERATE_USE_CPU=1 accelerate launch --multi_gpu --num_processes N recipes/train_vla.py ..."
        )


def setup(config: TrainingConfig, args: argparse.Namespace) -> Run:
    """The accelerator, the inputs, the model, its optimiser and schedule, resumed when asked."""
    from accelerate.utils import set_seed

    from read_vla.training.checkpoint import find_resume_checkpoint
    from read_vla.training.optim import make_optimizer, make_scheduler

    accelerator = make_accelerator(config)
    log = accelerator.print
    output_dir = start_run(config, args, accelerator)
    _set_up_runtime(config, accelerator)
    with accelerator.main_process_first():
        if accelerator.is_main_process:
            ensure_inputs(config, log)
    train_set, validation_set, test_set, statistics = load_data(config)

    set_seed(config.seed)  # the model is rebuilt identically on resume, before its state is loaded
    model = build_model(config, statistics)
    collator = make_collator(config, model, with_targets=True, padding_side="right")
    eval_collator = make_collator(config, model, with_targets=False, padding_side="left")
    optimizer, groups = make_optimizer(model, config.optim)
    steps_total = total_steps(config, len(train_set), global_batch_size(config, accelerator))
    scheduler = make_scheduler(optimizer, config.schedule, steps_total)
    if accelerator.state.deepspeed_plugin is not None:
        # DeepSpeed reads its micro-batch from a prepared DataLoader; ours are built per epoch.
        accelerator.state.deepspeed_plugin.deepspeed_config["train_micro_batch_size_per_gpu"] = (
            config.train.per_device_batch_size
        )
    model, optimizer = accelerator.prepare(model, optimizer)

    counts = accelerator.unwrap_model(model).trainable_parameter_counts()
    log("trainable parameters: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
    for group in groups:
        log(
            f"  group {group.name:<22} {group.num_parameters:>12,} params  lr {group.lr:.2e}  wd {group.weight_decay}"
        )
    log(
        f"effective global batch {global_batch_size(config, accelerator)} = {config.train.per_device_batch_size} "
        f"per device x {accelerator.num_processes} processes x {config.train.gradient_accumulation_steps} "
        f"accumulation; {steps_total} optimizer steps over {len(train_set)} training scenes"
    )
    run = Run(
        config, accelerator, model, optimizer, scheduler, collator, eval_collator,
        train_set, validation_set, test_set, statistics, steps_total,
    )  # fmt: skip
    if args.resume is not None:
        checkpoints = output_dir / "checkpoints"
        path = find_resume_checkpoint(checkpoints, log) if args.resume == "auto" else Path(args.resume)
        if accelerator.is_main_process:
            from read_vla.training.checkpoint import set_aside_damaged

            set_aside_damaged(checkpoints, log)  # kept as step-N.damaged, out of the rotation's way
        accelerator.wait_for_everyone()
        if path is None:
            log(f"--resume auto: no complete checkpoint in {checkpoints}; starting from scratch")
        else:
            run.step, run.samples = resume_from(path, config, model, optimizer, scheduler, accelerator)
    if config.logging.trackers:
        accelerator.init_trackers(
            config.logging.project,
            config=flatten(config.to_dict()),
            init_kwargs={"wandb": {"name": config.logging.run_name or config.preset}},
        )
    return run


def _log_step(run: Run, meter) -> None:
    """The logged means since the last line: to the trackers and as one line."""
    accelerator, batch = run.accelerator, global_batch_size(run.config, run.accelerator)
    values = meter.means(accelerator)
    values.update({f"lr/{g['name']}": g["lr"] for g in run.optimizer.param_groups})
    values["train/epoch"] = run.samples / len(run.train_set)
    values["train/samples_per_s"] = batch / values["time/step_s"]
    accelerator.log(values, step=run.step)
    parts = " ".join(f"{k.split('/')[-1]}={v:.4f}" for k, v in values.items() if k.startswith("loss/"))
    run.log(
        f"step {run.step}/{run.steps_total} {parts} step={values['time/step_s']:.2f}s "
        f"data_wait={values['time/data_wait_s']:.2f}s"
    )


def _validate(run: Run) -> None:
    from read_vla.eval import format_table

    config = run.config
    results = run_evaluation(
        run.model, run.validation_set, config.eval.num_scenes, run.eval_collator, run.accelerator, config
    ).results()
    run.accelerator.log(
        {f"eval/{p}/{m}": v for p, e in results["planners"].items() for m, v in e.items()}, step=run.step
    )
    run.log(f"validation at step {run.step}:\n{format_table(results, table_columns(config))}")


def stop_agreed(run: Run, requested: bool) -> bool:
    """Whether to stop now: asked for (SIGTERM, Ctrl-C, train.exit_after_steps) on any process."""
    accelerator = run.accelerator
    if accelerator.num_processes > 1:  # every process must agree, or the barriers that follow hang
        flag = torch.tensor(float(requested), device=accelerator.device)
        return bool(accelerator.reduce(flag, reduction="sum").item() > 0)
    return requested


def train(run: Run) -> bool:
    """Train to ``steps_total``, logging, validating and checkpointing; ``True`` when stopped early."""
    from tqdm.auto import tqdm

    from read_vla.training.runtime import MeanMeter, Stopwatch, to_device
    from read_vla.training.signals import StopRequest

    config, accelerator = run.config, run.accelerator
    loader = iter(make_train_loader(config, run.train_set, run.collator, accelerator, run.samples))
    meter, watch = MeanMeter(), Stopwatch()
    accumulation = config.train.gradient_accumulation_steps
    run_steps, stopped = 0, False
    progress = tqdm(
        total=run.steps_total, initial=run.step, disable=not accelerator.is_local_main_process, desc="train"
    )
    run.model.train()
    with StopRequest(run.log) as stop:
        while run.step < run.steps_total:
            started = time.perf_counter()
            with watch("data_wait"):
                micro_batches = [to_device(next(loader), accelerator.device) for _ in range(accumulation)]
            losses, grad_norm = train_step(
                run.model, micro_batches, run.optimizer, accelerator, config.optim.max_grad_norm
            )
            run.scheduler.step()
            run.step, run_steps = run.step + 1, run_steps + 1
            run.samples += global_batch_size(config, accelerator)
            meter.add({f"loss/{k}": v for k, v in losses.items()})
            if grad_norm is not None:
                meter.add({"train/grad_norm": grad_norm})
            meter.add(
                {
                    "time/step_s": time.perf_counter() - started,
                    **{f"time/{k}_s": v for k, v in watch.pop().items()},
                }
            )
            progress.update(1)
            progress.set_postfix(loss=f"{losses['loss']:.4f}")
            if run.step % config.train.log_every_steps == 0 or run.step == run.steps_total:
                _log_step(run, meter)
            if (
                run.validation_set is not None
                and run.step % config.eval.every_steps == 0
                and run.step < run.steps_total
            ):
                _validate(run)
            stop_now = stop_agreed(run, stop.requested or run_steps == config.train.exit_after_steps)
            every = config.checkpoint.every_steps
            if stop_now or run.step == run.steps_total or (every and run.step % every == 0):
                save(
                    config, run.model, run.optimizer, run.scheduler, accelerator,
                    run.step, run.samples, run.steps_total, run.written,
                )  # fmt: skip
            if stop_now and run.step < run.steps_total:
                stopped = True
                break
    progress.close()
    return stopped


def finish(run: Run) -> None:
    """Export the planner, score it on the test split (with the input checks) and write the results."""
    from read_vla.eval import format_table, write_eval_results

    config, accelerator, model, output_dir = run.config, run.accelerator, run.model, run.output_dir
    if config.checkpoint.export_final:
        export_model(model, accelerator, output_dir / "model", lambda: build_model(config, run.statistics))
    if run.test_set is None:
        return
    results = run_evaluation(
        model, run.test_set, config.eval.test_scenes, run.eval_collator, accelerator, config
    ).results()
    if config.eval.input_checks:
        target_collator = make_collator(
            config, accelerator.unwrap_model(model), with_targets=True, padding_side="left"
        )
        results.update(run_input_checks(model, run.test_set, target_collator, accelerator, config))
        from read_vla.eval.input_checks import format_input_checks

        run.log(format_input_checks(results))
    if accelerator.is_main_process:
        path = write_eval_results(
            results, output_dir / "eval_results.json", split=config.data.test_split, step=run.step
        )
        run.log(
            f"test split ({results['num_scenes']} scenes), written to {path}:\n"
            f"{format_table(results, table_columns(config))}"
        )
        if config.checkpoint.export_final:
            refresh_model_card(accelerator.unwrap_model(model), output_dir / "model")
    accelerator.log(
        {f"test/{p}/{m}": v for p, e in results["planners"].items() for m, v in e.items()}, step=run.step
    )


def main(argv: list[str] | None = None) -> int:
    return run_stages("train_vla", parse_args(argv), check_run, setup, train, finish)


if __name__ == "__main__":
    sys.exit(main())
