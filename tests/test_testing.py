"""The tiny offline Qwen3-VL checkpoint loads and runs like the real model."""

from __future__ import annotations

import socket

import numpy as np
import pytest
import torch
from PIL import Image

from read_vla.testing import QWEN_SPECIAL_TOKENS, TinyQwen3VLShape, make_tiny_base


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return make_tiny_base(tmp_path_factory.mktemp("tiny") / "base", seed=0)


def _no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def test_loads_through_from_pretrained_and_runs_with_an_image(tiny_dir, monkeypatch):
    from transformers import AutoProcessor, Qwen3VLForConditionalGeneration, Qwen3VLProcessor

    _no_network(monkeypatch)
    model = Qwen3VLForConditionalGeneration.from_pretrained(tiny_dir).eval()
    processor = AutoProcessor.from_pretrained(tiny_dir)
    assert isinstance(processor, Qwen3VLProcessor)
    assert model.config.text_config.vocab_size >= len(processor.tokenizer)
    assert model.config.image_token_id == processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")

    image = Image.fromarray(np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8))
    messages = [
        {"role": "system", "content": "You are a driving planner."},
        {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Command: turn left."}]},
    ]
    text = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
    assert text == (
        "<|im_start|>system\nYou are a driving planner.<|im_end|>\n<|im_start|>user\n"
        "<|vision_start|><|image_pad|><|vision_end|>Command: turn left.<|im_end|>\n<|im_start|>assistant\n"
    )
    batch = processor(text=[text], images=[image], return_tensors="pt")
    assert batch["image_grid_thw"].tolist() == [[1, 6, 8]]  # 96 x 128 px, 16 px patches
    num_image_tokens = int((batch["input_ids"] == model.config.image_token_id).sum())
    assert num_image_tokens == 6 * 8 // 4  # merge 2 x 2
    with torch.no_grad():
        out = model(**batch)
    assert out.logits.shape == (1, batch["input_ids"].shape[1], model.config.text_config.vocab_size)
    assert torch.isfinite(out.logits).all()


def test_tokenizer_keeps_special_tokens_whole_and_round_trips(tiny_dir):
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(tiny_dir)
    text = "<|im_start|>user\nCommand: go straight. Ego: 12.0 m/s<|im_end|>"
    ids = tokenizer(text)["input_ids"]
    assert tokenizer.decode(ids) == text
    for token in QWEN_SPECIAL_TOKENS:
        assert len(tokenizer(token)["input_ids"]) == 1, token
    assert tokenizer.eos_token == "<|im_end|>"


def test_same_seed_same_bytes_other_seed_other_weights(tmp_path):
    a = make_tiny_base(tmp_path / "a", seed=7)
    b = make_tiny_base(tmp_path / "b", seed=7)
    c = make_tiny_base(tmp_path / "c", seed=8)
    for name in ("model.safetensors", "config.json", "tokenizer.json", "processor_config.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "model.safetensors").read_bytes() != (c / "model.safetensors").read_bytes()


def test_leaves_the_global_rng_alone(tmp_path):
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    make_tiny_base(tmp_path / "base", seed=5)
    assert torch.equal(torch.rand(3), expected)


def test_refuses_to_overwrite_unless_asked(tmp_path):
    path = make_tiny_base(tmp_path / "base")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        make_tiny_base(path)
    make_tiny_base(path, seed=1, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base"]  # no temporary folder left


def test_shape_is_validated():
    with pytest.raises(ValueError, match="mrope_section"):
        TinyQwen3VLShape(mrope_section=(2, 2, 2))
    with pytest.raises(ValueError, match="square number"):
        TinyQwen3VLShape(num_position_embeddings=200)
