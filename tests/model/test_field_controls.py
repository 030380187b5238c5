"""The controls of the ablations: beta = 0 skips the field, and the dense rule-based target."""

from __future__ import annotations

import pytest
import torch

from read_vla.field import dense_target_loss
from read_vla.model import LOSS_PARTS, ReadVLAForPlanning

from .conftest import make_batch, small_config


def test_beta_zero_skips_the_decoder_and_every_field_term(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config(beta_field=0.0, lambda_score=0.7))
    calls = []
    model.field_decoder.register_forward_hook(lambda *args: calls.append(1))
    batch = make_batch(model.processor, model.config, batch_size=2)
    out = model(**batch)
    assert calls == []  # no decoder compute
    assert out.field_weight is None and out.field_sigma_x is None and out.field_sigma_y is None
    parts = out.loss_dict
    assert set(parts) == set(LOSS_PARTS)
    for name in ("field", "ndr", "agent", "reg", "gt", "res", "dense"):
        assert parts[name].item() == 0.0, name
    torch.testing.assert_close(out.loss, parts["trajectory"] + 0.7 * parts["score"])
    # Every trainable weight gets a gradient (no unused parameter for DDP), and the decoder
    # is frozen, so the optimiser holds no state for it.
    out.loss.backward()
    assert not any(p.requires_grad for p in model.field_decoder.parameters())
    for name, parameter in model.named_parameters():
        if parameter.requires_grad:
            assert parameter.grad is not None, name
    with pytest.raises(ValueError, match="trained with beta_field = 0 and decodes no risk field"):
        model.risk_field(out)


def test_beta_zero_gives_the_same_plan_loss_as_the_field_model(tiny_base):
    # Same init seed: the backbone and the action head are the same weights, so only the
    # field term differs between the two totals.
    with_field = ReadVLAForPlanning.from_base(tiny_base, small_config(beta_field=0.5))
    without = ReadVLAForPlanning.from_base(tiny_base, small_config(beta_field=0.0))
    batch = make_batch(with_field.processor, with_field.config, batch_size=2)
    with torch.no_grad():
        a, b = with_field(**batch), without(**batch)
    torch.testing.assert_close(a.proposals, b.proposals)
    torch.testing.assert_close(a.loss - 0.5 * a.loss_dict["field"], b.loss)
    assert a.loss_dict["field"] > 0


def test_the_dense_control_regresses_the_rule_based_target(tiny_base):
    config = small_config(
        field_weight_ndr=0.0,
        field_weight_agent=0.0,
        field_weight_reg=0.0,
        field_weight_gt=0.0,
        field_weight_res=0.0,
        field_weight_dense=2.0,
        beta_field=0.5,
    )
    model = ReadVLAForPlanning.from_base(tiny_base, config)
    batch = make_batch(model.processor, model.config, batch_size=2)
    grid = model.config.grid
    target = torch.zeros(2, grid.num_slices, grid.height, grid.width)
    target[:, :, 5:9, 4:8] = 0.8
    with torch.no_grad():
        out = model(**batch, rule_based_target=target)
    values = model.risk_field(out).sample_grid()
    expected = dense_target_loss(values, target)
    torch.testing.assert_close(out.loss_dict["dense"], expected)
    torch.testing.assert_close(out.loss_dict["field"], 2.0 * expected)
    for name in ("ndr", "agent", "reg", "gt", "res"):
        assert out.loss_dict[name] > 0, name  # still reported, out of the total
    torch.testing.assert_close(
        out.loss, out.loss_dict["trajectory"] + out.loss_dict["score"] + 0.5 * 2.0 * expected
    )
    with pytest.raises(ValueError, match="field_weight_dense > 0 needs the batch's rule_based_target"):
        model(**batch)
