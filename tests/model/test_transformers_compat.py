"""Activation checkpointing under both transformers 5.x names (5.17 on GPU images has only the old one)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from read_vla.model import ReadVLAForPlanning
from read_vla.model.backbone import disable_activation_checkpointing, enable_activation_checkpointing

from .conftest import make_batch, small_config


class OldNames(nn.Module):
    """What transformers 5.17 offers: only ``gradient_checkpointing_enable/disable``."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = []

    def gradient_checkpointing_enable(self, gradient_checkpointing_kwargs=None, **kwargs):
        self.calls.append(("enable", gradient_checkpointing_kwargs, kwargs))

    def gradient_checkpointing_disable(self):
        self.calls.append(("disable",))


class NewNames(OldNames):
    """Later 5.x: ``activation_checkpointing_*``, with the old names deprecated."""

    def activation_checkpointing_enable(self, activation_checkpointing_kwargs=None, **kwargs):
        self.calls.append(("new enable", activation_checkpointing_kwargs, kwargs))

    def activation_checkpointing_disable(self):
        self.calls.append(("new disable",))

    def gradient_checkpointing_enable(self, *args, **kwargs):
        raise AssertionError("the deprecated name must not be used when the new one exists")


@pytest.mark.parametrize(
    "module, expected",
    [
        (OldNames, [("enable", {"use_reentrant": False}, {"every_n_layers": 2}), ("disable",)]),
        (NewNames, [("new enable", {"use_reentrant": False}, {"every_n_layers": 2}), ("new disable",)]),
    ],
)
def test_either_name_is_called_with_the_same_arguments(module, expected):
    model = module()
    enable_activation_checkpointing(
        model, activation_checkpointing_kwargs={"use_reentrant": False}, every_n_layers=2
    )
    disable_activation_checkpointing(model)
    assert model.calls == expected


def test_planner_toggles_checkpointing_and_still_trains(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config(gradient_checkpointing=True))
    inner = model.vision_language_model.language_model
    assert inner.gradient_checkpointing
    batch = make_batch(model.processor, model.config, batch_size=2)
    model(**batch).loss.backward()
    model.gradient_checkpointing_disable()
    assert not inner.gradient_checkpointing
    model.gradient_checkpointing_enable()
    assert inner.gradient_checkpointing
    model.zero_grad(set_to_none=True)
    model(**batch).loss.backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    assert torch.isfinite(model(**batch).loss)
