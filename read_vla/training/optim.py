"""AdamW with a learning rate per parameter group, and the warmup + cosine schedule.

Trainable parameters are sorted into five groups by name, so that LoRA adapters, the
placeholder token rows, the READ heads and the vision tower can each take their own rate:

| group | parameters | rate |
| --- | --- | --- |
| `lora` | peft LoRA matrices (`lora_A`, `lora_B`, `lora_embedding_*`, `lora_magnitude_*`) | `optim.lr_lora` |
| `token_rows` | peft trainable token rows (`trainable_tokens_*`) | `optim.lr_token_rows` |
| `heads` | field decoder and trajectory head | `optim.lr_heads` |
| `vision` | vision tower and merger, when trained | `optim.lr_vision` |
| `base` | everything else that trains (full fine-tuning of the LLM) | `optim.lr` |

A group rate left null falls back to ``optim.lr``; a rate of 0 freezes the group (its
parameters are left out of the optimizer, and a message says so).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import torch

from .config import OptimConfig, ScheduleConfig

GROUPS = ("lora", "token_rows", "heads", "vision", "base")

# Name fragments that decide a parameter's group, checked in this order (first match wins).
GROUP_PATTERNS: dict[str, tuple[str, ...]] = {
    "lora": ("lora_A", "lora_B", "lora_embedding_A", "lora_embedding_B", "lora_magnitude_vector"),
    "token_rows": ("trainable_tokens_delta", "trainable_tokens_original"),
    "heads": ("field_decoder.", "trajectory_head.", "action_head."),
    "vision": ("visual.",),
}


def parameter_group(name: str) -> str:
    """The group (one of ``GROUPS``) of a parameter from its qualified name."""
    for group, patterns in GROUP_PATTERNS.items():
        if any(p in name for p in patterns):
            return group
    return "base"


def _group_lr(config: OptimConfig, group: str) -> float:
    rate = {
        "lora": config.lr_lora,
        "token_rows": config.lr_token_rows,
        "heads": config.lr_heads,
        "vision": config.lr_vision,
        "base": None,
    }[group]
    return config.lr if rate is None else rate


def _decays(name: str, parameter: torch.Tensor, group: str) -> bool:
    # Weight decay pulls towards zero: right for matrices, wrong for biases, norm gains and
    # embedding rows (a decayed placeholder row drifts towards the origin, not towards "unused").
    return parameter.ndim >= 2 and group != "token_rows" and not name.endswith(".bias")


@dataclass
class GroupSummary:
    """What one optimizer parameter group holds (for the start-of-run table)."""

    name: str  # e.g. "heads" or "heads/no_decay"
    num_tensors: int
    num_parameters: int
    lr: float
    weight_decay: float


def build_param_groups(
    named_parameters: Iterable[tuple[str, torch.nn.Parameter]], config: OptimConfig
) -> tuple[list[dict], list[GroupSummary], list[str]]:
    """Sort trainable parameters into optimizer groups.

    Args:
        named_parameters: ``model.named_parameters()``; frozen ones (``requires_grad=False``)
            are skipped.
        config: learning rates and weight decay.

    Returns:
        ``(groups, summary, frozen_groups)``: the torch param-group dicts (each with ``name``,
        ``params``, ``lr``, ``weight_decay``), one summary row per group, and the names of
        groups left out because their rate is 0.

    Raises:
        ValueError: when nothing is left to train.
    """
    buckets: dict[tuple[str, bool], list[torch.nn.Parameter]] = {}
    seen: set[int] = set()
    for name, parameter in named_parameters:
        if not parameter.requires_grad or id(parameter) in seen:
            continue
        seen.add(id(parameter))  # tied weights appear under several names
        group = parameter_group(name)
        buckets.setdefault((group, _decays(name, parameter, group)), []).append(parameter)
    groups, summary, frozen = [], [], []
    for group in GROUPS:
        lr = _group_lr(config, group)
        for decay in (True, False):
            params = buckets.get((group, decay))
            if not params:
                continue
            if lr == 0:
                for p in params:
                    p.requires_grad_(False)
                if group not in frozen:
                    frozen.append(group)
                continue
            label = group if decay else f"{group}/no_decay"
            weight_decay = config.weight_decay if decay else 0.0
            groups.append({"name": label, "params": params, "lr": lr, "weight_decay": weight_decay})
            summary.append(GroupSummary(label, len(params), sum(p.numel() for p in params), lr, weight_decay))
    if not groups:
        raise ValueError(
            "no trainable parameters: every parameter is frozen or its group's learning rate is 0; "
            "check model.config (what trains) and optim.lr_*"
        )
    return groups, summary, frozen


def make_optimizer(
    model: torch.nn.Module, config: OptimConfig
) -> tuple[torch.optim.AdamW, list[GroupSummary]]:
    """AdamW over ``model``'s trainable parameters with one group per (group, decay) pair."""
    groups, summary, _ = build_param_groups(model.named_parameters(), config)
    optimizer = torch.optim.AdamW(groups, lr=config.lr, betas=tuple(config.betas), eps=config.eps)
    return optimizer, summary


# ---------------------------------------------------------------------------- schedule
def warmup_steps(config: ScheduleConfig, total_steps: int) -> int:
    """Warmup length in optimizer steps: ``warmup_steps``, or ``warmup_ratio * total_steps``."""
    if config.warmup_steps is not None:
        return min(config.warmup_steps, total_steps)
    return int(round(config.warmup_ratio * total_steps))


def lr_multiplier(
    step: int, total_steps: int, warmup: int, name: str = "cosine", min_lr_ratio: float = 0.0
) -> float:
    """Factor on each group's rate for the update of optimizer step ``step`` (0-based).

    Linear warmup ``(step + 1) / warmup`` over the first ``warmup`` steps (so the first
    update is not wasted at rate 0), then either constant 1 or a half cosine from 1 at the
    end of warmup down to ``min_lr_ratio`` at ``total_steps``.
    """
    if step < warmup:
        return (step + 1) / warmup
    if name == "constant":
        return 1.0
    progress = (step - warmup) / max(1, total_steps - warmup)
    progress = min(max(progress, 0.0), 1.0)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_scheduler(
    optimizer: torch.optim.Optimizer, config: ScheduleConfig, total_steps: int
) -> torch.optim.lr_scheduler.LambdaLR:
    """``LambdaLR`` applying ``lr_multiplier``; call ``step()`` once per optimizer step."""
    warmup = warmup_steps(config, total_steps)

    def multiplier(step: int) -> float:
        return lr_multiplier(step, total_steps, warmup, config.name, config.min_lr_ratio)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, multiplier)
