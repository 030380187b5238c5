"""Tiny random Qwen3-VL checkpoints built offline, for tests, demos and CI.

``make_tiny_base(path)`` writes a directory laid out like a Hugging Face Qwen3-VL
checkpoint (``config.json``, ``model.safetensors``, a byte-level BPE tokenizer with the
Qwen chat special tokens, a chat template, and ``Qwen3VLProcessor`` files with Qwen3-VL's
image and video processors). It loads through exactly the calls the real model uses::

    model = Qwen3VLForConditionalGeneration.from_pretrained(path)
    processor = AutoProcessor.from_pretrained(path)

Nothing is downloaded: the tokenizer is trained on a few driving sentences with the
``tokenizers`` library and the weights are random, drawn from ``seed``. The same seed
writes byte-identical weights and tokenizer files.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from read_vla.files import atomic_dir

# The special tokens of Qwen2/Qwen3 chat models that Qwen3-VL's processor and chat template use.
QWEN_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

# Qwen3-VL's chat template without tool calling or reasoning blocks: a system turn, user turns
# with images, videos and text items in order, assistant turns, and the generation prompt.
# It renders the same text as the released template for these messages.
CHAT_TEMPLATE = (
    "{%- set image_count = namespace(value=0) -%}"
    "{%- set video_count = namespace(value=0) -%}"
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message.role + '\\n' -}}"
    "{%- if message.content is string -%}"
    "{{- message.content -}}"
    "{%- else -%}"
    "{%- for item in message.content -%}"
    "{%- if item.type == 'image' or 'image' in item or 'image_url' in item -%}"
    "{%- set image_count.value = image_count.value + 1 -%}"
    "{%- if add_vision_id -%}Picture {{ image_count.value }}: {% endif -%}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{%- elif item.type == 'video' or 'video' in item -%}"
    "{%- set video_count.value = video_count.value + 1 -%}"
    "{%- if add_vision_id -%}Video {{ video_count.value }}: {% endif -%}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{%- elif 'text' in item -%}"
    "{{- item.text -}}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}"
    "{{- '<|im_start|>assistant\\n' -}}"
    "{%- endif -%}"
)

# Text the tokenizer is trained on: the words prompts of this project use, so that prompts
# tokenise into a realistic number of pieces rather than single bytes.
_CORPUS = (
    "system user assistant",
    "You are a driving planner. Look at the front camera image and plan the ego vehicle's path.",
    "Command: turn left. Ego: 5.2 m/s, accel 0.3 m/s^2.",
    "Command: go straight. Ego: 12.0 m/s, accel -1.5 m/s^2.",
    "Command: turn right. Ego: 0.0 m/s, accel 0.0 m/s^2.",
    "Command: unknown. Ego: 8.4 m/s, accel 0.1 m/s^2.",
    "Keep a safe distance to the lead vehicle and yield to pedestrians crossing the road.",
    "Stop at the red light, then follow the lane through the intersection.",
    "A parked car blocks the right lane; slow down and pass it carefully.",
    "Oncoming traffic in the left lane. Stay in your lane on the curve.",
    "0 1 2 3 4 5 6 7 8 9 10 20 30 40 50 60 70 80 90 100 0.5 1.5 2.5 -0.5 -1.0",
)


@dataclass(frozen=True)
class TinyQwen3VLShape:
    """Sizes of the tiny random Qwen3-VL (about 0.3 M parameters)."""

    text_hidden_size: int = 64  # width of the language model
    text_layers: int = 2  # decoder layers
    text_heads: int = 4  # attention heads
    text_kv_heads: int = 2  # key/value heads (grouped-query attention)
    head_dim: int = 16  # per-head width; the mRoPE sections sum to head_dim / 2
    text_intermediate_size: int = 128  # MLP width
    mrope_section: tuple[int, int, int] = (2, 3, 3)  # (t, h, w) rotary sections, interleaved
    vision_hidden_size: int = 32  # width of the vision tower
    vision_depth: int = 2  # vision transformer blocks
    vision_heads: int = 2  # vision attention heads
    vision_intermediate_size: int = 64  # vision MLP width
    patch_size: int = 16  # pixels per patch side, as Qwen3-VL
    spatial_merge_size: int = 2  # patches merged per token side, as Qwen3-VL
    num_position_embeddings: int = 256  # learned vision position table (a square number)
    deepstack_visual_indexes: tuple[int, ...] = (0,)  # vision blocks whose features feed the LLM
    tokenizer_vocab_size: int = 512  # target BPE vocabulary (the corpus may give fewer)
    vocab_multiple: int = 64  # pad the embedding table to a multiple of this, as Qwen does

    def __post_init__(self) -> None:
        if self.text_heads * self.head_dim <= 0 or self.text_heads % self.text_kv_heads:
            raise ValueError("TinyQwen3VLShape.text_heads must be a positive multiple of text_kv_heads")
        if 2 * sum(self.mrope_section) != self.head_dim:
            raise ValueError(
                f"TinyQwen3VLShape.mrope_section {self.mrope_section} must sum to head_dim / 2 = "
                f"{self.head_dim // 2}"
            )
        side = round(self.num_position_embeddings**0.5)
        if side * side != self.num_position_embeddings:
            raise ValueError(
                f"TinyQwen3VLShape.num_position_embeddings must be a square number, "
                f"got {self.num_position_embeddings}"
            )
        if any(not 0 <= i < self.vision_depth for i in self.deepstack_visual_indexes):
            raise ValueError(
                f"TinyQwen3VLShape.deepstack_visual_indexes {self.deepstack_visual_indexes} must lie in "
                f"[0, vision_depth={self.vision_depth})"
            )


@dataclass(frozen=True)
class TinyProcessorSizes:
    """Pixel budget of the tiny processor (Qwen3-VL's own defaults are 64 to 16384 tokens)."""

    min_pixels: int = 4 * 32 * 32  # at least 4 image tokens (32 x 32 pixels each)
    max_pixels: int = 256 * 32 * 32  # at most 256 image tokens


# ---------------------------------------------------------------------------- tokenizer
def make_tiny_tokenizer(vocab_size: int = 512):
    """Train a byte-level BPE tokenizer offline, wrapped as transformers' ``Qwen2Tokenizer``.

    The pre-tokeniser, normaliser and decoder are Qwen2's; the Qwen chat special tokens are
    added after the learned vocabulary, as in the released tokenizers.

    Args:
        vocab_size: target size of the learned vocabulary (256 byte tokens plus merges).

    Returns:
        A ``Qwen2Tokenizer`` with the chat template set.
    """
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import Qwen2Tokenizer
    from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX

    backend = Tokenizer(models.BPE())
    backend.normalizer = normalizers.NFC()
    backend.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    backend.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=1,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    backend.train_from_iterator(_CORPUS, trainer=trainer)
    state = json.loads(backend.to_str())
    vocab = state["model"]["vocab"]
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in state["model"]["merges"]]
    tokenizer = Qwen2Tokenizer(
        vocab=vocab,
        merges=merges,
        unk_token=None,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        model_max_length=32768,
    )
    tokenizer.add_special_tokens(
        {
            "additional_special_tokens": [
                t for t in QWEN_SPECIAL_TOKENS if t not in ("<|endoftext|>", "<|im_end|>")
            ]
        },
        replace_extra_special_tokens=False,
    )
    tokenizer.chat_template = CHAT_TEMPLATE
    return tokenizer


# ---------------------------------------------------------------------------- processor
def make_tiny_processor(
    path=None, *, sizes: TinyProcessorSizes | None = None, shape: TinyQwen3VLShape | None = None
):
    """Build a ``Qwen3VLProcessor`` with the tiny tokenizer and Qwen3-VL's image/video processors.

    Args:
        path: when given, the processor is also saved there (``save_pretrained``).
        sizes: pixel budget of the image processor.
        shape: model sizes (patch and merge size are read from it).

    Returns:
        The ``Qwen3VLProcessor``.
    """
    from transformers import Qwen2VLImageProcessor, Qwen3VLProcessor, Qwen3VLVideoProcessor

    sizes = sizes or TinyProcessorSizes()
    shape = shape or TinyQwen3VLShape()
    if not 0 < sizes.min_pixels <= sizes.max_pixels:
        raise ValueError(
            "TinyProcessorSizes needs 0 < min_pixels <= max_pixels, "
            f"got {sizes.min_pixels} and {sizes.max_pixels}"
        )
    common = {
        "patch_size": shape.patch_size,
        "temporal_patch_size": 2,
        "merge_size": shape.spatial_merge_size,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
    }
    image_processor = Qwen2VLImageProcessor(
        size={"shortest_edge": sizes.min_pixels, "longest_edge": sizes.max_pixels}, **common
    )
    video_processor = Qwen3VLVideoProcessor(
        size={"shortest_edge": sizes.min_pixels, "longest_edge": 16 * sizes.max_pixels}, **common
    )
    tokenizer = make_tiny_tokenizer(shape.tokenizer_vocab_size)
    processor = Qwen3VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )
    if path is not None:
        processor.save_pretrained(str(path))
    return processor


# ---------------------------------------------------------------------------- model
def tiny_qwen3vl_config(tokenizer, shape: TinyQwen3VLShape | None = None):
    """The ``Qwen3VLConfig`` of the tiny model, with token ids taken from ``tokenizer``."""
    from transformers import Qwen3VLConfig

    shape = shape or TinyQwen3VLShape()
    vocab = -(-len(tokenizer) // shape.vocab_multiple) * shape.vocab_multiple
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    return Qwen3VLConfig(
        text_config={
            "vocab_size": vocab,
            "hidden_size": shape.text_hidden_size,
            "intermediate_size": shape.text_intermediate_size,
            "num_hidden_layers": shape.text_layers,
            "num_attention_heads": shape.text_heads,
            "num_key_value_heads": shape.text_kv_heads,
            "head_dim": shape.head_dim,
            "hidden_act": "silu",
            "max_position_embeddings": 32768,
            "rms_norm_eps": 1e-6,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 1e4,
                "mrope_section": list(shape.mrope_section),
                "mrope_interleaved": True,
            },
            "tie_word_embeddings": True,
            "bos_token_id": None,
            "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": shape.vision_depth,
            "hidden_size": shape.vision_hidden_size,
            "intermediate_size": shape.vision_intermediate_size,
            "num_heads": shape.vision_heads,
            "patch_size": shape.patch_size,
            "spatial_merge_size": shape.spatial_merge_size,
            "temporal_patch_size": 2,
            "out_hidden_size": shape.text_hidden_size,
            "num_position_embeddings": shape.num_position_embeddings,
            "deepstack_visual_indexes": list(shape.deepstack_visual_indexes),
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )


def make_tiny_base(
    path,
    *,
    seed: int = 0,
    shape: TinyQwen3VLShape | None = None,
    sizes: TinyProcessorSizes | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a tiny random Qwen3-VL checkpoint directory that loads like the real model.

    The directory holds ``config.json``, ``generation_config.json``, ``model.safetensors``,
    the tokenizer files, the chat template and the image/video processor configs. It is
    written to a temporary sibling and renamed into place, so a failure leaves nothing.

    Args:
        path: directory to create.
        seed: seed of the random weights (the global torch RNG is left untouched).
        shape: model sizes; the defaults give about 0.3 M parameters.
        sizes: pixel budget of the image processor.
        overwrite: replace ``path`` if it exists (otherwise an existing path is an error).

    Returns:
        ``path`` as a ``Path``.
    """
    from transformers import GenerationConfig, Qwen3VLForConditionalGeneration

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    shape = shape or TinyQwen3VLShape()
    processor = make_tiny_processor(sizes=sizes, shape=shape)
    config = tiny_qwen3vl_config(processor.tokenizer, shape)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen3VLForConditionalGeneration(config).eval()
    model.generation_config = GenerationConfig(
        eos_token_id=config.text_config.eos_token_id,
        pad_token_id=config.text_config.pad_token_id,
        do_sample=False,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(path) as tmp:
        model.save_pretrained(str(tmp), safe_serialization=True)
        processor.save_pretrained(str(tmp))
        (tmp / "read_vla_tiny.json").write_text(
            json.dumps({"seed": seed, "shape": asdict(shape)}, indent=2, sort_keys=True) + "\n"
        )
    return path
