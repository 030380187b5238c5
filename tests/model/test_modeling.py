"""ReadVLAForPlanning on a tiny random Qwen3-VL: losses, gradients, mRoPE, causality, training."""

from __future__ import annotations

import math

import pytest
import torch

from read_vla.field import agent_loss, non_drivable_loss
from read_vla.model import LOSS_PARTS, ReadVLAForPlanning

from .conftest import make_batch, small_config, tiny_config


def _backward(model, batch):
    model.zero_grad(set_to_none=True)
    out = model(**batch)
    out.loss.backward()
    return out


@pytest.mark.parametrize(
    "mode, extra",
    [
        ("lora", {"train_merger": True}),
        ("frozen", {}),
        ("full", {}),
        ("full", {"decoder_image_view": True, "head_reads_cells": True}),
    ],
)
def test_forward_backward_every_part_finite_and_only_trainable_parts_get_gradient(tiny_base, mode, extra):
    # The NAVSIM-sized field once (LoRA), the small field for the other modes.
    make_config = tiny_config if mode == "lora" else small_config
    model = ReadVLAForPlanning.from_base(tiny_base, make_config(llm_training=mode, **extra))
    batch = make_batch(model.processor, model.config, batch_size=2)
    out = _backward(model, batch)
    assert set(out.loss_dict) == set(LOSS_PARTS)
    for name, value in out.loss_dict.items():
        assert torch.isfinite(value), name
    # Both masks are non-empty, so the map and agent terms are active and positive.
    assert out.loss_dict["ndr"] > 0 and out.loss_dict["agent"] > 0
    assert torch.isfinite(out.loss)

    # One step moves LoRA's B away from zero (where A's gradient vanishes), then check again.
    with torch.no_grad():
        for p in model.parameters():
            if p.grad is not None:
                p.sub_(0.05 * p.grad)
    _backward(model, batch)

    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    for name, parameter in model.named_parameters():
        if parameter.requires_grad:
            assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
        else:
            assert parameter.grad is None, name

    def has(fragment):
        return any(fragment in n for n in trainable)

    assert has("field_decoder.") and has("trajectory_head.")
    if mode == "lora":
        assert has("lora_A") and has("lora_B") and has("trainable_tokens_delta")
        assert has("visual.merger.") and has("visual.deepstack_merger_list.")
        assert not has("visual.blocks.") and not has("q_proj.base_layer")
    if mode == "frozen":
        assert has("trainable_tokens_delta") and not has("lora_") and not has("visual.")
        assert not has("language_model.layers.")
    if mode == "full":
        assert has("language_model.layers.0.self_attn.q_proj.weight") and has("embed_tokens.weight")
        assert not has("visual.")
    counts = model.trainable_parameter_counts()
    assert counts["total"] == sum(p.numel() for n, p in model.named_parameters() if p.requires_grad)


def _reference_positions(input_ids, image_grid_thw, image_token_id, merge):
    """Qwen3-VL's mRoPE rule written out: text +1 per token, image tokens on a (t, h, w) grid."""
    positions, current, images = [], 0, iter(image_grid_thw.tolist())
    i, ids = 0, input_ids.tolist()
    while i < len(ids):
        if ids[i] == image_token_id:
            t, h, w = next(images)
            h, w = h // merge, w // merge
            for ti in range(t):
                for hi in range(h):
                    for wi in range(w):
                        positions.append((current + ti, current + hi, current + wi))
            i += t * h * w
            current = max(max(p) for p in positions[-t * h * w :]) + 1
        else:
            positions.append((current, current, current))
            current += 1
            i += 1
    return torch.tensor(positions).T  # (3, L)


def test_mrope_positions_are_qwen3_vls_own(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config())
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    # Different prompt lengths: the shorter row is left-padded.
    assert (batch["attention_mask"] == 0).any()
    seen = {}
    language_model = model.vision_language_model.language_model
    hook = language_model.register_forward_pre_hook(
        lambda module, args, kwargs: seen.update(position_ids=kwargs["position_ids"]), with_kwargs=True
    )
    with torch.no_grad():
        model(**batch)
    hook.remove()
    own, _ = model.vision_language_model.get_rope_index(
        batch["input_ids"],
        mm_token_type_ids=batch["mm_token_type_ids"],
        image_grid_thw=batch["image_grid_thw"],
        attention_mask=batch["attention_mask"],
    )
    assert torch.equal(seen["position_ids"], own)

    backbone_config = model.vision_language_model.config
    merge = backbone_config.vision_config.spatial_merge_size
    placeholders = torch.tensor(model.config.placeholder_ids)
    for b in range(2):
        keep = batch["attention_mask"][b].bool()
        ids = batch["input_ids"][b][keep]
        grid = batch["image_grid_thw"][b : b + 1]
        expected = _reference_positions(ids, grid, backbone_config.image_token_id, merge)
        actual = seen["position_ids"][:, b][:, keep]
        assert torch.equal(actual, expected)
        # The placeholders are the last tokens and get ordinary, consecutive text positions.
        at = torch.isin(ids, placeholders)
        p = actual[:, at]
        assert torch.equal(p[0], p[1]) and torch.equal(p[1], p[2])
        assert torch.equal(p[0], p[0][0] + torch.arange(p.shape[1]))
        image_max = actual[:, ids == backbone_config.image_token_id].max()
        assert p[0][0] > image_max


def test_risk_states_never_see_the_queries_but_both_see_the_image(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config()).eval()
    batch = make_batch(model.processor, model.config, batch_size=1, targets=False)
    with torch.no_grad():
        before = model(**batch)
        rows = model.backbone.get_base_model().model.language_model.embed_tokens.token_adapter
        delta = rows.trainable_tokens_delta["default"]
        delta[model.config.num_risk_tokens] += 1.0  # the row of <|traj_0|>
        changed_query = model(**batch)
        delta[model.config.num_risk_tokens] -= 1.0
    assert torch.equal(changed_query.risk_hidden_states, before.risk_hidden_states)
    assert torch.equal(changed_query.field_weight, before.field_weight)
    assert not torch.allclose(changed_query.query_hidden_states, before.query_hidden_states)

    other = make_batch(model.processor, model.config, batch_size=1, targets=False, image_seed=7)
    assert torch.equal(other["input_ids"], batch["input_ids"])
    assert not torch.equal(other["pixel_values"], batch["pixel_values"])
    with torch.no_grad():
        changed_image = model(**other)
    assert not torch.allclose(changed_image.risk_hidden_states, before.risk_hidden_states)
    assert not torch.allclose(changed_image.query_hidden_states, before.query_hidden_states)


def test_overfitting_one_batch_drives_the_trajectory_loss_near_zero(tiny_base):
    torch.manual_seed(0)
    model = ReadVLAForPlanning.from_base(tiny_base, small_config(head_hidden_size=64))
    batch = make_batch(model.processor, model.config, batch_size=2, seed=3)
    steps = 150
    optimizer = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad], lr=4e-3, weight_decay=0.0
    )
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0 - step / steps)
    first = None
    for _ in range(steps):
        out = model(**batch)
        first = first if first is not None else float(out.loss_dict["trajectory"])
        optimizer.zero_grad()
        out.loss.backward()
        optimizer.step()
        schedule.step()
    last = float(out.loss_dict["trajectory"])
    assert first > 0.5
    assert last < 0.05 * first, (first, last)
    # The score head learned which proposal is the winner.
    assert float(out.loss_dict["score"]) < 0.5 * math.log(model.config.num_queries)


def test_best_trajectory_is_the_highest_scored_proposal_with_wrapped_headings(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config()).eval()
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    with torch.no_grad():
        out = model(**batch)
    M, K = model.config.num_queries, model.config.num_poses
    assert out.proposals.shape == (2, M, K, 3) and out.scores.shape == (2, M)
    assert out.loss is None and out.loss_dict is None
    best = out.scores.argmax(-1)
    assert torch.equal(out.trajectory, out.proposals[torch.arange(2), best])
    headings = out.proposals[..., 2]
    assert (headings > -math.pi).all() and (headings <= math.pi).all()
    grid = model.config.grid
    assert out.field_weight.shape == (2, *grid.shape) and out.field_weight.dtype == torch.float32
    field = model.risk_field(out)
    assert field.query_trajectory(out.trajectory).shape == (2, K)


def test_heads_and_field_stay_float32_under_bfloat16_autocast(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config())
    batch = make_batch(model.processor, model.config, batch_size=1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(**batch)
    with torch.no_grad():
        reference = model(**batch)
    assert out.field_weight.dtype == torch.float32 and out.proposals.dtype == torch.float32
    # The backbone did run in bf16 (its states differ from the float32 run's).
    assert not torch.allclose(out.risk_hidden_states, reference.risk_hidden_states, atol=1e-4)
    assert all(torch.isfinite(v) for v in out.loss_dict.values())


def test_missing_or_reordered_placeholders_fail_with_a_clear_message(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config())
    batch = make_batch(model.processor, model.config, batch_size=1, targets=False)
    ids = batch["input_ids"].clone()
    risk = model.config.risk_token_ids
    where = (ids[0] == risk[3]).nonzero().item()
    broken = dict(batch, input_ids=torch.cat([ids[:, :where], ids[:, where + 1 :]], 1))
    broken["attention_mask"] = batch["attention_mask"][:, 1:]
    broken["mm_token_type_ids"] = batch["mm_token_type_ids"][:, 1:]
    with pytest.raises(ValueError, match=r"input_ids row 0 holds 19 risk placeholder tokens, expected 20"):
        model(**broken)
    swapped = ids.clone()
    a, b = (ids[0] == risk[0]).nonzero().item(), (ids[0] == risk[1]).nonzero().item()
    swapped[0, a], swapped[0, b] = ids[0, b], ids[0, a]
    with pytest.raises(ValueError, match="risk placeholder tokens of input_ids are out of order"):
        model(**dict(batch, input_ids=swapped))


def test_gradient_checkpointing_changes_memory_not_results(tiny_base):
    plain = ReadVLAForPlanning.from_base(tiny_base, small_config())
    checkpointed = ReadVLAForPlanning.from_base(tiny_base, small_config(gradient_checkpointing=True))
    assert checkpointed.vision_language_model.language_model.gradient_checkpointing
    batch = make_batch(plain.processor, plain.config, batch_size=2)
    losses, grads = [], []
    for model in (plain, checkpointed):
        out = _backward(model, batch)
        losses.append(out.loss.detach())
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.requires_grad})
    torch.testing.assert_close(losses[0], losses[1])
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], atol=1e-6, rtol=1e-5, msg=name)


def test_from_base_is_reproducible_from_the_init_seed(tiny_base):
    first, second = (ReadVLAForPlanning.from_base(tiny_base, small_config()) for _ in range(2))
    other = ReadVLAForPlanning.from_base(tiny_base, small_config(init_seed=1))
    a, b, c = (dict(m.named_parameters()) for m in (first, second, other))
    assert all(torch.equal(a[name], b[name]) for name in a)
    changed = [name for name in a if not torch.equal(a[name], c[name])]
    assert any("lora_A" in n for n in changed) and any("trainable_tokens" in n for n in changed)
    assert any(n.startswith("field_decoder.") for n in changed)


def _spread_scores(model, seed=0):
    """Perturb the action head so proposals and scores differ (a new head scores all alike)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.trajectory_head.parameters():
            parameter.add_(0.2 * torch.randn(parameter.shape, generator=generator))


def test_the_chosen_trajectory_is_the_top_scored_proposal_not_the_bottom(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config()).eval()
    _spread_scores(model)
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    with torch.no_grad():
        out = model(**batch)
    top, bottom = out.scores.argmax(-1), out.scores.argmin(-1)
    assert (top != bottom).all()  # the check below can tell best from worst
    assert torch.equal(out.best_index, top)
    assert torch.equal(out.trajectory, out.proposals[torch.arange(2), top])


def test_total_loss_is_its_weighted_parts_with_the_configured_r0(tiny_base):
    config = small_config(lambda_score=0.7, beta_field=1.3, field_risk_target=0.6, field_weight_ndr=2.0)
    model = ReadVLAForPlanning.from_base(tiny_base, config)
    _spread_scores(model)
    batch = make_batch(model.processor, model.config, batch_size=2)
    with torch.no_grad():
        out = model(**batch)
    parts = out.loss_dict
    torch.testing.assert_close(out.loss, parts["trajectory"] + 0.7 * parts["score"] + 1.3 * parts["field"])
    weights = config.field_loss_weights
    expected_field = sum(
        getattr(weights, name) * parts[name] for name in ("ndr", "agent", "reg", "gt", "res")
    )
    torch.testing.assert_close(parts["field"], expected_field)
    # The grid terms aim at r0 = 0.6: on the decoded field they equal the public losses at 0.6.
    values = model.risk_field(out).sample_grid()
    torch.testing.assert_close(parts["ndr"], non_drivable_loss(values, batch["non_drivable"], r0=0.6))
    torch.testing.assert_close(parts["agent"], agent_loss(values, batch["agent_occupancy"], r0=0.6))
    assert not torch.isclose(parts["agent"], agent_loss(values, batch["agent_occupancy"], r0=1.0))


def test_the_residual_term_uses_the_models_own_residual_scale(tiny_base):
    from read_vla.field import kinematic_residual_loss

    model = ReadVLAForPlanning.from_base(tiny_base, small_config())
    statistics = model.statistics
    statistics["residual_scale"] = torch.linspace(0.5, 4.0, model.config.num_poses)
    model.set_statistics(statistics)
    batch = make_batch(model.processor, model.config, batch_size=2)
    assert "residual_scale" not in batch  # the collator never carries it
    with pytest.raises(TypeError, match="residual_scale"):
        model(**batch, residual_scale=torch.ones(model.config.num_poses))
    with torch.no_grad():
        out = model(**batch)
    field = model.risk_field(out)
    turn = model.config.field_turn_scale
    args = (field, batch["trajectory"], batch["velocity"])
    expected = kinematic_residual_loss(*args, statistics["residual_scale"], turn)
    torch.testing.assert_close(out.loss_dict["res"], expected)
    # The scale matters here: the identity scale gives another value.
    assert not torch.isclose(out.loss_dict["res"], kinematic_residual_loss(*args, torch.ones(8), turn))


def test_the_output_carries_the_decoders_field(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config()).eval()
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    with torch.no_grad():
        out = model(**batch)
        decoded = model.field_decoder(out.risk_hidden_states)
    assert model.risk_field(out) is out.field
    assert out.field.weight is out.field_weight and out.field.sigma_y is out.field_sigma_y
    # sigma_x and sigma_y are the decoder's own channels, not one copied into the other.
    assert not torch.equal(out.field.sigma_x, out.field.sigma_y)
    for name in ("weight", "sigma_x", "sigma_y"):
        assert torch.equal(getattr(out.field, name), getattr(decoded, name)), name
    torch.testing.assert_close(out.field.sample_grid(), decoded.sample_grid())


def test_the_image_view_reads_the_language_models_states_at_the_image_tokens_on_their_grid(tiny_base):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config(decoder_image_view=True)).eval()
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    vlm = model.vision_language_model
    with torch.no_grad():
        hidden = vlm(
            **{
                k: batch[k]
                for k in (
                    "input_ids",
                    "attention_mask",
                    "mm_token_type_ids",
                    "pixel_values",
                    "image_grid_thw",
                )
            }
        ).last_hidden_state
    maps = model._image_maps(hidden, batch["input_ids"], batch["image_grid_thw"])
    merge = vlm.config.vision_config.spatial_merge_size
    for row, grid in enumerate(batch["image_grid_thw"].tolist()):
        h, w = grid[1] // merge, grid[2] // merge
        states = hidden[row][batch["input_ids"][row] == vlm.config.image_token_id]  # (h * w, d)
        assert maps[row].shape == (hidden.shape[-1], h, w)
        # Token n of the image sits at row n // w, column n % w of its grid.
        torch.testing.assert_close(maps[row][:, 1, 2], states[w + 2])
        torch.testing.assert_close(maps[row].flatten(1).T, states)
    with pytest.raises(ValueError, match=r"reads one image per row; the batch has 1 images for 2 rows"):
        model._image_maps(hidden, batch["input_ids"], batch["image_grid_thw"][:1])


def test_without_the_field_a_head_that_reads_the_cells_still_trains_what_makes_them(tiny_base):
    config = small_config(
        llm_training="frozen", beta_field=0.0, decoder_image_view=True, head_reads_cells=True
    )
    model = ReadVLAForPlanning.from_base(tiny_base, config)
    out = _backward(model, make_batch(model.processor, model.config, batch_size=2))
    assert out.field is None and out.loss_dict["field"] == 0
    coarse = {id(p) for p in model.field_decoder.coarse_parameters()}
    for name, parameter in model.field_decoder.named_parameters():
        assert parameter.requires_grad == (id(parameter) in coarse), name
        if id(parameter) in coarse:
            assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
