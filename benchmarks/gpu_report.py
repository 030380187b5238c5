"""``bench_gpu.py``'s report: the targets, their verdicts on a run's ratios, and the table.

Kept beside the benchmark so ``bench_gpu.py`` reads as its measurements; ``bench_gpu.report``
and ``bench_gpu.verdicts`` are these.
"""

from __future__ import annotations

import math

TARGETS = {
    "field_share_max": 0.03,  # field decoder + five losses add at most 3% to the LoRA step
    "samples_vs_backbone_min": 0.90,  # READ reaches >= 0.9x the bare backbone's samples/s
    "plan_vs_prefill_max": 1.10,  # planning at batch 1 costs <= 1.1x one bare prefill
    "decode_vs_plan_min": 10.0,  # and is >= 10x faster than 80-token decoding
}


# ---------------------------------------------------------------------------- report
COLUMNS = f"{'section':<6} {'measure':<50} {'batch':>5} {'ms':>10} {'tokens/s':>10} {'samples/s':>9} {'peak GiB':>8}  ratio"


def table_row(section, measure, batch, seconds, tokens=None, samples=None, memory=None, ratio="") -> str:
    def num(value, width, fmt):
        return f"{'-':>{width}}" if value is None or not math.isfinite(value) else f"{value:>{width}{fmt}}"

    return (
        f"{section:<6} {measure:<50} {batch:>5} {num(seconds * 1e3, 10, '.1f')} {num(tokens, 10, ',.0f')} "
        f"{num(samples, 9, '.2f')} {num(memory, 8, '.2f')}  {ratio}".rstrip()
    )


def verdicts(result: dict) -> list[dict]:
    """The issue's targets, judged on this run's ratios (they apply to the 2B shape on a GPU)."""
    out = []
    train = {r["gradient_checkpointing"]: r for r in result["train"]}
    main = train.get(True) or train.get(False)
    if main is not None:
        share = main["ratios"]["field_part_over_no_field"]
        out.append(
            {
                "target": f"field decoder + five losses add <= 3% to the LoRA step (batch {main['batch']}, "
                f"checkpointing {'on' if main['gradient_checkpointing'] else 'off'})",
                "value": f"+{100 * share:.1f}%",
                "met": share <= TARGETS["field_share_max"],
            }
        )
        ratio = main["ratios"]["read_samples_over_backbone"]
        out.append(
            {
                "target": "READ step reaches >= 0.9x the bare backbone's samples/s",
                "value": f"{ratio:.3f}x",
                "met": ratio >= TARGETS["samples_vs_backbone_min"],
            }
        )
    plan = next((p for p in result["planning"] if p["batch"] == 1), None)
    if plan is not None:
        out.append(
            {
                "target": "planning at batch 1 costs <= 1.1x one bare prefill",
                "value": f"{plan['plan_over_prefill']:.3f}x",
                "met": plan["plan_over_prefill"] <= TARGETS["plan_vs_prefill_max"],
            }
        )
        out.append(
            {
                "target": f"planning at batch 1 is >= 10x faster than {plan['new_tokens']}-token decoding",
                "value": f"{plan['decode_over_plan']:.1f}x",
                "met": plan["decode_over_plan"] >= TARGETS["decode_vs_plan_min"],
            }
        )
    return out


def report(result: dict) -> str:
    lines = [
        f"READ VLA GPU benchmark: shape {result['shape']} on {result['device']} ({result['device_type']}), "
        f"bf16 autocast, attention {result['attn_implementation']}; torch {result['versions']['torch']}, "
        f"transformers {result['versions']['transformers']}, peft {result['versions']['peft']}",
        f"{result['parameters']['total']:,} parameters; LoRA r{result['lora_rank']} trains "
        f"{result['parameters']['trainable']:,}; prompt {result['prompt_tokens']} tokens "
        f"({result['image_tokens']} image); peak memory = {result['memory_kind']}",
        "",
        COLUMNS,
    ]
    labels = {
        "READ": "READ step (beta 1)",
        "beta 0": "beta 0 step (matched control)",
        "no field": "no field (head + planning losses)",
        "backbone": "bare backbone + dummy loss (ceiling)",
        "field part": "field part alone (decoder + 5 losses)",
    }
    for run in result["train"]:
        gc_label = "GC on" if run["gradient_checkpointing"] else "GC off"
        r = run["ratios"]
        ratios = {
            "READ": f"{r['read_over_no_field']:.3f}x no field, {r['read_over_beta0']:.3f}x beta 0",
            "backbone": f"READ samples/s {r['read_samples_over_backbone']:.3f}x of it",
            "field part": f"+{100 * r['field_part_over_no_field']:.1f}% of the no-field step",
        }
        for name, v in run["variants"].items():
            lines.append(
                table_row(
                    "train",
                    f"{labels[name]}, {gc_label}",
                    run["batch"],
                    v["step_s"],
                    None if name == "field part" else v["tokens_per_s"],
                    None if name == "field part" else v["samples_per_s"],
                    v["peak_memory_gib"],
                    ratios.get(name, ""),
                )
            )
    full = result.get("full")
    if full:
        lines.append(
            table_row(
                "full",
                "full fine-tuning step (llm_training=full), GC on",
                full["batch"],
                full["step_s"],
                full["tokens_per_s"],
                full["samples_per_s"],
                full["peak_memory_gib"],
                f"{full['trainable_parameters']:,} trainable",
            )
        )
    for plan in result["planning"]:
        b = plan["batch"]
        lines.append(
            table_row(
                "plan",
                "READ plan (one prefill + field + head)",
                b,
                plan["plan_s"],
                memory=plan["plan_peak_memory_gib"],
                ratio=f"{plan['plan_over_prefill']:.3f}x prefill",
            )
        )
        lines.append(table_row("plan", "bare backbone prefill, same tokens", b, plan["prefill_s"]))
        lines.append(
            table_row(
                "plan",
                f"text decoding, {plan['new_tokens']} new tokens, KV cache",
                b,
                plan["decode_s"],
                ratio=f"{plan['decode_over_plan']:.1f}x plan",
            )
        )
    field = result.get("field")
    if field:
        b = field["batch"]
        lines.append(
            table_row(
                "field",
                "sample_grid + five losses, fwd + bwd",
                b,
                field["losses_fwd_bwd_s"],
                memory=field["losses_peak_memory_gib"],
                ratio=f"{field['baseline_over_losses']:.2f}x faster than the row-product baseline",
            )
        )
        lines.append(table_row("field", "sample_grid, forward", b, field["sample_grid_s"]))
        lines.append(
            table_row(
                "field",
                "dense_field (exact reference, float32), forward",
                b,
                field["dense_field_s"],
                ratio=(
                    f"{field['dense_over_sample_grid']:.1f}x sample_grid (max rel. error "
                    f"{field['max_relative_error']:.1e}, {'within' if field['within_bound'] else 'OUTSIDE'} "
                    f"the bound {field['tolerance']:g}); query {field['query_points']} points/sample: "
                    f"{field['dense_over_query']:.1f}x faster than dense"
                ),
            )
        )
    for name, message in result.get("errors", {}).items():
        lines.append(f"FAILED {name}: {message}")
    lines.append("")
    scope = (
        ""
        if result["shape"] == "qwen3-vl-2b" and result["device_type"] == "cuda"
        else " (they apply to the 2B shape on a GPU)"
    )
    lines.append(f"targets{scope}:")
    for v in result["targets"]:
        lines.append(f"  {'meets ' if v['met'] else 'MISSES'}  {v['target']}: {v['value']}")
    return "\n".join(lines)
