"""bf16 on CPU: autocast training steps, engines that store the heads in bf16, checkpoint dtypes."""

from __future__ import annotations

import pytest
import torch
from safetensors import safe_open

from read_vla.model import ReadVLAForPlanning
from read_vla.model.precision import Float32Conv2d, Float32GroupNorm, Float32LayerNorm, Float32Linear
from read_vla.training.checkpoint import load_trainable_state, trainable_state_dict

from .conftest import make_batch, small_config


def _planner(tiny_base, **overrides):
    settings = {"backbone_dtype": "bfloat16", "llm_training": "lora", "train_merger": True}
    settings.update(overrides)
    return ReadVLAForPlanning.from_base(tiny_base, small_config(**settings))


def _step(model, batch, autocast: bool):
    model.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        out = model(**batch)
    out.loss.backward()
    return out


def _nudge(model, scale: float = 0.05) -> None:
    """One plain gradient step: moves LoRA's B off zero, where A's gradient vanishes."""
    with torch.no_grad():
        for p in model.parameters():
            if p.grad is not None:
                p.sub_(scale * p.grad.to(p.dtype))


def _trainable(model):
    return {n: p for n, p in model.named_parameters() if p.requires_grad}


def test_lora_bf16_autocast_step_trains_every_part_in_float32(tiny_base):
    model = _planner(tiny_base)
    trainable = _trainable(model)
    assert trainable and all(p.dtype == torch.float32 for p in trainable.values())
    # The frozen language model stays bf16; the vision tower, whose merger trains, is widened whole.
    for name, parameter in model.named_parameters():
        if ".language_model." in name and not parameter.requires_grad:
            assert parameter.dtype == torch.bfloat16, name
        if ".visual." in name:
            assert parameter.dtype == torch.float32, name
    batch = make_batch(model.processor, model.config, batch_size=2)
    out = _step(model, batch, autocast=True)
    # The field and the heads compute in float32 under autocast (the design), the loss too.
    for tensor in (out.loss, out.field_weight, out.field_sigma_x, out.proposals, out.scores):
        assert tensor.dtype == torch.float32
    assert all(torch.isfinite(v) for v in out.loss_dict.values())
    _nudge(model)
    _step(model, batch, autocast=True)
    for name, parameter in trainable.items():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
        assert parameter.grad.dtype == torch.float32, name
    names = list(trainable)
    for part in (
        "lora_A",
        "lora_B",
        "trainable_tokens_delta",
        "visual.merger.",
        "field_decoder.",
        "trajectory_head.",
    ):
        assert any(part in n for n in names), part


def test_full_mode_keeps_float32_master_weights_of_a_bf16_backbone(tiny_base, tmp_path):
    model = _planner(tiny_base, llm_training="full", train_merger=False)
    trainable = _trainable(model)
    language = [n for n in trainable if ".language_model." in n]
    assert language and all(trainable[n].dtype == torch.float32 for n in language)
    # An update of 1e-5 survives in float32 storage (in bf16 a weight near 0.02 would not move).
    weight = trainable[language[0]]
    before = weight.detach().clone()
    with torch.no_grad():
        weight.add_(1e-5)
    assert not torch.equal(weight, before)
    visual = [p for n, p in model.named_parameters() if ".visual." in n]
    assert all(p.dtype == torch.bfloat16 and not p.requires_grad for p in visual)
    batch = make_batch(model.processor, model.config, batch_size=2)
    for autocast in (True, False):  # mixed storage also runs without autocast
        out = _step(model, batch, autocast=autocast)
        assert torch.isfinite(out.loss)
    assert all(p.grad is not None for p in trainable.values())

    # The export keeps the trained float32 language model and the frozen bf16 vision tower;
    # loaded for inference the backbone takes the configured bf16, for training float32 again.
    model.save_pretrained(tmp_path / "planner")
    assert _file_dtypes(tmp_path / "planner" / "backbone" / "model.safetensors") == {
        torch.float32,
        torch.bfloat16,
    }
    frozen = ReadVLAForPlanning.from_pretrained(tmp_path / "planner")
    assert {p.dtype for n, p in frozen.named_parameters() if ".language_model." in n} == {torch.bfloat16}
    again = ReadVLAForPlanning.from_pretrained(tmp_path / "planner", is_trainable=True)
    assert {p.dtype for n, p in again.named_parameters() if ".language_model." in n} == {torch.float32}


def test_planner_stored_whole_in_bf16_still_computes_the_field_in_float32(tiny_base):
    """DeepSpeed's bf16 mode calls module.bfloat16() on the planner (heads included)."""
    reference = _planner(tiny_base, backbone_dtype="float32", train_merger=False)
    batch = make_batch(reference.processor, reference.config, batch_size=2)
    with torch.no_grad():
        expected = reference(**batch)
    model = reference.to(torch.bfloat16)
    out = _step(model, batch, autocast=False)
    assert out.field_weight.dtype == torch.float32 and out.proposals.dtype == torch.float32
    assert torch.isfinite(out.loss)
    # bf16 weights and backbone: close to the float32 planner, not equal.
    torch.testing.assert_close(out.loss, expected.loss, rtol=0.05, atol=0.05)
    for name, parameter in model.named_parameters():
        if name.startswith(("field_decoder.", "trajectory_head.")):
            assert parameter.dtype == torch.bfloat16
            assert parameter.grad is not None and parameter.grad.dtype == torch.bfloat16, name
    assert all(v.dtype == torch.float32 for v in model.statistics.values())


@pytest.mark.parametrize(
    "make, x",
    [
        (lambda: Float32Linear(6, 5), torch.randn(3, 6)),
        (lambda: Float32Conv2d(4, 3, kernel_size=3, padding=1), torch.randn(2, 4, 5, 5)),
        (lambda: Float32LayerNorm(6), torch.randn(3, 6)),
        (lambda: Float32GroupNorm(2, 4), torch.randn(2, 4, 3, 3)),
    ],
)
def test_float32_layers_widen_bf16_weights_and_inputs(make, x):
    torch.manual_seed(0)
    layer = make()
    plain = getattr(torch.nn, type(layer).__name__.removeprefix("Float32"))
    assert isinstance(layer, plain)  # state-dict keys and loading are the plain layer's
    with torch.no_grad():  # non-trivial affine weights for the norms
        for p in layer.parameters():
            p.add_(0.1 * torch.randn_like(p))
    reference = layer(x)
    layer.to(torch.bfloat16)
    widened = {n: p.detach().float() for n, p in layer.named_parameters()}
    out = layer(x.to(torch.bfloat16))
    assert out.dtype == torch.float32
    expected = torch.func.functional_call(layer.float(), widened, (x.to(torch.bfloat16).float(),))
    layer.to(torch.bfloat16)
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(out, reference, rtol=0.05, atol=0.05)
    out.sum().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.bfloat16 for p in layer.parameters())


def _file_dtypes(path) -> set[torch.dtype]:
    with safe_open(str(path), "pt") as handle:
        return {handle.get_tensor(k).dtype for k in handle.keys()}


def test_checkpoints_keep_their_dtypes(tiny_base, tmp_path):
    model = _planner(tiny_base)
    batch = make_batch(model.processor, model.config, batch_size=2)
    _step(model, batch, autocast=True)
    _nudge(model)  # trained values, not the initial ones

    # Training checkpoint: trainable tensors in float32, restored bit for bit.
    state = trainable_state_dict(model)
    assert state and all(t.dtype == torch.float32 for t in state.values())
    fresh = _planner(tiny_base)
    load_trainable_state(fresh, state, "test")
    for name, tensor in trainable_state_dict(fresh).items():
        assert torch.equal(tensor, state[name]), name

    # Export: adapter, vision weights and heads in float32; reloaded for training, the
    # trainable weights come back float32 and exact, the frozen base bf16.
    model.save_pretrained(tmp_path / "planner")
    for name in ("adapter/adapter_model.safetensors", "backbone_trainable.safetensors", "heads.safetensors"):
        assert _file_dtypes(tmp_path / "planner" / name) == {torch.float32}, name
    loaded = ReadVLAForPlanning.from_pretrained(tmp_path / "planner", is_trainable=True)
    again = trainable_state_dict(loaded)
    assert set(again) == set(state)
    for name, tensor in again.items():
        assert tensor.dtype == torch.float32 and torch.equal(tensor, state[name]), name
    frozen = [p for n, p in loaded.named_parameters() if ".language_model." in n and not p.requires_grad]
    assert frozen and all(p.dtype == torch.bfloat16 for p in frozen)
