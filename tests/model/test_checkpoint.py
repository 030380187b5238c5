"""Saving and loading planners: bit-exact round trips, merged exports, safe files, clear errors."""

from __future__ import annotations

import json

import pytest
import torch
from transformers import Qwen3VLForConditionalGeneration

from read_vla.model import ReadVLAForPlanning

from .conftest import make_batch, small_config

OUTPUT_FIELDS = ("proposals", "scores", "trajectory", "field_weight", "field_sigma_x", "field_sigma_y")
SAFE_SUFFIXES = {".json", ".safetensors", ".jinja", ".txt", ".md"}


def _trained_like(model):
    """Move every trainable weight off its initial value, as training would (LoRA B included)."""
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.requires_grad:
                parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator))
    return model.eval()


def _outputs(model, batch):
    with torch.no_grad():
        return model(**batch)


def _statistics(model):
    stats = model.statistics
    stats["velocity_std"] = torch.tensor([3.25, 0.4])
    stats["residual_std"] = torch.full((8, 2), 1.7)
    stats["num_scenes"] = 42
    return stats


@pytest.mark.parametrize(
    "mode, extra",
    [
        ("lora", {"train_merger": True}),
        ("frozen", {}),
        ("full", {}),
        ("frozen", {"decoder_image_view": True, "head_reads_cells": True}),
    ],
)
def test_save_then_load_gives_identical_outputs_bit_for_bit(tiny_base, tmp_path, mode, extra):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config(llm_training=mode, **extra))
    model.set_statistics(_statistics(model))
    _trained_like(model)
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    expected = _outputs(model, batch)

    model.save_pretrained(tmp_path / "planner")
    loaded = ReadVLAForPlanning.from_pretrained(tmp_path / "planner")
    actual = _outputs(loaded, batch)
    for name in OUTPUT_FIELDS + ("risk_hidden_states", "query_hidden_states"):
        assert torch.equal(getattr(actual, name), getattr(expected, name)), name
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    assert loaded.statistics["velocity_std"].tolist() == [3.25, 0.4000000059604645]
    assert loaded.statistics_extra == {"num_scenes": 42}
    assert loaded.config.to_diff_dict() == model.config.to_diff_dict()
    tokenizer = loaded.processor.tokenizer
    assert tokenizer.convert_tokens_to_ids("<|risk_0|>") == loaded.config.risk_token_ids[0]
    assert tokenizer.convert_tokens_to_ids("<|traj_5|>") == loaded.config.traj_token_ids[5]

    files = [p for p in (tmp_path / "planner").rglob("*") if p.is_file()]
    assert files and all(p.suffix in SAFE_SUFFIXES for p in files), sorted(p.name for p in files)
    layout = {p.name for p in (tmp_path / "planner").iterdir()}
    assert {"config.json", "heads.safetensors", "statistics.json", "processor"} <= layout
    assert ("backbone" in layout) == (mode == "full") and ("adapter" in layout) == (mode != "full")
    assert ("backbone_trainable.safetensors" in layout) == bool(extra.get("train_merger"))


@pytest.mark.parametrize("mode", ["lora", "frozen"])
def test_merged_export_matches_adapter_plus_base_and_stands_alone(tiny_base, tmp_path, mode):
    model = _trained_like(ReadVLAForPlanning.from_base(tiny_base, small_config(llm_training=mode)))
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    expected = _outputs(model, batch)
    model.save_merged(tmp_path / "merged")
    # The export leaves the in-memory model's adapters in place.
    assert torch.equal(_outputs(model, batch).proposals, expected.proposals)

    merged = ReadVLAForPlanning.from_pretrained(tmp_path / "merged")
    assert isinstance(merged.backbone, Qwen3VLForConditionalGeneration)
    actual = _outputs(merged, batch)
    for name in OUTPUT_FIELDS:
        torch.testing.assert_close(getattr(actual, name), getattr(expected, name), atol=1e-5, rtol=1e-5)
    # backbone/ is an ordinary Qwen3-VL checkpoint.
    plain = Qwen3VLForConditionalGeneration.from_pretrained(tmp_path / "merged" / "backbone")
    ids = torch.tensor(model.config.placeholder_ids)
    with torch.no_grad():
        trained_rows = model.vision_language_model.get_input_embeddings()(ids)
    assert torch.equal(plain.get_input_embeddings().weight[ids], trained_rows)


def test_resume_keeps_the_training_modes_trainable_weights(tiny_base, tmp_path):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config(train_merger=True))
    model.save_pretrained(tmp_path / "planner")
    resumed = ReadVLAForPlanning.from_pretrained(tmp_path / "planner", is_trainable=True)
    assert resumed.training
    expected = {n for n, p in model.named_parameters() if p.requires_grad}
    assert {n for n, p in resumed.named_parameters() if p.requires_grad} == expected


def test_existing_directory_is_never_overwritten_unless_asked(tiny_base, tmp_path):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config())
    target = tmp_path / "planner"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="exists; pass overwrite=True"):
        model.save_pretrained(target)
    assert (target / "notes.txt").read_text() == "keep me"
    model.save_pretrained(target, overwrite=True)
    assert not (target / "notes.txt").exists() and (target / "heads.safetensors").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["planner"]  # no temporary left behind
    with pytest.raises(ValueError, match="safetensors only"):
        model.save_pretrained(tmp_path / "other", safe_serialization=False)


def test_a_failed_save_leaves_nothing_behind(tiny_base, tmp_path, monkeypatch):
    model = ReadVLAForPlanning.from_base(tiny_base, small_config())

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(model.processor, "save_pretrained", broken)
    with pytest.raises(OSError, match="disk full"):
        model.save_pretrained(tmp_path / "planner")
    assert list(tmp_path.iterdir()) == []


def test_incomplete_or_foreign_checkpoints_fail_with_the_path(tiny_base, tmp_path):
    with pytest.raises(FileNotFoundError, match="no config.json"):
        ReadVLAForPlanning.from_pretrained(tmp_path)
    model = ReadVLAForPlanning.from_base(tiny_base, small_config())
    model.save_pretrained(tmp_path / "planner")
    (tmp_path / "planner" / "heads.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="missing heads.safetensors"):
        ReadVLAForPlanning.from_pretrained(tmp_path / "planner")

    model.save_pretrained(tmp_path / "bad-stats")
    stats = json.loads((tmp_path / "bad-stats" / "statistics.json").read_text())
    stats["velocity_std"] = [1.0, 0.0]
    (tmp_path / "bad-stats" / "statistics.json").write_text(json.dumps(stats))
    with pytest.raises(ValueError, match=r"statistics.json: 'velocity_std' must be positive everywhere"):
        ReadVLAForPlanning.from_pretrained(tmp_path / "bad-stats")

    model.save_pretrained(tmp_path / "no-stats")
    (tmp_path / "no-stats" / "statistics.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"no-stats: missing statistics.json, the dataset statistics"):
        ReadVLAForPlanning.from_pretrained(tmp_path / "no-stats")

    model.save_pretrained(tmp_path / "edited")
    config = json.loads((tmp_path / "edited" / "config.json").read_text())
    config["head_hidden_size"] = 2 * model.config.head_hidden_size
    (tmp_path / "edited" / "config.json").write_text(json.dumps(config))
    message = (
        r"heads.safetensors: weight trajectory_head\.\S+ has shape \(32,\) but .*config.json builds \(64,\)"
    )
    with pytest.raises(ValueError, match=message):
        ReadVLAForPlanning.from_pretrained(tmp_path / "edited")

    with pytest.raises(ValueError, match="built on Qwen3-VL"):
        foreign = tmp_path / "foreign"
        foreign.mkdir()
        (foreign / "config.json").write_text(json.dumps({"model_type": "bert"}))
        ReadVLAForPlanning.from_base(foreign, small_config())


def test_the_decoders_running_statistics_and_cell_maps_survive_a_round_trip(tiny_base, tmp_path):
    config = small_config(
        llm_training="frozen", decoder_standardize_tokens=True, decoder_cell_projection=True
    )
    model = ReadVLAForPlanning.from_base(tiny_base, config)
    batch = make_batch(model.processor, model.config, batch_size=2, targets=False)
    with torch.no_grad():
        model.train()(**batch)  # one training batch: the running statistics leave the identity
    _trained_like(model)
    standardizer = model.field_decoder.standardizer
    assert int(standardizer.num_batches_tracked) == 1
    expected = _outputs(model, batch)

    model.save_pretrained(tmp_path / "planner")
    loaded = ReadVLAForPlanning.from_pretrained(tmp_path / "planner")
    assert torch.equal(loaded.field_decoder.standardizer.running_var, standardizer.running_var)
    assert torch.equal(loaded.field_decoder.cell_weight, model.field_decoder.cell_weight)
    actual = _outputs(loaded, batch)
    for name in OUTPUT_FIELDS:
        assert torch.equal(getattr(actual, name), getattr(expected, name)), name
