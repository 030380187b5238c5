"""The GPU path, measured: bf16 training and planning of the READ planner, and the field's cost.

    python benchmarks/bench_gpu.py --json outputs/bench_gpu.json          # CUDA: the 2B shape
    python benchmarks/bench_gpu.py --shape tiny --device cpu --json x.json  # CPU: the tiny shape

One run prints one table and writes the same figures as JSON (``--json``). Every ratio
compares measurements of this run, on this device, made in interleaved rounds (each round
runs every variant once, so all of them see the same clocks and load):

1. **train** (LoRA r16 unless ``--lora-rank``, bf16 autocast, AdamW over the preset's groups):
   one optimizer step at ``--batch`` (8; halved until it fits), with and without gradient
   checkpointing, of
   - ``READ``: the planner's loss with ``beta_field = 1`` (field decoder + the five constraints);
   - ``beta 0``: the same step with the field weighted 0, the matched control of the paper
     (it still decodes the field and evaluates the constraints: same work, no field gradient);
   - ``no field``: backbone + trajectory head + planning losses, no field decoder at all;
   - ``backbone``: the bare Qwen3-VL forward (same tokens, same adapters) + a dummy loss,
     the ceiling a plain Hugging Face fine-tuning loop would reach;
   - ``field part``: field decoder + five constraints alone, forward + backward from fixed
     risk states; ``field part / no field`` is the field's share of a step.
   Step time, tokens/s (prompt tokens, padding excluded), samples/s and peak memory.
2. **plan** at batch 1 and ``--plan-batch`` (16): ``ReadVLAForPlanning.forward`` (one
   prefill + heads), the bare prefill of the same tokens, and 80-token greedy text decoding
   with the KV cache (the same prompt without placeholders), in the backbone's dtype (bf16).
3. **field** at ``--field-batch`` (64): ``sample_grid`` + the five constraints forward +
   backward beside the row-product sampler it replaced (``bench_field.BaselineField``),
   ``sample_grid`` alone, and the exact ``dense_field`` reference (float32), for the grid and
   for a point query of 64 points per sample, on the same device.
4. **full**: one optimizer step with ``llm_training=full`` (float32 master weights of the
   language model), for its memory.

Shapes: ``2b`` is Qwen3-VL-2B's architecture (``--shape-file``, ``qwen3_vl_2b_shape.json``)
with random weights built offline (``bench_planning.qwen2b_backbone``), the backbone stored
in bf16 and the 2B preset's planner settings; ``tiny`` is ``read_vla.testing``'s tiny
random Qwen3-VL with the same settings scaled down (seconds on a CPU; what the tests run).
Prompts come from the tiny offline tokenizer with the vision ids mapped to the 2B
vocabulary (``bench_planning.remap_ids``) and one 512 x 288 front image (144 image tokens).
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import statistics as stats
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_field import BaselineField  # noqa: E402  (sibling benchmark modules)
from bench_planning import (  # noqa: E402
    DEFAULT_SHAPE_FILE,
    NEW_TOKENS,
    interleaved,
    qwen2b_backbone,
    scene_inputs,
    tiny_backbone,
)
from bench_train import step_field_only  # noqa: E402
from gpu_report import report, verdicts  # noqa: E402  (the table and the targets' verdicts)

ROOT = Path(__file__).resolve().parents[1]
PRESET_2B = ROOT / "recipes" / "configs" / "qwen3vl_2b_navsim.yaml"
TRAIN_VARIANTS = ("READ", "beta 0", "no field", "backbone")
# The tiny shape: the 2B preset's planner, scaled to the 64-wide random backbone and a 20 x 16 m field.
TINY_PLANNER = {
    "num_risk_tokens": 20,
    "risk_grid": [5, 4],
    "decoder_channels": [16, 8, 8],
    "head_hidden_size": 32,
    "field_grid": {"x_min": 0.0, "x_max": 20.0, "y_min": -8.0, "y_max": 8.0},
}


# ---------------------------------------------------------------------------- device helpers
class Device:
    """Synchronisation, peak memory and autocast for one torch device."""

    def __init__(self, name: str) -> None:
        self.torch = torch.device(name)
        self.cuda = self.torch.type == "cuda"
        self.name = torch.cuda.get_device_name(self.torch) if self.cuda else platform.processor() or "cpu"
        self.memory_kind = "CUDA max allocated" if self.cuda else "process peak RSS"

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize(self.torch)

    def autocast(self):
        return torch.autocast(self.torch.type, dtype=torch.bfloat16)

    def peak_gib(self, fn) -> float:
        """Peak memory while ``fn()`` runs: CUDA's allocator high-water mark, or the process RSS's."""
        gc.collect()
        if self.cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(self.torch)
            fn()
            self.sync()
            return torch.cuda.max_memory_allocated(self.torch) / 2**30
        try:
            Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS (Linux)
        except OSError:
            pass  # elsewhere: the process's peak so far
        fn()
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20
        return float("nan")

    def synced(self, fn):
        def run():
            fn()
            self.sync()

        return run


def is_out_of_memory(error: BaseException) -> bool:
    return isinstance(error, torch.cuda.OutOfMemoryError) or "out of memory" in str(error).lower()


def largest_fitting(batch_size: int, label: str, attempt, optimizer):
    """``(batch, attempt(batch))`` for the largest of ``batch_size``, half of it, ... that fits in memory."""
    while True:
        try:
            return batch_size, attempt(batch_size)
        except (RuntimeError, torch.cuda.OutOfMemoryError) as error:
            if not is_out_of_memory(error) or batch_size == 1:
                raise
        # Outside the except block: the traceback, and the activations its frames hold, are gone.
        optimizer.zero_grad(set_to_none=True)
        gc.collect()
        torch.cuda.empty_cache()
        print(f"  {label}: batch {batch_size} does not fit; halving", flush=True)
        batch_size //= 2


def medians(times: dict[str, list[float]]) -> dict[str, float]:
    return {name: stats.median(values) for name, values in times.items()}


def round_ratios(times: dict[str, list[float]], top: str, bottom: str) -> float:
    """Median over rounds of ``top / bottom`` (both measured in the same round)."""
    return stats.median(a / b for a, b in zip(times[top], times[bottom]))


# ---------------------------------------------------------------------------- inputs
def repeat_batch(batch: dict, n: int) -> dict:
    """A batch of ``n`` copies of a one-scene batch (one image per scene)."""
    out = {}
    for key, value in batch.items():
        # Per-scene tensors and pixel_values (patches of the one image) alike repeat along dim 0.
        out[key] = value.repeat(n, *([1] * (value.dim() - 1))) if torch.is_tensor(value) else value
    return out


def with_targets(batch: dict, config) -> dict:
    """Training targets for a batch: a braking, gently curving expert, a kerb and one agent."""
    B = batch["input_ids"].shape[0]
    grid, K = config.grid, config.num_poses
    t = torch.tensor(config.pose_times)
    x = (5.2 * t - 0.3 * t**2).clamp_min(0.0)
    trajectory = torch.stack([x, 0.01 * x**2, torch.atan(0.02 * x)], dim=-1)[None].repeat(B, 1, 1)
    non_drivable = torch.zeros(B, grid.height, grid.width, dtype=torch.bool)
    non_drivable[:, :, : grid.width // 4] = True
    agents = torch.zeros(B, K, grid.height, grid.width, dtype=torch.bool)
    row, col = grid.height // 3, grid.width // 2
    agents[:, :, row : row + 5, col : col + 2] = True
    return {
        **batch,
        "trajectory": trajectory,
        "non_drivable": non_drivable,
        "agent_occupancy": agents,
    }


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def prompt_tokens(batch: dict) -> int:
    return int(batch["attention_mask"].sum())


# ---------------------------------------------------------------------------- planners
def planner_settings(shape: str, lora_rank: int, attn: str) -> tuple[dict, object]:
    """``(ReadVLAConfig overrides, optim config)``: the 2B preset's, scaled down for ``tiny``."""
    from read_vla.training.config import load_config

    preset = load_config(PRESET_2B)
    settings = dict(preset.model.config)
    settings.pop("gradient_checkpointing", None)  # toggled per measurement
    settings.update(lora_rank=lora_rank, lora_alpha=2.0 * lora_rank, backbone_attn_implementation=attn)
    if shape == "tiny":
        settings.update(TINY_PLANNER)
    return settings, preset.optim


def build_backbone(shape: str, shape_file: Path, workdir: Path, device: Device, attn: str):
    """``(Qwen3-VL backbone in bf16 on the device, processor, base path, config or None)``."""
    if shape == "2b":
        from read_vla.testing import make_tiny_processor

        backbone, config = qwen2b_backbone(shape_file)
        processor, base, remap = make_tiny_processor(), str(shape_file), config
    else:
        backbone, processor, base = tiny_backbone(workdir)
        remap = None
    backbone.set_attn_implementation(attn)  # the random backbones are built with the default
    backbone = backbone.to(device=device.torch, dtype=torch.bfloat16)
    return backbone, processor, base, remap


def build_planner(backbone, processor, base: str, settings: dict):
    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning

    config = ReadVLAConfig(**{**settings, "base_model_name_or_path": base})
    return ReadVLAForPlanning.from_backbone(backbone, processor, config)


# ---------------------------------------------------------------------------- 1. training
def make_steps(model, batch: dict, optimizer, device: Device, max_grad_norm: float) -> dict:
    """One optimizer step per variant: forward under bf16 autocast, backward, clip, AdamW."""
    from read_vla.model import planning_losses

    inner = model.vision_language_model
    backbone_inputs = {
        k: batch[k]
        for k in ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw")
    }

    def read_loss():
        return model(**batch).loss

    def beta_zero_loss():
        beta = model.config.beta_field
        model.config.beta_field = 0.0
        try:
            return model(**batch).loss
        finally:
            model.config.beta_field = beta

    def no_field_loss():
        hidden = inner(**backbone_inputs, use_cache=False).last_hidden_state
        queries = model._placeholder_states(hidden, batch["input_ids"], model.traj_token_ids, "trajectory")
        proposals, scores = model.trajectory_head(
            queries, batch["velocity"], batch["acceleration"], batch["command_index"]
        )
        trajectory_loss, score_loss, _ = planning_losses(
            proposals, scores, batch["trajectory"].float(), model.trajectory_head.error_scale()
        )
        return trajectory_loss + model.config.lambda_score * score_loss

    def backbone_loss():
        hidden = inner(**backbone_inputs, use_cache=False).last_hidden_state
        return hidden.float().square().mean()  # a dummy loss: gradients reach every adapter

    params = [p for p in model.parameters() if p.requires_grad]

    def step(loss_fn):
        def run():
            optimizer.zero_grad(set_to_none=True)
            with device.autocast():
                loss = loss_fn()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optimizer.step()

        return device.synced(run)

    return dict(
        zip(TRAIN_VARIANTS, (step(read_loss), step(beta_zero_loss), step(no_field_loss), step(backbone_loss)))
    )


def field_part(model, batch: dict, device: Device):
    """Decoder + five constraints alone (``bench_train.step_field_only``) on this batch's risk states."""
    with torch.no_grad(), device.autocast():
        risk = model(**{k: v for k, v in batch.items() if k != "trajectory"}).risk_hidden_states
    # bench_train.step_field_only reads the residual scale from the batch; the model holds it.
    targets = {**batch, "residual_scale": model.trajectory_head.residual_scale}
    return device.synced(lambda: step_field_only(model, targets, risk))


def measure_training(model, one_scene: dict, optimizer, device: Device, args, checkpointing: bool) -> dict:
    """Train-step figures at the largest batch up to ``args.batch`` that fits."""
    if checkpointing:
        model.gradient_checkpointing_enable()
    else:
        model.gradient_checkpointing_disable()

    def attempt(batch_size: int):
        batch = to_device(with_targets(repeat_batch(one_scene, batch_size), model.config), device.torch)
        steps = make_steps(model, batch, optimizer, device, args.max_grad_norm)
        steps["field part"] = field_part(model, batch, device)
        times = interleaved(steps, args.repeats)  # one warm-up round, then timed rounds
        memory = {name: device.peak_gib(fn) for name, fn in steps.items()}
        return prompt_tokens(batch), times, memory

    label = f"gradient checkpointing {'on' if checkpointing else 'off'}"
    batch_size, (tokens, times, memory) = largest_fitting(args.batch, label, attempt, optimizer)
    seconds = medians(times)
    variants = {
        name: {
            "step_s": seconds[name],
            "tokens_per_s": tokens / seconds[name],
            "samples_per_s": batch_size / seconds[name],
            "peak_memory_gib": memory[name],
        }
        for name in (*TRAIN_VARIANTS, "field part")
    }
    return {
        "gradient_checkpointing": checkpointing,
        "batch": batch_size,
        "tokens_per_batch": tokens,
        "variants": variants,
        "ratios": {
            "read_over_beta0": round_ratios(times, "READ", "beta 0"),
            "read_over_no_field": round_ratios(times, "READ", "no field"),
            "field_part_over_no_field": round_ratios(times, "field part", "no field"),
            # samples/s of READ over the bare backbone's = backbone time / READ time
            "read_samples_over_backbone": round_ratios(times, "backbone", "READ"),
        },
    }


def measure_full(backbone, processor, base, settings, optim_config, one_scene, device: Device, args) -> dict:
    """One optimizer step with ``llm_training=full`` and gradient checkpointing, for its memory."""
    from read_vla.training.optim import make_optimizer

    model = build_planner(backbone, processor, base, {**settings, "llm_training": "full"}).to(device.torch)
    model.gradient_checkpointing_enable()
    optimizer, _ = make_optimizer(model, optim_config)

    def attempt(batch_size: int):
        batch = to_device(with_targets(repeat_batch(one_scene, batch_size), model.config), device.torch)
        step = make_steps(model, batch, optimizer, device, args.max_grad_norm)["READ"]
        step()  # allocates the optimizer state
        times = interleaved({"full": step}, max(1, args.repeats // 2))
        return prompt_tokens(batch), times, device.peak_gib(step)

    batch_size, (tokens, times, memory) = largest_fitting(args.batch, "full fine-tuning", attempt, optimizer)
    seconds = stats.median(times["full"])
    counts = model.trainable_parameter_counts()
    return {
        "gradient_checkpointing": True,
        "batch": batch_size,
        "step_s": seconds,
        "tokens_per_s": tokens / seconds,
        "samples_per_s": batch_size / seconds,
        "peak_memory_gib": memory,
        "trainable_parameters": counts["total"],
    }


# ---------------------------------------------------------------------------- 2. planning
def measure_planning(
    model, plan_one: dict, text_one: dict, device: Device, batch_size: int, repeats: int, new_tokens: int
):
    from read_vla.model.backbone import unwrap

    backbone = unwrap(model.backbone)
    model.eval()
    plan_batch = to_device(repeat_batch(plan_one, batch_size), device.torch)
    text = to_device(repeat_batch(text_one, batch_size), device.torch)
    keys = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw")
    prefill_batch = {k: plan_batch[k] for k in keys}
    with torch.no_grad():
        measures = {
            "plan": device.synced(lambda: model(**plan_batch)),
            "prefill": device.synced(lambda: backbone(**prefill_batch, logits_to_keep=1, use_cache=False)),
            # min_new_tokens: exactly NEW_TOKENS tokens, whatever the random weights emit.
            "decode": device.synced(
                lambda: backbone.generate(
                    **text, max_new_tokens=new_tokens, min_new_tokens=new_tokens, do_sample=False
                )
            ),
        }
        try:
            times = interleaved(measures, repeats)
            memory = device.peak_gib(measures["plan"])
        finally:
            model.train()
    seconds = medians(times)
    return {
        "batch": batch_size,
        "prompt_tokens": int(plan_batch["input_ids"].shape[1]),
        "text_prompt_tokens": int(text["input_ids"].shape[1]),
        "new_tokens": new_tokens,
        "plan_s": seconds["plan"],
        "prefill_s": seconds["prefill"],
        "decode_s": seconds["decode"],
        "plan_over_prefill": round_ratios(times, "plan", "prefill"),
        "decode_over_plan": round_ratios(times, "decode", "plan"),
        "plan_peak_memory_gib": memory,
    }


# ---------------------------------------------------------------------------- 3. the field alone
QUERY_POINTS = 64  # points per sample of the query figure (bench_field's default)


def measure_field(config, device: Device, batch_size: int, repeats: int) -> dict:
    """``sample_grid`` + five constraints (fwd + bwd) and ``sample_grid`` against ``dense_field``."""
    from read_vla.field import FieldTargets, GaussianRiskField, dense_field, field_loss

    grid = config.grid
    generator = torch.Generator().manual_seed(0)
    shape = (batch_size, grid.num_slices, grid.height, grid.width)
    low, high = config.sigma_min, config.sigma_max
    weight = torch.rand(shape, generator=generator).to(device.torch)
    sigma_x = (low + (high - low) * torch.rand(shape, generator=generator)).to(device.torch)
    sigma_y = (low + (high - low) * torch.rand(shape, generator=generator)).to(device.torch)
    fake = {"input_ids": torch.zeros(batch_size, 1, dtype=torch.long)}
    target_batch = to_device(with_targets(fake, config), device.torch)
    targets = FieldTargets(
        trajectory=target_batch["trajectory"],
        velocity=torch.tensor([[5.2, 0.0]], device=device.torch).repeat(batch_size, 1),
        residual_scale=torch.full((grid.num_slices,), 2.0, device=device.torch),
        non_drivable=target_batch["non_drivable"],
        agent_occupancy=target_batch["agent_occupancy"],
    )
    params = [t.clone().requires_grad_() for t in (weight, sigma_x, sigma_y)]

    def losses(kind):
        def run():
            field = kind(grid, *params, sigma_min=low, sigma_max=high, validate=False)
            total, _ = field_loss(field, targets, config.field_loss_weights)
            total.backward()

        return run

    field = GaussianRiskField(grid, weight, sigma_x, sigma_y, low, high, validate=False)
    low_corner = torch.tensor([grid.x_min, grid.y_min])
    extent = torch.tensor([grid.x_max - grid.x_min, grid.y_max - grid.y_min])
    points = (low_corner + extent * torch.rand(batch_size, QUERY_POINTS, 2, generator=generator)).to(
        device.torch
    )
    index = torch.randint(0, grid.num_slices, (batch_size, QUERY_POINTS), generator=generator).to(
        device.torch
    )
    with torch.no_grad():
        fast, exact = field.sample_grid(), dense_field(grid, weight, sigma_x, sigma_y, dtype=torch.float32)
        error = float((fast - exact).abs().max() / exact.abs().max())
    measures = {
        "losses": device.synced(losses(GaussianRiskField)),
        "baseline losses": device.synced(losses(BaselineField)),
        "sample_grid": device.synced(lambda: field.sample_grid()),
        "dense": device.synced(lambda: dense_field(grid, weight, sigma_x, sigma_y, dtype=torch.float32)),
        "query": device.synced(lambda: field.query(points, index)),
        "dense query": device.synced(
            lambda: dense_field(grid, weight, sigma_x, sigma_y, points, index, dtype=torch.float32)
        ),
    }
    times = interleaved(measures, repeats)
    seconds = medians(times)
    return {
        "batch": batch_size,
        "grid": [grid.num_slices, grid.height, grid.width],
        "losses_fwd_bwd_s": seconds["losses"],
        "baseline_losses_fwd_bwd_s": seconds["baseline losses"],
        "baseline_over_losses": round_ratios(times, "baseline losses", "losses"),
        "query_points": QUERY_POINTS,
        "query_s": seconds["query"],
        "dense_query_s": seconds["dense query"],
        "dense_over_query": round_ratios(times, "dense query", "query"),
        "sample_grid_s": seconds["sample_grid"],
        "dense_field_s": seconds["dense"],
        "dense_over_sample_grid": round_ratios(times, "dense", "sample_grid"),
        "max_relative_error": error,
        "tolerance": field.tolerance,  # the stated truncation bound, relative to the field's maximum
        "within_bound": error <= field.tolerance,
        "losses_peak_memory_gib": device.peak_gib(measures["losses"]),
    }


# ---------------------------------------------------------------------------- main
def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", choices=("2b", "tiny"), help="default: 2b on CUDA, tiny on CPU")
    parser.add_argument("--shape-file", type=Path, default=DEFAULT_SHAPE_FILE, help="Qwen3-VL-2B config JSON")
    parser.add_argument("--device", help="default: cuda when available, else cpu")
    parser.add_argument("--batch", type=int, default=8, help="training batch (halved until it fits)")
    parser.add_argument("--plan-batch", type=int, default=16, help="second planning batch (the first is 1)")
    parser.add_argument("--field-batch", type=int, help="field section batch (default: 64 on CUDA, 4 on CPU)")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds after one warm-up round")
    parser.add_argument(
        "--decode-tokens", type=int, default=NEW_TOKENS, help="tokens the text-decoding baseline generates"
    )
    parser.add_argument("--lora-rank", type=int, default=16)
    parser.add_argument(
        "--attn", default="sdpa", help="attention implementation (sdpa, flash_attention_2, eager)"
    )
    parser.add_argument("--max-grad-norm", type=float, default=1.0)
    parser.add_argument("--skip-full", action="store_true", help="skip the full fine-tuning step")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    args = parser.parse_args(argv)
    for name in ("batch", "plan_batch", "repeats", "lora_rank", "decode_tokens"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.json is not None and args.json.exists() and not args.overwrite:
        parser.error(f"{args.json} exists; pass --overwrite to replace it")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    device = Device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    shape = args.shape or ("2b" if device.cuda else "tiny")
    if shape == "2b" and not args.shape_file.is_file():
        print(
            f"bench_gpu: error: no Qwen3-VL-2B shape file at {args.shape_file}; pass --shape-file",
            file=sys.stderr,
        )
        return 2
    field_batch = args.field_batch or (64 if device.cuda else 4)
    import peft
    import transformers

    from read_vla.training.optim import make_optimizer

    torch.manual_seed(0)
    if device.cuda:
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    settings, optim_config = planner_settings(shape, args.lora_rank, args.attn)
    result = {
        "shape": "qwen3-vl-2b" if shape == "2b" else "tiny",
        "device": device.name,
        "device_type": device.torch.type,
        "memory_kind": device.memory_kind,
        "attn_implementation": args.attn,
        "lora_rank": args.lora_rank,
        "repeats": args.repeats,
        "versions": {
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "peft": peft.__version__,
            "python": platform.python_version(),
        },
    }
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        backbone, processor, base, remap = build_backbone(
            shape, args.shape_file, Path(tmp), device, args.attn
        )
        model = build_planner(backbone, processor, base, settings).to(device.torch)
        print(f"built the {result['shape']} planner in {time.perf_counter() - start:.1f} s", flush=True)
        plan_one, text_one = scene_inputs(model, remap_config=remap)
        counts = model.trainable_parameter_counts()
        result.update(
            parameters={
                **counts,
                "trainable": counts["total"],
                "total": sum(p.numel() for p in model.parameters()),
            },
            prompt_tokens=int(plan_one["input_ids"].shape[1]),
            image_tokens=int((plan_one["mm_token_type_ids"] == 1).sum()),
        )
        optimizer, _ = make_optimizer(model, optim_config)
        result.update(train=[], planning=[], field=None, full=None, errors={})

        def attempt(name: str, fn, *fn_args):
            """Run one section; a failure is recorded (and printed) and the next section still runs."""
            print(f"{name} ...", flush=True)
            try:
                return fn(*fn_args)
            except Exception as error:  # one section's failure must not lose the others' figures
                traceback.print_exc()
                result["errors"][name] = f"{type(error).__name__}: {error}"[:500]
                if device.cuda:
                    torch.cuda.empty_cache()
                return None

        for checkpointing in (False, True):
            label = f"training, gradient checkpointing {'on' if checkpointing else 'off'}"
            run = attempt(label, measure_training, model, plan_one, optimizer, device, args, checkpointing)
            if run is not None:
                result["train"].append(run)
        optimizer.zero_grad(set_to_none=True)
        del optimizer
        for batch_size in sorted({1, args.plan_batch}):
            plan = attempt(
                f"planning at batch {batch_size}",
                measure_planning,
                *(model, plan_one, text_one, device, batch_size, args.repeats, args.decode_tokens),
            )
            if plan is not None:
                result["planning"].append(plan)
        field = attempt(
            f"field at batch {field_batch}", measure_field, model.config, device, field_batch, args.repeats
        )
        result["field"] = field
        del model, backbone
        gc.collect()
        if device.cuda:
            torch.cuda.empty_cache()
        if not args.skip_full:

            def full_step():
                parts = build_backbone(shape, args.shape_file, Path(tmp) / "full", device, args.attn)
                return measure_full(*parts[:3], settings, optim_config, plan_one, device, args)

            result["full"] = attempt("full fine-tuning step", full_step)
    result["targets"] = verdicts(result)
    print()
    print(report(result))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        partial = args.json.with_name(f".{args.json.name}.partial")
        partial.write_text(json.dumps(result, indent=2) + "\n")
        partial.replace(args.json)
        print(f"\nwrote {args.json}")
    if result["errors"]:
        print(
            f"bench_gpu: {len(result['errors'])} section(s) failed: {', '.join(result['errors'])}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
