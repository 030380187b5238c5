"""Planning latency of the READ VLA planner against a bare prefill and against text decoding.

For one scene (one front image, the project's prompt) it times, on the same backbone:

- **plan**: ``ReadVLAForPlanning.forward`` -- one prefill, then the field decoder and the
  trajectory head (what ``Planner.plan`` runs after collation);
- **(a) bare prefill**: the backbone alone on the same token ids (``logits_to_keep=1``);
- **(b) text decoding**: the prompt without placeholders, then 80 generated tokens (the
  length of 8 waypoints written as text), greedy, with the KV cache.

It prints the ratios plan / prefill (target at the 2B shape: <= 1.10) and decoding / plan
(target >= 3.5), trainable parameters with LoRA, and peak memory (process RSS) after
planning and after one training step. Two shapes:

- ``tiny``: the random checkpoint of ``read_vla.testing`` (about 0.3 M parameters);
- ``2b``: the real Qwen3-VL-2B architecture (``qwen3_vl_2b_shape.json``, 2.13 B parameters)
  with random float32 weights, built in seconds without running the default initialisers.
  Prompt tokens come from the tiny offline tokenizer (no download); the vision tokens are
  remapped to the 2B ids, and a 512 x 288 image gives Qwen3-VL's 144 image tokens.

Usage::

    .venv/bin/python benchmarks/bench_planning.py                    # both shapes
    .venv/bin/python benchmarks/bench_planning.py --shape tiny --repeats 5
    .venv/bin/python benchmarks/bench_planning.py --shape 2b --shape-file ../shared/qwen3_vl_2b_shape.json

The three measures run round-robin ``--repeats`` times after one warm-up each; times are
medians and ratios are medians of the per-round ratios, so each ratio compares runs made
under the same machine load. Absolute times still vary on a machine shared with other jobs.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from read_vla.data.collator import ReadVLACollator
from read_vla.data.prompt import build_messages, render_prompt
from read_vla.model import ReadVLAConfig, ReadVLAForPlanning
from read_vla.model.backbone import unwrap
from read_vla.testing import QWEN_SPECIAL_TOKENS, make_tiny_base, make_tiny_processor

DEFAULT_SHAPE_FILE = Path(__file__).resolve().parents[2] / "shared" / "qwen3_vl_2b_shape.json"
NEW_TOKENS = 80  # 8 waypoints as text, about 10 tokens each
IMAGE_SIZE = (512, 288)  # width, height: 144 image tokens at patch 16, merge 2


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def interleaved(measures: dict, repeats: int) -> dict[str, list[float]]:
    """Wall times of each measure, run round-robin ``repeats`` times after one warm-up each.

    Interleaving makes every round see the same machine load, so per-round ratios stay
    meaningful on a machine shared with other jobs.
    """
    for fn in measures.values():
        fn()
    times = {name: [] for name in measures}
    for _ in range(repeats):
        for name, fn in measures.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return times


# ---------------------------------------------------------------------------- backbones
def tiny_backbone(workdir: Path):
    from transformers import AutoProcessor, Qwen3VLForConditionalGeneration

    base = make_tiny_base(workdir / "tiny-base")
    return (
        Qwen3VLForConditionalGeneration.from_pretrained(base),
        AutoProcessor.from_pretrained(base),
        str(base),
    )


def qwen2b_backbone(shape_file: Path):
    """Qwen3-VL-2B's architecture with random float32 weights (std 0.02, norms 1)."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.initialization import no_init_weights

    config = Qwen3VLConfig(**json.loads(Path(shape_file).read_text()))
    with no_init_weights():
        model = Qwen3VLForConditionalGeneration(config)
    model.tie_weights()  # the LM head shares the embedding table, as in the released model
    generator = torch.Generator().manual_seed(0)
    bound = 0.02 * 3**0.5  # uniform with std 0.02: cheap to draw for 2 B weights
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if parameter.dim() == 1:
                parameter.fill_(1.0 if "norm" in name else 0.0)
            else:
                parameter.uniform_(-bound, bound, generator=generator)
    return model.eval(), config


def remap_ids(batch: dict, processor, config) -> dict:
    """Give the tiny tokenizer's vision tokens the ids of the 2B config (other ids fit its vocab)."""
    tokenizer = processor.tokenizer
    mapping = {
        tokenizer.convert_tokens_to_ids("<|image_pad|>"): config.image_token_id,
        tokenizer.convert_tokens_to_ids("<|video_pad|>"): config.video_token_id,
        tokenizer.convert_tokens_to_ids("<|vision_start|>"): config.vision_start_token_id,
        tokenizer.convert_tokens_to_ids("<|vision_end|>"): config.vision_end_token_id,
    }
    ids = batch["input_ids"].clone()
    for old, new in mapping.items():
        ids[batch["input_ids"] == old] = new
    return {**batch, "input_ids": ids}


# ---------------------------------------------------------------------------- inputs
def scene_inputs(planner, remap_config=None):
    """``(plan batch, text-decoding inputs)`` for one synthetic front image."""
    rng = np.random.default_rng(0)
    image = Image.fromarray(rng.integers(0, 256, (IMAGE_SIZE[1], IMAGE_SIZE[0], 3), dtype=np.uint8))
    config = planner.config
    collator = ReadVLACollator(
        planner.processor,
        config.num_risk_tokens,
        config.num_queries,
        grid=config.grid,
        min_pixels=IMAGE_SIZE[0] * IMAGE_SIZE[1],
        max_pixels=IMAGE_SIZE[0] * IMAGE_SIZE[1],
        with_targets=False,
    )
    row = {"image": image, "command": "turn left", "ego_velocity": [5.2, 0.0], "ego_acceleration": [0.3, 0.0]}
    batch = collator([row])
    messages = build_messages("turn left", (5.2, 0.0), (0.3, 0.0), config.num_risk_tokens, config.num_queries)
    context = render_prompt(planner.processor, messages)
    context = context[: context.index("<|risk_0|>")]  # the same prompt, answer left to generate
    text = dict(planner.processor(text=[context], images=[collator.resize(image)], return_tensors="pt"))
    if remap_config is not None:
        batch, text = (
            remap_ids(batch, planner.processor, remap_config),
            remap_ids(text, planner.processor, remap_config),
        )
    return batch, text


def training_batch(batch: dict, config: ReadVLAConfig) -> dict:
    grid, K = config.grid, config.num_poses
    t = torch.tensor(config.pose_times)
    trajectory = torch.stack([5.2 * t, 0.05 * t**2, 0.02 * t], dim=-1)[None]
    non_drivable = torch.zeros(1, grid.height, grid.width, dtype=torch.bool)
    non_drivable[:, :, :20] = True
    agents = torch.zeros(1, K, grid.height, grid.width, dtype=torch.bool)
    agents[:, :, 20:25, 30:33] = True
    return {
        **batch,
        "trajectory": trajectory,
        "non_drivable": non_drivable,
        "agent_occupancy": agents,
    }


# ---------------------------------------------------------------------------- one shape
def run_shape(name: str, planner, batch: dict, text: dict, repeats: int, train_step: bool) -> dict:
    backbone = unwrap(planner.backbone)  # LoRA layers stay injected: the same weights everywhere
    planner.eval()
    tokens = batch["input_ids"].shape[1]
    plan_inputs = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw")
    prefill_batch = {k: batch[k] for k in plan_inputs}
    with torch.no_grad():
        times = interleaved(
            {
                "plan": lambda: planner(**batch),
                "prefill": lambda: backbone(**prefill_batch, logits_to_keep=1, use_cache=False),
                # min_new_tokens: exactly NEW_TOKENS tokens, whatever the random weights emit.
                "decode": lambda: backbone.generate(
                    **text, max_new_tokens=NEW_TOKENS, min_new_tokens=NEW_TOKENS, do_sample=False
                ),
            },
            repeats,
        )
    plan, prefill, decode = (statistics.median(times[k]) for k in ("plan", "prefill", "decode"))
    rounds = list(zip(times["plan"], times["prefill"], times["decode"]))
    memory_plan = peak_rss_gib()
    result = {
        "shape": name,
        "prompt_tokens": tokens,
        "text_prompt_tokens": text["input_ids"].shape[1],
        "image_tokens": int((batch["mm_token_type_ids"] == 1).sum()),
        "plan_s": plan,
        "prefill_s": prefill,
        "decode_s": decode,
        # Medians of the per-round ratios (each round ran all three back to back).
        "plan_over_prefill": statistics.median(p / q for p, q, _ in rounds),
        "decode_over_plan": statistics.median(d / p for p, _, d in rounds),
        "trainable": planner.trainable_parameter_counts(),
        "total_parameters": sum(p.numel() for p in planner.parameters()),
        "peak_rss_after_planning_gib": memory_plan,
    }
    if train_step:
        planner.train()
        start = time.perf_counter()
        output = planner(**training_batch(batch, planner.config))
        output.loss.backward()
        result["train_step_s"] = time.perf_counter() - start
        result["peak_rss_after_train_step_gib"] = peak_rss_gib()
        planner.zero_grad(set_to_none=True)
    return result


def report(result: dict) -> None:
    t = result["trainable"]
    print(
        f"\n== {result['shape']}: {result['total_parameters'] / 1e6:.1f} M parameters, "
        f"{result['prompt_tokens']} prompt tokens ({result['image_tokens']} image), "
        f"text prompt {result['text_prompt_tokens']} + {NEW_TOKENS} generated"
    )
    print(f"  plan (prefill + field decoder + action head)  {result['plan_s']:8.3f} s")
    print(
        f"  (a) bare backbone prefill, same tokens        {result['prefill_s']:8.3f} s"
        f"   plan / prefill = {result['plan_over_prefill']:.3f}x  (target <= 1.10x)"
    )
    print(
        f"  (b) text decoding, {NEW_TOKENS} new tokens              {result['decode_s']:8.3f} s"
        f"   decoding / plan = {result['decode_over_plan']:.2f}x  (target >= 3.5x)"
    )
    print(
        f"  trainable: {t['total']:,} = LoRA {t['lora']:,} + token rows {t['token_rows']:,} + "
        f"field decoder {t['field_decoder']:,} + trajectory head {t['trajectory_head']:,}"
        + (f" + backbone {t['backbone']:,}" if t["backbone"] else "")
    )
    print(f"  peak RSS after planning {result['peak_rss_after_planning_gib']:.2f} GiB", end="")
    if "train_step_s" in result:
        print(
            f", after one training step (B=1) {result['peak_rss_after_train_step_gib']:.2f} GiB "
            f"({result['train_step_s']:.1f} s forward + backward)"
        )
    else:
        print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", choices=("tiny", "2b", "both"), default="both")
    parser.add_argument("--shape-file", type=Path, default=DEFAULT_SHAPE_FILE, help="Qwen3-VL-2B config JSON")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per measure (median)")
    parser.add_argument("--lora-rank", type=int, default=16)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--no-train-step", action="store_true", help="skip the training-step memory figure")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, repeats {args.repeats}")
    config = ReadVLAConfig(lora_rank=args.lora_rank, lora_alpha=2.0 * args.lora_rank)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        if args.shape in ("tiny", "both"):
            backbone, processor, base = tiny_backbone(Path(tmp))
            tiny = ReadVLAConfig(**{**config.to_diff_dict(), "base_model_name_or_path": base})
            planner = ReadVLAForPlanning.from_backbone(backbone, processor, tiny)
            batch, text = scene_inputs(planner)
            results.append(run_shape("tiny", planner, batch, text, args.repeats, not args.no_train_step))
            report(results[-1])
            del planner, backbone
        if args.shape in ("2b", "both"):
            start = time.perf_counter()
            backbone, backbone_config = qwen2b_backbone(args.shape_file)
            built = time.perf_counter() - start
            processor = make_tiny_processor()
            assert all(t in processor.tokenizer.get_vocab() for t in QWEN_SPECIAL_TOKENS)
            shaped = ReadVLAConfig(
                **{**config.to_diff_dict(), "base_model_name_or_path": str(args.shape_file)}
            )
            planner = ReadVLAForPlanning.from_backbone(backbone, processor, shaped)
            batch, text = scene_inputs(planner, remap_config=backbone_config)
            print(f"\n(2B backbone with random weights built in {built:.1f} s)")
            results.append(
                run_shape("qwen3-vl-2b", planner, batch, text, args.repeats, not args.no_train_step)
            )
            report(results[-1])


if __name__ == "__main__":
    main()
