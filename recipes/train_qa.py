"""Stage 1, driving QA: teach Qwen3-VL the driving scene in text before the READ stage.

    accelerate launch recipes/train_qa.py                          # the tiny CPU preset (qa_tiny)
    accelerate launch recipes/train_qa.py --config recipes/configs/qa_debug.yaml
    accelerate launch --config_file recipes/accelerate/single_gpu.yaml recipes/train_qa.py \\
        --config recipes/configs/qa_qwen3vl_2b_navsim.yaml --set data.scenes=/data/navsim_scenes
    accelerate launch recipes/train_qa.py --config ... --resume auto   # continue the newest checkpoint

The model is transformers' ``Qwen3VLForConditionalGeneration`` with its own LM head, trained
with the ordinary causal-LM loss on questions generated from each scene's ground truth
(``read_vla.data.driving_qa``), rendered by the processor's chat template, with only the
answers supervised (``read_vla.data.qa_collator``); LoRA or full fine-tuning. Under
``outputs/<preset>/`` it writes:

    config.yaml            the resolved configuration
    checkpoints/step-*/    resumable checkpoints (read_vla.training.checkpoint), config.yaml inside
    model/                 the stage-1 model: an ordinary Qwen3-VL checkpoint folder (LoRA merged)
                           with its processor. Stage 2 starts from it:
                           accelerate launch recipes/train_vla.py --set model.base=outputs/<preset>/model
    eval_results.json      held-out exact-match accuracy per question kind, by greedy generation,
                           beside the majority-answer baseline
    logs/                  TensorBoard (and W&B when asked for) scalars

Presets that opt in (``data.build``, ``data.build_synthetic``, ``model.build_tiny_base``)
build a missing QA dataset, scene dataset or tiny random base; any other preset stops with
one line naming the missing key. SIGTERM or Ctrl-C saves a checkpoint and exits with status
0; ``--resume auto`` continues where it stopped.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from read_vla.training.config import ConfigError, flatten, load_config
from read_vla.training.qa_config import QATrainingConfig

RECIPES = Path(__file__).resolve().parent

# The accelerator, CPU threads, data order and checkpoints work the same in both stages
# (train_vla.py lives beside this recipe).
from train_vla import (  # noqa: E402
    RunHelpers,
    check_launch_device,
    check_resume,
    global_batch_size,
    is_sharded,
    make_accelerator,
    make_train_loader,
    resume_from,
    run_stages,
    save,
    stage_overrides,
    stage_parser,
    start_run,
    stop_agreed,
    total_steps,
)

DEFAULT_CONFIG = RECIPES / "configs" / "qa_tiny.yaml"


# ---------------------------------------------------------------------------- command line
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return stage_parser(__doc__, DEFAULT_CONFIG, prefix="qa_").parse_args(argv)


def resolve_config(args: argparse.Namespace) -> QATrainingConfig:
    return load_config(args.config, stage_overrides(args), schema=QATrainingConfig)


# ---------------------------------------------------------------------------- inputs
def _looks_like_path(text: str) -> bool:
    # Hub ids are "organisation/name"; anything else that is not on disk is a mistyped path.
    return Path(text).expanduser().is_absolute() or text.startswith((".", "~")) or text.count("/") != 1


def preflight(config: QATrainingConfig, resume: str | None) -> None:
    """Fail before anything heavy loads on a missing input that will not be built, or a bad key."""
    import importlib.util

    data = config.data
    if not Path(data.path).exists():
        if not data.build:
            raise ConfigError(
                f"config key 'data.path': driving-QA dataset {data.path} does not exist; build it with "
                f"python data_prep/build_driving_qa.py --scenes <scene folder> --out {data.path}, or set "
                "data.build=true (and data.scenes) to build it from a scene dataset"
            )
        if not Path(data.scenes).exists() and not data.build_synthetic:
            raise ConfigError(
                f"config key 'data.scenes': scene dataset {data.scenes} does not exist; build one with data_prep/ "
                "or set data.build_synthetic=true to build a synthetic one there"
            )
    elif not (Path(data.path) / "qa_build.json").is_file():
        raise ConfigError(
            f"config key 'data.path': {data.path} is not a driving-QA dataset (no qa_build.json); give the "
            "folder data_prep/build_driving_qa.py wrote, or a scene dataset as data.scenes with data.build=true"
        )
    base = Path(config.model.base).expanduser()
    if not base.exists() and not config.model.build_tiny_base and _looks_like_path(config.model.base):
        raise ConfigError(
            f"config key 'model.base': {base} does not exist; give a local Qwen3-VL folder or a hub id such as "
            "Qwen/Qwen3-VL-2B-Instruct, or set model.build_tiny_base=true to write a tiny random one there"
        )
    for tracker in config.logging.trackers:
        if importlib.util.find_spec(tracker) is None:
            raise ConfigError(f"config key 'logging.trackers' asks for {tracker}, which is not installed")
    if resume not in (None, "auto") and not Path(resume).is_dir():
        raise ConfigError(f"--resume {resume}: no such checkpoint folder (use --resume auto for the newest)")


def ensure_inputs(config: QATrainingConfig, log=print) -> None:
    """Write the tiny base, the synthetic scenes and the QA dataset when asked for and missing."""
    base = Path(config.model.base).expanduser()
    if config.model.build_tiny_base and not base.exists():
        from read_vla.testing import make_tiny_base

        log(f"writing a tiny random Qwen3-VL backbone to {base}")
        make_tiny_base(base)
    data = config.data
    if data.build and not Path(data.path).exists():
        if data.build_synthetic and not Path(data.scenes).exists():
            from train_inputs import synthetic_config

            from read_vla.data.builders import build_synthetic

            log(f"building {data.num_scenes} synthetic scenes in {data.scenes}")
            report = build_synthetic(
                data.scenes,
                data.num_scenes,
                seed=data.synthetic_seed,
                val_fraction=data.val_fraction,
                test_fraction=data.test_fraction,
                config=synthetic_config(config),  # reads data.synthetic only
                num_proc=data.build_num_proc,
            )
            log(report.summary())
        from read_vla.data.qa_builder import build_driving_qa

        log(f"building the driving questions of {data.scenes} in {data.path}")
        report = build_driving_qa(
            data.scenes,
            data.path,
            seed=data.qa_seed,
            max_answer_ratio=data.max_answer_ratio,
            kinds=data.kinds or None,
        )
        log(report.summary())


# ---------------------------------------------------------------------------- model
def load_model(config: QATrainingConfig):
    """``(model, processor)``: the base Qwen3-VL with the configured part trainable (LoRA: a ``PeftModel``)."""
    from transformers import AutoConfig, AutoProcessor, Qwen3VLForConditionalGeneration

    from read_vla.model.backbone import enable_activation_checkpointing, torch_dtype
    from read_vla.model.configuration_read_vla import DEFAULT_LORA_TARGETS
    from read_vla.model.precision import upcast_trainable

    settings = config.model
    if AutoConfig.from_pretrained(settings.base).model_type != "qwen3_vl":
        raise ConfigError(
            f"config key 'model.base': {settings.base} is not a Qwen3-VL model (model_type qwen3_vl)"
        )
    processor = AutoProcessor.from_pretrained(settings.base)
    model = Qwen3VLForConditionalGeneration.from_pretrained(
        settings.base, dtype=torch_dtype(settings.dtype), attn_implementation=settings.attn_implementation
    )
    if config.data.min_pixels is not None or config.data.max_pixels is not None:
        # The image budget trained on is part of the model: saved with its processor for stage 2.
        size = processor.image_processor.size
        processor.image_processor.size = {
            "shortest_edge": config.data.min_pixels or size["shortest_edge"],
            "longest_edge": config.data.max_pixels or size["longest_edge"],
        }
    model.requires_grad_(False)
    if settings.training == "lora":
        from peft import LoraConfig, get_peft_model

        names = "|".join(settings.lora_target_modules or DEFAULT_LORA_TARGETS)
        lora = LoraConfig(
            r=settings.lora_rank,
            lora_alpha=settings.lora_alpha,
            lora_dropout=settings.lora_dropout,
            target_modules=rf"(.*\.)?language_model\.layers\.\d+\.(.*\.)?({names})",  # the LLM's layers only
            bias="none",
        )
        model = get_peft_model(model, lora)  # seeded by set_seed before the call
    else:
        model.model.language_model.requires_grad_(True)
        model.lm_head.requires_grad_(True)
    inner = model.get_base_model().model if settings.training == "lora" else model.model
    if settings.train_vision:
        inner.visual.requires_grad_(True)
    upcast_trainable(inner.language_model if settings.training == "full" else None, inner.visual)
    if settings.gradient_checkpointing:
        enable_activation_checkpointing(
            model.get_base_model() if settings.training == "lora" else model,
            activation_checkpointing_kwargs={"use_reentrant": False},
        )
    return model, processor


def count_trainable(model) -> str:
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    return f"trainable parameters {trainable:,} of {total:,}"


# ---------------------------------------------------------------------------- one optimizer step
def train_step(
    model, micro_batches, optimizer, accelerator, max_grad_norm: float
) -> tuple[float, float | None]:
    """Forward and backward over one optimizer step's micro-batches; ``(mean loss, grad norm)``."""
    loss_sum, grad_norm = 0.0, None
    for batch in micro_batches:
        with accelerator.accumulate(model):
            loss = model(**batch).loss  # causal-LM loss over the answer tokens (labels elsewhere -100)
            accelerator.backward(loss)
            if accelerator.sync_gradients and max_grad_norm > 0:
                norm = accelerator.clip_grad_norm_(model.parameters(), max_norm=max_grad_norm)
                grad_norm = None if norm is None else float(norm)
            optimizer.step()  # skipped by Accelerate until the last micro-batch
            optimizer.zero_grad(set_to_none=True)
        loss_sum += float(loss.detach())
    return loss_sum / len(micro_batches), grad_norm


# ---------------------------------------------------------------------------- evaluation
@torch.no_grad()
def generate_answers(model, pairs, collator, accelerator, config: QATrainingConfig) -> list[str]:
    """The model's greedy reply to every question of ``pairs`` (in order, all processes)."""
    from accelerate.utils import gather_object
    from tqdm.auto import tqdm

    from read_vla.training.runtime import shard_rows, to_device

    mine = shard_rows(len(pairs), accelerator.num_processes, accelerator.process_index)
    model = accelerator.unwrap_model(model)  # DDP's wrapper has no generate; the module computes the same
    tokenizer = collator.processor.tokenizer
    size = config.eval.batch_size
    replies = []
    was_training = model.training
    model.eval()
    for begin in tqdm(
        range(0, len(mine), size),
        desc="answering",
        disable=not accelerator.is_local_main_process,
        leave=False,
    ):
        batch = to_device(collator([pairs[i] for i in mine[begin : begin + size]]), accelerator.device)
        output = model.generate(
            **batch,
            max_new_tokens=config.eval.max_new_tokens,
            do_sample=False,
            pad_token_id=tokenizer.pad_token_id,
            synced_gpus=is_sharded(accelerator),  # sharded weights: every process runs every step
        )
        replies += tokenizer.batch_decode(output[:, batch["input_ids"].shape[1] :], skip_special_tokens=True)
    model.train(was_training)
    gathered = (
        gather_object([list(zip(mine, replies))])
        if accelerator.num_processes > 1
        else [list(zip(mine, replies))]
    )
    answers = {}
    for part in gathered:
        answers.update(dict(part))
    return [answers[i] for i in range(len(pairs))]


def run_evaluation(model, pairs, collator, accelerator, config, majority) -> dict:
    """Exact-match accuracy per kind of ``pairs`` and a few examples."""
    from read_vla.eval.driving_qa import qa_accuracy

    replies = generate_answers(model, pairs, collator, accelerator, config)
    results = qa_accuracy(pairs.kinds, pairs.answers, replies, majority)
    results["examples"] = [
        {k: pairs[i][k] for k in ("token", "kind", "question", "answer")} | {"reply": replies[i]}
        for i in range(min(config.eval.num_examples, len(pairs)))
    ]
    return results


# ---------------------------------------------------------------------------- export
def export_model(model, processor, accelerator, config: QATrainingConfig, folder: Path):
    """Save the stage-1 model as an ordinary Qwen3-VL folder (LoRA merged) with its processor.

    Returns:
        The model to evaluate: the merged one (what was saved) unless the weights are
        sharded (FSDP/DeepSpeed), where every process keeps the prepared model.
    """
    from read_vla.model.backbone import torch_dtype

    dtype = torch_dtype(config.model.dtype)
    if is_sharded(accelerator):
        state = accelerator.get_state_dict(model)
        if accelerator.is_main_process:
            fresh, _ = load_model(config)
            fresh.load_state_dict(state, strict=False)
            final = fresh.merge_and_unload() if config.model.training == "lora" else fresh
            final.to(dtype).save_pretrained(str(folder))
            processor.save_pretrained(str(folder))
        accelerator.wait_for_everyone()
        return model
    final = accelerator.unwrap_model(model)
    if config.model.training == "lora":
        final = final.merge_and_unload()
    if accelerator.is_main_process:
        import copy

        saved = final if final.dtype == dtype else copy.deepcopy(final).to(dtype)
        saved.save_pretrained(str(folder))
        processor.save_pretrained(str(folder))
        accelerator.print(f"saved the stage-1 model to {folder} (stage 2: --set model.base={folder})")
    accelerator.wait_for_everyone()
    return final


# ---------------------------------------------------------------------------- main
# ---------------------------------------------------------------------------- the run
@dataclass
class QARun(RunHelpers):
    """Everything stage 1's training loop and final evaluation share (``setup`` builds it)."""

    config: QATrainingConfig
    accelerator: object
    model: object
    processor: object
    optimizer: object
    scheduler: object
    collator: object  # questions with their answers: training batches
    generation_collator: object  # questions alone: greedy generation
    train_pairs: object
    validation_pairs: object
    test_pairs: object
    majority: dict  # the training split's commonest answer per kind (the table's baseline)
    steps_total: int
    step: int = 0
    samples: int = 0
    written: set = field(default_factory=set)


def check_run(args: argparse.Namespace) -> QATrainingConfig:
    """The resolved configuration, once everything that can be checked before loading is fine.

    Raises:
        ConfigError: naming the key, path or flag and what to do.
    """
    check_launch_device()
    config = resolve_config(args)
    preflight(config, args.resume)
    check_resume(config, args.resume)
    return config


def _question_splits(config: QATrainingConfig, log):
    """Training, validation and test questions (``QAPairs``), and the training split's commonest answers."""
    from read_vla.data.qa_builder import QAConversations, QAPairs, load_driving_qa
    from read_vla.eval.driving_qa import majority_answers

    splits = load_driving_qa(config.data.path)
    if config.data.train_split not in splits:
        where = f"{config.data.path} has no split {config.data.train_split!r} (it has {', '.join(splits)})"
        raise SystemExit(f"train_qa: error: {where}; set data.train_split")
    if config.eval.final and config.data.test_split not in splits:
        # As in the READ stage: a build without a test split is scored on validation, or not at all.
        fallback = "validation" if config.data.test_split == "test" and "validation" in splits else None
        log(
            f"note: {config.data.path} has no {config.data.test_split!r} split; "
            + (f"the final evaluation runs on {fallback!r}" if fallback else "skipping the final evaluation")
        )
        config.data.test_split = fallback or config.data.test_split
        config.eval.final = fallback is not None
    kinds = config.data.kinds or None
    train = splits[config.data.train_split]
    train_pairs = (
        QAConversations(train, kinds, config.seed) if config.data.conversations else QAPairs(train, kinds)
    )
    validation_pairs = None
    if config.eval.every_steps > 0 and config.data.eval_split in splits:
        validation_pairs = QAPairs(splits[config.data.eval_split], kinds, config.eval.num_questions)
    test_pairs = (
        QAPairs(splits[config.data.test_split], kinds, config.eval.test_questions)
        if config.eval.final
        else None
    )
    majority = majority_answers(train_pairs.kinds, train_pairs.answers)
    return train_pairs, validation_pairs, test_pairs, majority, len(splits[config.data.train_split])


def setup(config: QATrainingConfig, args: argparse.Namespace) -> QARun:
    """The accelerator, the questions, the model, its optimiser and schedule, resumed when asked."""
    from accelerate.utils import set_seed

    from read_vla.data.qa_collator import DrivingQACollator
    from read_vla.training.checkpoint import find_resume_checkpoint
    from read_vla.training.optim import make_optimizer, make_scheduler

    accelerator = make_accelerator(config)
    log = accelerator.print
    output_dir = start_run(config, args, accelerator)
    with accelerator.main_process_first():
        if accelerator.is_main_process:
            ensure_inputs(config, log)
    train_pairs, validation_pairs, test_pairs, majority, num_scenes = _question_splits(config, log)

    set_seed(config.seed)  # the model (LoRA's random A) is rebuilt identically on resume
    model, processor = load_model(config)
    log(count_trainable(model))
    sizes = {"min_pixels": config.data.min_pixels, "max_pixels": config.data.max_pixels}
    collator = DrivingQACollator(processor, with_answers=True, **sizes)
    generation_collator = DrivingQACollator(processor, with_answers=False, **sizes)
    optimizer, groups = make_optimizer(model, config.optim)
    steps_total = total_steps(config, len(train_pairs), global_batch_size(config, accelerator))
    scheduler = make_scheduler(optimizer, config.schedule, steps_total)
    if accelerator.state.deepspeed_plugin is not None:
        accelerator.state.deepspeed_plugin.deepspeed_config["train_micro_batch_size_per_gpu"] = (
            config.train.per_device_batch_size
        )
    model, optimizer = accelerator.prepare(model, optimizer)
    for group in groups:
        log(
            f"  group {group.name:<16} {group.num_parameters:>12,} params  lr {group.lr:.2e}  wd {group.weight_decay}"
        )
    log(
        f"effective global batch {global_batch_size(config, accelerator)}; {steps_total} optimizer steps over "
        f"{train_pairs.num_questions} training questions ({num_scenes} scenes"
        + (f", {len(train_pairs)} conversations)" if config.data.conversations else ")")
    )
    run = QARun(
        config, accelerator, model, processor, optimizer, scheduler, collator, generation_collator,
        train_pairs, validation_pairs, test_pairs, majority, steps_total,
    )  # fmt: skip
    if args.resume is not None:
        checkpoints = output_dir / "checkpoints"
        path = find_resume_checkpoint(checkpoints, log) if args.resume == "auto" else Path(args.resume)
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


def train(run: QARun) -> bool:
    """Train to ``steps_total``, logging, validating and checkpointing; ``True`` when stopped early."""
    from tqdm.auto import tqdm

    from read_vla.eval.driving_qa import format_qa_table
    from read_vla.training.runtime import MeanMeter, to_device
    from read_vla.training.signals import StopRequest

    config, accelerator, model = run.config, run.accelerator, run.model
    loader = iter(make_train_loader(config, run.train_pairs, run.collator, accelerator, run.samples))
    meter = MeanMeter()
    run_steps, stopped = 0, False
    progress = tqdm(
        total=run.steps_total, initial=run.step, disable=not accelerator.is_local_main_process, desc="train"
    )
    model.train()
    with StopRequest(run.log) as stop:
        while run.step < run.steps_total:
            started = time.perf_counter()
            micro_batches = [
                to_device(next(loader), accelerator.device)
                for _ in range(config.train.gradient_accumulation_steps)
            ]
            loss, grad_norm = train_step(
                model, micro_batches, run.optimizer, accelerator, config.optim.max_grad_norm
            )
            run.scheduler.step()
            run.step, run_steps = run.step + 1, run_steps + 1
            run.samples += global_batch_size(config, accelerator)
            meter.add({"loss/lm": loss, "time/step_s": time.perf_counter() - started})
            if grad_norm is not None:
                meter.add({"train/grad_norm": grad_norm})
            progress.update(1)
            progress.set_postfix(loss=f"{loss:.4f}")
            if run.step % config.train.log_every_steps == 0 or run.step == run.steps_total:
                values = meter.means(accelerator)
                values.update({f"lr/{g['name']}": g["lr"] for g in run.optimizer.param_groups})
                values["train/epoch"] = run.samples / len(run.train_pairs)
                accelerator.log(values, step=run.step)
                run.log(
                    f"step {run.step}/{run.steps_total} loss={values['loss/lm']:.4f} "
                    f"step={values['time/step_s']:.2f}s"
                )
            if (
                run.validation_pairs is not None
                and run.step % config.eval.every_steps == 0
                and run.step < run.steps_total
            ):
                results = run_evaluation(
                    model, run.validation_pairs, run.generation_collator, accelerator, config, run.majority
                )
                accelerator.log(
                    {f"eval/{k}/accuracy": v["accuracy"] for k, v in results["kinds"].items()}, step=run.step
                )
                run.log(f"validation at step {run.step}:\n{format_qa_table(results)}")
            stop_now = stop_agreed(run, stop.requested or run_steps == config.train.exit_after_steps)
            every = config.checkpoint.every_steps
            if stop_now or run.step == run.steps_total or (every and run.step % every == 0):
                save(
                    config, model, run.optimizer, run.scheduler, accelerator,
                    run.step, run.samples, run.steps_total, run.written,
                )  # fmt: skip
            if stop_now and run.step < run.steps_total:
                stopped = True
                break
    progress.close()
    return stopped


def finish(run: QARun) -> None:
    """Export the model and score it on the test questions; write ``eval_results.json``."""
    from read_vla.eval.driving_qa import format_qa_table
    from read_vla.eval.evaluate import write_eval_results

    config, accelerator = run.config, run.accelerator
    final = run.model
    if config.checkpoint.export_final:
        final = export_model(run.model, run.processor, accelerator, config, run.output_dir / "model")
    if run.test_pairs is None:
        return
    results = run_evaluation(
        final, run.test_pairs, run.generation_collator, accelerator, config, run.majority
    )
    if accelerator.is_main_process:
        path = write_eval_results(
            results, run.output_dir / "eval_results.json", split=config.data.test_split, step=run.step
        )
        run.log(
            f"{config.data.test_split} split ({results['num_questions']} questions), written to {path}:\n"
            f"{format_qa_table(results)}"
        )
    accelerator.log({f"test/{k}/accuracy": v["accuracy"] for k, v in results["kinds"].items()}, step=run.step)


def main(argv: list[str] | None = None) -> int:
    return run_stages("train_qa", parse_args(argv), check_run, setup, train, finish)


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    sys.exit(main())
