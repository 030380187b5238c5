"""Parameter groups with their own rates, the warmup + cosine schedule, and the data stream."""

import math

import pytest
import torch

from read_vla.training.config import OptimConfig, ScheduleConfig
from read_vla.training.optim import (
    build_param_groups,
    lr_multiplier,
    make_optimizer,
    make_scheduler,
    parameter_group,
)
from read_vla.training.sampling import StreamBatchSampler


@pytest.mark.parametrize(
    ("name", "group"),
    [
        (
            "backbone.base_model.model.model.language_model.layers.0.self_attn.q_proj.lora_A.default.weight",
            "lora",
        ),
        (
            "backbone.base_model.model.model.language_model.embed_tokens.token_adapter.trainable_tokens_delta.default",
            "token_rows",
        ),
        ("field_decoder.blocks.0.conv.weight", "heads"),
        ("trajectory_head.mlp.0.bias", "heads"),
        ("backbone.base_model.model.model.visual.merger.linear_fc1.weight", "vision"),
        ("backbone.model.language_model.layers.1.mlp.up_proj.weight", "base"),
    ],
)
def test_parameter_group_by_name(name, group):
    assert parameter_group(name) == group


class Named(torch.nn.Module):
    """Parameters whose names look like the planner's, to check grouping end to end."""

    def __init__(self) -> None:
        super().__init__()
        self.lora_A = torch.nn.Linear(4, 2, bias=False)
        self.trainable_tokens_delta = torch.nn.Parameter(torch.zeros(3, 4))
        self.field_decoder = torch.nn.Linear(4, 4)
        self.visual = torch.nn.Linear(4, 4)
        self.other = torch.nn.Linear(4, 4)
        self.frozen = torch.nn.Linear(4, 4)
        self.frozen.requires_grad_(False)


def test_groups_take_their_rates_and_skip_frozen():
    config = OptimConfig(
        lr=1.0, lr_lora=2.0, lr_token_rows=3.0, lr_heads=4.0, lr_vision=None, weight_decay=0.1
    )
    groups, summary, frozen = build_param_groups(Named().named_parameters(), config)
    rates = {g["name"]: (g["lr"], g["weight_decay"], sum(p.numel() for p in g["params"])) for g in groups}
    assert rates == {
        "lora": (2.0, 0.1, 8),
        "token_rows/no_decay": (3.0, 0.0, 12),
        "heads": (4.0, 0.1, 16),
        "heads/no_decay": (4.0, 0.0, 4),  # the bias
        "vision": (1.0, 0.1, 16),  # null rate falls back to lr
        "vision/no_decay": (1.0, 0.0, 4),
        "base": (1.0, 0.1, 16),
        "base/no_decay": (1.0, 0.0, 4),
    }
    assert frozen == [] and len(summary) == len(groups)
    assert sum(s.num_parameters for s in summary) == 80  # frozen layer's 20 excluded


def test_zero_rate_freezes_a_group():
    model = Named()
    groups, _, frozen = build_param_groups(model.named_parameters(), OptimConfig(lr_vision=0.0))
    assert frozen == ["vision"]
    assert not model.visual.weight.requires_grad
    assert all("vision" not in g["name"] for g in groups)
    everything = OptimConfig(lr=1.0, lr_lora=0.0, lr_token_rows=0.0, lr_heads=0.0, lr_vision=0.0)
    model = Named()
    model.other.requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable parameters"):
        build_param_groups(model.named_parameters(), everything)


def test_warmup_then_cosine_closed_form():
    # 2 warmup steps, then a half cosine over the 8 remaining steps from 1 down toward 0.1:
    # step 2 is its top, step 6 its middle (0.1 + 0.9 / 2), steps 4 and 8 at cos = +-1/sqrt(2).
    values = [lr_multiplier(s, 10, 2, "cosine", 0.1) for s in range(10)]
    half = 0.45 / math.sqrt(2.0)
    expected = [0.5, 1.0, 1.0, None, 0.55 + half, None, 0.55, None, 0.55 - half, None]
    for step, value in enumerate(expected):
        if value is not None:
            assert values[step] == pytest.approx(value, abs=1e-9), step
    assert values[9] == pytest.approx(0.1342542, abs=1e-6)  # progress 7/8: 0.55 - 0.45 cos(pi / 8)
    assert all(a > b for a, b in zip(values[2:], values[3:]))  # strictly decreasing after warmup
    assert lr_multiplier(5, 10, 0, "constant") == 1.0
    assert lr_multiplier(1, 10, 4, "constant") == 0.5  # warmup applies to a constant schedule too
    assert lr_multiplier(12, 10, 2, "cosine", 0.1) == pytest.approx(0.1)  # past the end: the floor


def test_scheduler_drives_every_group():
    model = Named()
    optimizer, _ = make_optimizer(model, OptimConfig(lr=1.0, lr_heads=4.0))
    scheduler = make_scheduler(optimizer, ScheduleConfig(warmup_steps=2, min_lr_ratio=0.0), total_steps=6)
    seen = []
    for _ in range(6):
        seen.append({g["name"]: g["lr"] for g in optimizer.param_groups})
        optimizer.step()
        scheduler.step()
    assert seen[0]["heads"] == pytest.approx(2.0) and seen[0]["base"] == pytest.approx(0.5)
    assert seen[1]["heads"] == pytest.approx(4.0)
    assert seen[5]["heads"] == pytest.approx(2.0 - math.sqrt(2.0))  # 4 (1 + cos(3 pi / 4)) / 2


def test_stream_covers_each_epoch_once_and_splits_across_processes():
    one = StreamBatchSampler(10, per_device_batch_size=4, seed=3, num_batches=5)
    batches = list(one)
    flat = [i for b in batches for i in b]
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:20]) == list(range(10))
    assert flat[:10] != flat[10:20]  # a fresh permutation per epoch
    ranks = [
        StreamBatchSampler(10, 2, num_processes=2, process_index=r, seed=3, num_batches=5) for r in (0, 1)
    ]
    for index, batch in enumerate(batches):
        assert ranks[0].micro_batch(index) + ranks[1].micro_batch(index) == batch


def test_stream_resumes_at_a_sample_position():
    straight = StreamBatchSampler(7, 3, seed=0, num_batches=6)
    resumed = StreamBatchSampler(7, 3, seed=0, start_sample=9, num_batches=3)
    assert list(resumed) == list(straight)[3:]
    # With another batch size the same samples still follow.
    regrouped = StreamBatchSampler(7, 1, seed=0, start_sample=9, num_batches=9)
    assert [i for b in regrouped for i in b] == [i for b in list(straight)[3:] for i in b]
