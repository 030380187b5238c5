"""Loading, adapting and freezing the Qwen3-VL backbone (no copy of its code: load, wrap, read).

The backbone is transformers' own ``Qwen3VLForConditionalGeneration``. The planner runs its
inner ``Qwen3VLModel`` (vision tower + language model, no LM head) once per batch and reads
the hidden states; Qwen3-VL computes its multimodal RoPE positions itself. Training modes:

- ``lora``: peft LoRA on the language model's linear layers, plus the placeholder rows of
  the embedding matrix (peft's ``trainable_token_indices``).
- ``frozen``: only the placeholder rows train (peft's ``TrainableTokensConfig``).
- ``full``: every language-model weight trains (the embedding matrix included).

In every mode the vision tower trains only with ``train_vision`` and the mergers (main and
deepstack) only with ``train_merger`` or ``train_vision``.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from .configuration_read_vla import ConfigError, ReadVLAConfig
from .precision import upcast_trainable

# Embedding tables are padded to a multiple of this many rows (as Qwen's own tables are).
EMBEDDING_ROW_MULTIPLE = 64

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def torch_dtype(name: str) -> torch.dtype:
    return _DTYPES[name]


def load_qwen3_vl(path, config: ReadVLAConfig, trust_remote_code: bool = False):
    """``Qwen3VLForConditionalGeneration.from_pretrained`` with the config's dtype and attention.

    Raises:
        ValueError: when ``path`` holds a model that is not Qwen3-VL.
    """
    from transformers import AutoConfig, Qwen3VLForConditionalGeneration

    base_config = AutoConfig.from_pretrained(path, trust_remote_code=trust_remote_code)
    if base_config.model_type != "qwen3_vl":
        raise ValueError(
            f"{path}: the READ planner is built on Qwen3-VL (model_type 'qwen3_vl'), "
            f"got model_type {base_config.model_type!r}"
        )
    return Qwen3VLForConditionalGeneration.from_pretrained(
        path,
        dtype=torch_dtype(config.backbone_dtype),
        attn_implementation=config.backbone_attn_implementation,
        trust_remote_code=trust_remote_code,
    )


def build_qwen3_vl(config: ReadVLAConfig):
    """A randomly initialised ``Qwen3VLForConditionalGeneration`` of ``config.backbone_config``.

    Its embedding table has ``config.backbone_vocab_size`` rows (the placeholders included), in
    the config's dtype and attention implementation; the weights are transformers' own
    initialisation, for ``ReadVLAForPlanning(config)`` and ``AutoModel.from_config``.
    """
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    if config.backbone_config is None:
        raise ConfigError(
            "ReadVLAConfig.backbone_config is unset, so the backbone cannot be built from the config alone; "
            "build the planner with ReadVLAForPlanning.from_base(base, config), or load a saved one with "
            "from_pretrained (checkpoints written before backbone_config was recorded load that way too)"
        )
    settings = {
        k: v for k, v in config.backbone_config.items() if k not in ("model_type", "transformers_version")
    }
    base_config = Qwen3VLConfig(**settings)
    base_config._attn_implementation = config.backbone_attn_implementation
    model = Qwen3VLForConditionalGeneration(base_config).to(torch_dtype(config.backbone_dtype))
    rows = model.get_input_embeddings().weight.shape[0]
    if config.backbone_vocab_size is not None and rows != config.backbone_vocab_size:
        model.resize_token_embeddings(config.backbone_vocab_size, mean_resizing=False)
    return model


def unwrap(backbone) -> nn.Module:
    """The ``Qwen3VLForConditionalGeneration`` inside a peft wrapper (adapters stay injected)."""
    from peft import PeftModel

    return backbone.get_base_model() if isinstance(backbone, PeftModel) else backbone


def vision_language_model(backbone) -> nn.Module:
    """The inner ``Qwen3VLModel`` (vision tower + language model), with adapters injected."""
    return unwrap(backbone).model


def add_placeholder_rows(backbone, tokenizer, num_risk: int, num_queries: int, seed: int):
    """Add the placeholder tokens, grow the embedding table if needed and initialise their rows.

    Each placeholder row is drawn like an ordinary token's: the per-dimension mean of the
    existing rows plus their per-dimension spread times standard normal noise (seeded), so
    the placeholders start distinct and on the scale the language model expects.

    Returns:
        ``(risk_ids, traj_ids)``.
    """
    from read_vla.conventions import add_placeholder_tokens

    known = len(tokenizer)
    risk_ids, traj_ids = add_placeholder_tokens(tokenizer, num_risk, num_queries)
    embeddings = backbone.get_input_embeddings()
    if len(tokenizer) > embeddings.weight.shape[0]:
        # Rows beyond the placeholders are padding no token id reaches; their values are moot.
        backbone.resize_token_embeddings(
            len(tokenizer), pad_to_multiple_of=EMBEDDING_ROW_MULTIPLE, mean_resizing=False
        )
        embeddings = backbone.get_input_embeddings()
    weight = embeddings.weight
    with torch.no_grad():
        existing = weight[: min(known, weight.shape[0])].float()
        mean, spread = existing.mean(dim=0), existing.std(dim=0)
        generator = torch.Generator().manual_seed(seed)
        ids = risk_ids + traj_ids
        noise = torch.randn(len(ids), weight.shape[1], generator=generator).to(weight.device)
        weight[torch.tensor(ids, device=weight.device)] = (mean + spread * noise).to(weight.dtype)
    return risk_ids, traj_ids


def lora_target_regex(config: ReadVLAConfig) -> str:
    """A peft ``target_modules`` regex that matches only the language model's layers."""
    names = "|".join(config.lora_target_modules)
    return rf"(.*\.)?language_model\.layers\.\d+\.(.*\.)?({names})"


def apply_training_mode(backbone, config: ReadVLAConfig):
    """Wrap/freeze ``backbone`` (a ``Qwen3VLForConditionalGeneration``) for training per config.

    Returns:
        The backbone to use: a ``PeftModel`` for ``lora`` and ``frozen``, the model itself
        for ``full``.
    """
    from peft import LoraConfig, TrainableTokensConfig, get_peft_model

    ids = config.placeholder_ids
    if config.llm_training == "lora":
        peft_config = LoraConfig(
            r=config.lora_rank,
            lora_alpha=config.lora_alpha,
            lora_dropout=config.lora_dropout,
            target_modules=lora_target_regex(config),
            trainable_token_indices={"embed_tokens": ids},
            bias="none",
        )
        # Seeded: LoRA's A matrices are random, and from_base should be reproducible.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.init_seed)
            backbone = get_peft_model(backbone, peft_config)
    elif config.llm_training == "frozen":
        with warnings.catch_warnings():
            # peft warns that the LM head tied to the embedding table gets no adapter of its
            # own; planning never runs the LM head, and a merged export writes the one table.
            warnings.filterwarnings("ignore", message=".*tie_word_embeddings.*", category=UserWarning)
            backbone = get_peft_model(
                backbone, TrainableTokensConfig(target_modules=["embed_tokens"], token_indices=ids)
            )
    else:
        backbone.requires_grad_(False)
        unwrap(backbone).model.language_model.requires_grad_(True)
    set_vision_trainable(backbone, config)
    inner = unwrap(backbone).model
    full = config.llm_training == "full"
    upcast_trainable(inner.language_model if full else None, inner.visual)
    if config.gradient_checkpointing:
        enable_activation_checkpointing(
            unwrap(backbone), activation_checkpointing_kwargs={"use_reentrant": False}
        )
    return backbone


def enable_activation_checkpointing(model: nn.Module, activation_checkpointing_kwargs=None, **kwargs) -> None:
    """Recompute ``model``'s activations in backward, on every transformers 5.x.

    transformers renamed ``gradient_checkpointing_enable(gradient_checkpointing_kwargs=...)`` to
    ``activation_checkpointing_enable(activation_checkpointing_kwargs=...)`` within 5.x (5.17
    has only the old name, 5.27 warns on it).
    """
    if hasattr(model, "activation_checkpointing_enable"):
        model.activation_checkpointing_enable(
            activation_checkpointing_kwargs=activation_checkpointing_kwargs, **kwargs
        )
    else:
        model.gradient_checkpointing_enable(
            gradient_checkpointing_kwargs=activation_checkpointing_kwargs, **kwargs
        )


def disable_activation_checkpointing(model: nn.Module) -> None:
    """Stop recomputing activations (either transformers 5.x name, as above)."""
    if hasattr(model, "activation_checkpointing_disable"):
        model.activation_checkpointing_disable()
    else:
        model.gradient_checkpointing_disable()


def vision_parameter_names(backbone, config: ReadVLAConfig) -> list[str]:
    """Names (relative to the unwrapped backbone) of the vision weights that train per config."""
    names = []
    for name, _ in unwrap(backbone).model.visual.named_parameters():
        merger = name.startswith("merger.") or name.startswith("deepstack_merger_list.")
        if config.train_vision or (config.train_merger and merger):
            names.append(f"model.visual.{name}")
    return names


def set_vision_trainable(backbone, config: ReadVLAConfig) -> None:
    visual = unwrap(backbone).model.visual
    visual.requires_grad_(False)
    trained = set(vision_parameter_names(backbone, config))
    for name, parameter in visual.named_parameters():
        if f"model.visual.{name}" in trained:
            parameter.requires_grad_(True)


def freeze(backbone) -> None:
    """Make every backbone weight non-trainable (inference)."""
    backbone.requires_grad_(False)
