"""Training speed, and what READ's risk field costs per training step.

    python benchmarks/bench_train.py                 # tiny preset + the real 2B shape
    python benchmarks/bench_train.py --skip-2b       # tiny only (seconds)

1. Tiny preset: samples per second of a full optimizer step (forward, backward, AdamW) at
   the preset's batch, beside how fast one process collates batches for it.
2. Field on vs off, forward + backward of one small batch, on the tiny model and on the
   real Qwen3-VL-2B architecture (``--shape``, random weights, LoRA as the 2B preset):
   - ``field on``: the planner's loss with the preset's beta (field decoder + constraints):
     the ``read`` variant of ``recipes/ablate.py``;
   - ``beta = 0``: the same model with ``beta_field = 0``, which skips the decoder and the
     field losses: the ``no_field`` control as it runs;
   - ``no field``: backbone + trajectory head + planning losses written out by hand, no
     field decoder and no field losses: the floor that the field's cost is measured against;
   - ``field part``: the field decoder and the five constraints alone, forward + backward
     from the risk hidden states. Its ratio to ``no field`` is the field's added cost,
     measured without the run-to-run noise of two whole backbone passes;
   - ``decoder part``: the field decoder alone (forward, and backward from a unit gradient
     on its outputs): ``field part - decoder part`` is what the field's math costs
     (``read_vla.field``: sampling the grid and the five constraints).
   Target: at the 2B shape the field adds at most 5% to a training step.

Times are medians over ``--repeats`` rounds after one warm-up round; each round runs every
variant once, so all of them see the same machine load. The variants with a field use the
field's compiled grid sampler (``read_vla.field.compiled_sampling``; compiled before the
timings) and repeat as ``(block)`` rows with the block-product sampler; ``--no-compile``
times the block products only.
"""

from __future__ import annotations

import argparse
import json
import statistics as stats
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SHAPE = ROOT.parent / "shared" / "qwen3_vl_2b_shape.json"


def median_time(function, repeats: int) -> float:
    function()  # warm-up: allocator, kernels, caches
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return stats.median(times)


# ---------------------------------------------------------------------------- inputs
def synthetic_rows(count: int, seed: int = 1000) -> list[dict]:
    from read_vla.data.synthetic import make_scene

    return [make_scene(seed + i) for i in range(count)]


def statistics_of(rows: list[dict]):
    import numpy as np

    from read_vla.data.dataset_statistics import compute_statistics

    return compute_statistics(
        np.stack([r["trajectory"] for r in rows]),
        np.stack([r["ego_velocity"] for r in rows]),
        np.stack([r["ego_acceleration"] for r in rows]),
        [r["command"] for r in rows],
    )


def tiny_planner(config_overrides: dict, base: Path, statistics):
    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning

    config = ReadVLAConfig(base_model_name_or_path=str(base), **config_overrides)
    stats_dict = {**statistics.to_dict(), **statistics.tensors()}
    return ReadVLAForPlanning.from_base(str(base), config, statistics=stats_dict)


def collator_for(processor, model):
    from read_vla.data.collator import ReadVLACollator

    return ReadVLACollator(processor, model.config.num_risk_tokens, model.config.num_queries)


# ---------------------------------------------------------------------------- the three step variants
def step_full(model, batch) -> None:
    model.zero_grad(set_to_none=True)
    model(**batch).loss.backward()


def backbone_states(model, batch) -> torch.Tensor:
    """The language model's last hidden states ``(B, L, d)`` for the batch."""
    return model.vision_language_model(
        input_ids=batch["input_ids"],
        attention_mask=batch["attention_mask"],
        mm_token_type_ids=batch["mm_token_type_ids"],
        pixel_values=batch["pixel_values"],
        image_grid_thw=batch["image_grid_thw"],
        use_cache=False,
    ).last_hidden_state


def decoder_inputs(model, hidden: torch.Tensor, batch) -> list:
    """What the field decoder reads: the risk states, and the image maps with ``decoder_image_view``."""
    inputs = [model._placeholder_states(hidden, batch["input_ids"], model.risk_token_ids, "risk")]
    if model.config.decoder_image_view:
        inputs.append(model._image_maps(hidden, batch["input_ids"], batch["image_grid_thw"]))
    return inputs


def step_without_field(model, batch) -> None:
    """Backbone + trajectory head + planning losses: the planner with no field and no field losses.

    A head that reads the decoder's coarse map (``head_reads_cells``) still gets it, as the
    no_field control (``beta_field = 0``) computes it: the map is the head's input, not the field.
    """
    from read_vla.model import planning_losses

    model.zero_grad(set_to_none=True)
    hidden = backbone_states(model, batch)
    queries = model._placeholder_states(hidden, batch["input_ids"], model.traj_token_ids, "trajectory")
    cells = None
    if model.config.head_reads_cells:
        cells = model.field_decoder(*decoder_inputs(model, hidden, batch), parts="coarse_map")
    proposals, scores = model.trajectory_head(
        queries, batch["velocity"], batch["acceleration"], batch["command_index"], cells
    )
    trajectory_loss, score_loss, _ = planning_losses(
        proposals, scores, batch["trajectory"].float(), model.trajectory_head.error_scale()
    )
    (trajectory_loss + model.config.lambda_score * score_loss).backward()


def step_field_only(model, batch, risk_states: torch.Tensor, image_maps=None) -> None:
    """The field decoder and the five constraints alone, on fixed risk hidden states (and image maps)."""
    from read_vla.field import FieldTargets, field_loss

    model.zero_grad(set_to_none=True)
    states = risk_states.detach().requires_grad_(True)
    field = model.field_decoder(states, image_maps)
    targets = FieldTargets(
        trajectory=batch["trajectory"].float(),
        velocity=batch["velocity"].float(),
        residual_scale=model.trajectory_head.residual_scale.float(),
        non_drivable=batch["non_drivable"],
        agent_occupancy=batch["agent_occupancy"],
    )
    total, _ = field_loss(field, targets, model.config.field_loss_weights)
    total.backward()


def step_decoder_only(model, risk_states: torch.Tensor, image_maps=None) -> None:
    """The field decoder alone: its outputs' sum backward, no sampling and no constraints."""
    model.zero_grad(set_to_none=True)
    field = model.field_decoder(risk_states.detach().requires_grad_(True), image_maps)
    (field.weight.sum() + field.sigma_x.sum() + field.sigma_y.sum()).backward()


def sampler(compiled: bool, function):
    """``function`` with the field's compiled grid sampler (``read_vla.field.compiled_sampling``) on or off."""
    from read_vla.field import compiled_sampling

    def run():
        compiled_sampling(compiled)
        try:
            return function()
        finally:
            compiled_sampling(False)

    return run


def field_costs(model, batch, repeats: int, compiled: bool = False) -> dict[str, float]:
    """Median fwd+bwd seconds of each variant, measured in interleaved rounds (same load for all).

    With ``compiled``, the variants with a field run with the compiled grid sampler, and
    ``... (block)`` rows repeat them with the block-product sampler.
    """
    with torch.no_grad():
        inputs = decoder_inputs(model, backbone_states(model, batch), batch)
    risk_states, image_maps = inputs[0], (inputs[1] if len(inputs) > 1 else None)
    beta = model.config.beta_field

    def with_beta_zero():
        model.config.beta_field = 0.0
        try:
            step_full(model, batch)
        finally:
            model.config.beta_field = beta

    variants = {
        "field on": sampler(compiled, lambda: step_full(model, batch)),
        "beta = 0": sampler(compiled, with_beta_zero),
        "no field": lambda: step_without_field(model, batch),
        "field part": sampler(compiled, lambda: step_field_only(model, batch, risk_states, image_maps)),
        "decoder part": lambda: step_decoder_only(model, risk_states, image_maps),
    }
    if compiled:
        variants["field on (block)"] = lambda: step_full(model, batch)
        variants["field part (block)"] = lambda: step_field_only(model, batch, risk_states, image_maps)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for round_index in range(repeats + 1):  # round 0 warms up
        for name, function in variants.items():
            start = time.perf_counter()
            function()
            if round_index:
                times[name].append(time.perf_counter() - start)
    return {name: stats.median(values) for name, values in times.items()}


def print_costs(title: str, times: dict[str, float]) -> float:
    """Print the table; returns the field's share of a step, ``field part / no field``."""
    floor = times["no field"]
    print(f"\n{title}")
    print(f"  {'variant':<18} {'fwd+bwd s':>10} {'vs no field':>12}")
    for name, seconds in times.items():
        print(f"  {name:<18} {seconds:>10.4f} {seconds / floor:>11.3f}x")
    if "field on (block)" in times:
        print(
            f"  READ / no_field step ratio: {times['field on'] / floor:.2f}x with the compiled sampler, "
            f"{times['field on (block)'] / floor:.2f}x with the block products"
        )
    else:
        print(f"  READ / no_field step ratio: {times['field on'] / floor:.2f}x with the block products")
    overhead = times["field part"] / floor
    math_s = times["field part"] - times["decoder part"]
    print(
        f"  the field adds {100 * overhead:.1f}% to a training step (field part alone / no field); "
        f"whole steps differ by {100 * (times['field on'] / floor - 1):+.1f}%"
    )
    print(
        f"  of the field part, the decoder takes {times['decoder part']:.4f} s and the field's math "
        f"(sampling + five constraints) {math_s:.4f} s ({100 * math_s / times['field part']:.0f}%)"
    )
    print(
        f"  ablation controls: no_field (beta = 0) step / read step = "
        f"{times['beta = 0'] / times['field on']:.3f}x"
    )
    return overhead


# ---------------------------------------------------------------------------- the 2B shape
def qwen3_vl_2b_planner(shape_path: Path, planner_overrides: dict, statistics):
    """The 2B architecture with random weights, wrapped as the 2B preset wraps it (LoRA r=16).

    Returns ``(planner, processor)``: the processor is the tiny one (its tokenizer, Qwen3-VL's
    image processor), whose vision token ids ``remap_vision_ids`` maps to the 2B vocabulary.
    """
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning
    from read_vla.testing import make_tiny_processor

    base_config = Qwen3VLConfig(**json.loads(shape_path.read_text()))
    torch.manual_seed(0)
    backbone = Qwen3VLForConditionalGeneration(base_config)
    processor = make_tiny_processor()
    config = ReadVLAConfig(base_model_name_or_path=str(shape_path), **planner_overrides)
    stats_dict = {**statistics.to_dict(), **statistics.tensors()}
    return ReadVLAForPlanning.from_backbone(backbone, processor, config, statistics=stats_dict), processor


def remap_vision_ids(batch: dict, tiny_tokenizer, base_config) -> dict:
    """Give the tiny processor's image/vision tokens the 2B vocabulary's ids (text ids fit as they are)."""
    ids = batch["input_ids"].clone()
    for token, target in (
        ("<|image_pad|>", base_config["image_token_id"]),
        ("<|vision_start|>", base_config["vision_start_token_id"]),
        ("<|vision_end|>", base_config["vision_end_token_id"]),
    ):
        ids[batch["input_ids"] == tiny_tokenizer.convert_tokens_to_ids(token)] = target
    return {**batch, "input_ids": ids}


# ---------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config", default=str(ROOT / "recipes" / "configs" / "tiny.yaml"), help="tiny preset"
    )
    parser.add_argument("--shape", default=str(DEFAULT_SHAPE), help="Qwen3-VL-2B config.json (no weights)")
    parser.add_argument("--steps", type=int, default=10, help="optimizer steps timed on the tiny preset")
    parser.add_argument(
        "--repeats", type=int, default=5, help="timed repeats per field variant (2B: --repeats-2b)"
    )
    parser.add_argument("--repeats-2b", type=int, default=3, help="timed rounds per variant at the 2B shape")
    parser.add_argument("--batch-2b", type=int, default=1, help="scenes per batch at the 2B shape")
    parser.add_argument("--skip-2b", action="store_true", help="skip the 2B-shape measurement")
    parser.add_argument(
        "--no-compile", action="store_true", help="time the block-product sampler only (no compiled sampler)"
    )
    parser.add_argument(
        "--keep-freed-memory",
        action="store_true",
        help="let glibc keep freed memory for reuse, as the recipes do on CPU (train.cpu_keep_freed_memory)",
    )
    args = parser.parse_args(argv)
    if args.keep_freed_memory:
        from read_vla.training.runtime import keep_freed_memory

        print(f"glibc keeps freed memory for reuse: {keep_freed_memory()}")

    from read_vla.testing import make_tiny_base
    from read_vla.training.config import load_config
    from read_vla.training.optim import make_optimizer

    torch.manual_seed(0)
    config = load_config(args.config)
    batch_size = config.train.per_device_batch_size
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; preset {config.preset}, batch {batch_size}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        base = make_tiny_base(Path(tmp) / "tiny_base")
        rows = synthetic_rows(max(batch_size, 8))
        statistics = statistics_of(rows)

        # ---- 1. tiny preset throughput
        model = tiny_planner(config.model.config, base, statistics)
        collator = collator_for(model.processor, model)
        batch = collator(rows[:batch_size])
        optimizer, _ = make_optimizer(model, config.optim)

        def optimizer_step():
            optimizer.zero_grad(set_to_none=True)
            model(**batch).loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.max_grad_norm)
            optimizer.step()

        compiled = not args.no_compile
        if compiled:  # compile the field's sampler outside the timings (first call)
            start = time.perf_counter()
            sampler(True, optimizer_step)()
            print(f"compiled grid sampler: first step {time.perf_counter() - start:.1f} s (compiling)")

        def steps_time(use_compiled: bool) -> float:
            sampler(use_compiled, optimizer_step)()
            start = time.perf_counter()
            for _ in range(args.steps):
                sampler(use_compiled, optimizer_step)()
            return (time.perf_counter() - start) / args.steps

        step_s = steps_time(compiled)
        collate_s = median_time(lambda: collator(rows[:batch_size]), args.repeats)
        print(f"\ntiny preset ({config.preset}): one optimizer step at batch {batch_size}")
        print(f"  training   {step_s:8.4f} s/step  {batch_size / step_s:8.1f} samples/s")
        if compiled:
            block_s = steps_time(False)
            print(
                f"  training   {block_s:8.4f} s/step with the block-product sampler ({block_s / step_s:.2f}x)"
            )
        print(f"  collating  {collate_s:8.4f} s/batch {batch_size / collate_s:8.1f} samples/s (one process)")
        print(f"  ratio      collating / training = {(batch_size / collate_s) / (batch_size / step_s):.2f}x")

        # ---- 2a. field cost on the tiny model
        print_costs(
            f"tiny model, field on vs off, batch {batch_size}",
            field_costs(model, batch, args.repeats, compiled),
        )

        # ---- 2b. field cost at the real 2B shape
        if not args.skip_2b:
            shape_path = Path(args.shape)
            if not shape_path.is_file():
                print(f"no 2B shape file at {shape_path}; pass --shape", file=sys.stderr)
                return 2
            full = load_config(ROOT / "recipes" / "configs" / "qwen3vl_2b_navsim.yaml").model.config
            full = {k: v for k, v in full.items() if k not in ("backbone_dtype", "gradient_checkpointing")}
            start = time.perf_counter()
            big, processor = qwen3_vl_2b_planner(shape_path, full, statistics)
            print(f"\nbuilt the 2B-shape planner with random weights in {time.perf_counter() - start:.0f} s")
            big_batch = remap_vision_ids(
                collator_for(processor, big)(rows[: args.batch_2b]),
                processor.tokenizer,
                json.loads(shape_path.read_text()),
            )
            length = big_batch["input_ids"].shape[1]
            overhead = print_costs(
                f"Qwen3-VL-2B shape (fp32, LoRA r=16), batch {args.batch_2b}, {length} tokens",
                field_costs(big, big_batch, args.repeats_2b, compiled),
            )
            verdict = "meets" if overhead <= 0.05 else "misses"
            print(f"  target: at most +5% at the 2B shape -> {verdict} it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
