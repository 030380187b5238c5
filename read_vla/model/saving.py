"""Checkpoint layout of the READ planner: safetensors and JSON only, written atomically.

```
config.json                      ReadVLAConfig
heads.safetensors                field decoder and trajectory head weights
statistics.json                  dataset statistics the targets are normalised with
processor/                       Qwen3-VL processor whose tokenizer knows the placeholders
adapter/                         peft adapter: LoRA weights and the placeholder embedding rows
backbone_trainable.safetensors   vision weights trained beside an adapter (train_vision/merger)
backbone/                        a full Qwen3-VL checkpoint (``full`` mode, or a merged export)
README.md                        the model card (read_vla.model.hub)
```

An adapter checkpoint holds ``adapter/`` and needs the base model at load time (the path in
the config, or ``base_model_name_or_path``); a full or merged one holds ``backbone/`` and
stands alone.
"""

from __future__ import annotations

import copy
import warnings
from contextlib import contextmanager
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from read_vla.files import atomic_dir
from read_vla.statistics import STATISTICS_FILE, read_statistics, write_statistics

from . import backbone as backbone_lib
from .configuration_read_vla import ReadVLAConfig
from .precision import upcast_trainable

HEADS_FILE = "heads.safetensors"
VISION_FILE = "backbone_trainable.safetensors"
ADAPTER_DIR = "adapter"
BACKBONE_DIR = "backbone"
PROCESSOR_DIR = "processor"
CARD_FILE = "README.md"  # the model card (read_vla.model.hub)


def _heads_state(model) -> dict[str, torch.Tensor]:
    state = {}
    for prefix in ("field_decoder", "trajectory_head"):
        for key, value in getattr(model, prefix).state_dict().items():
            state[f"{prefix}.{key}"] = value.detach().to("cpu").contiguous()
    return state


def save(model, save_directory, *, overwrite: bool, merged: bool, card: str | None = None) -> None:
    """Write ``model`` to ``save_directory`` (see the module docstring for the layout).

    ``card``: the model card, written as ``README.md`` (``read_vla.model.hub``).
    """
    from peft import PeftModel

    target = Path(save_directory)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists; pass overwrite=True to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(target) as tmp:
        model.config.save_pretrained(str(tmp))
        save_file(_heads_state(model), str(tmp / HEADS_FILE), metadata={"format": "pt"})
        write_statistics(tmp / STATISTICS_FILE, model.statistics, model.statistics_extra)
        if model.processor is not None:
            model.processor.save_pretrained(str(tmp / PROCESSOR_DIR))
        backbone = model.backbone
        if isinstance(backbone, PeftModel) and not merged:
            # The embedding table may have grown; the adapter stores only the placeholder rows.
            backbone.save_pretrained(str(tmp / ADAPTER_DIR), save_embedding_layers=False)
            names = backbone_lib.vision_parameter_names(backbone, model.config)
            if names:
                inner = backbone_lib.unwrap(backbone)
                tensors = {n: inner.get_parameter(n).detach().to("cpu").contiguous() for n in names}
                save_file(tensors, str(tmp / VISION_FILE), metadata={"format": "pt"})
        else:
            full = backbone
            if isinstance(backbone, PeftModel):
                full = copy.deepcopy(backbone).merge_and_unload()
            full.save_pretrained(str(tmp / BACKBONE_DIR), safe_serialization=True)
        if card is not None:
            (tmp / CARD_FILE).write_text(card)


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """``safetensors.torch.load_file`` with one clear error for a truncated or corrupt file."""
    try:
        return load_file(str(path))
    except Exception as error:  # safetensors raises its own SafetensorError for a bad header
        raise ValueError(
            f"{path} cannot be read ({_first_line(error)}); the file is truncated or damaged: copy it again "
            "from the training run's output or export the model again"
        ) from None


@contextmanager
def _reading(path, what: str):
    """Turn a library's error while reading ``path`` into one line naming it and what to do."""
    try:
        yield
    except (OSError, ValueError, RuntimeError, KeyError) as error:
        raise ValueError(
            f"{path}: cannot load the {what} ({_first_line(error)}); the files are missing, truncated or "
            "damaged: copy them again from the training run's output or export the model again"
        ) from None
    except Exception as error:
        if type(error).__name__ != "SafetensorError":
            raise
        raise ValueError(
            f"{path}: cannot load the {what} ({_first_line(error)}); a weights file is truncated or "
            "damaged: copy it again from the training run's output or export the model again"
        ) from None


def _load_adapter_backbone(directory: Path, config, base_model_name_or_path, is_trainable, trust_remote_code):
    """The base Qwen3-VL with the checkpoint's LoRA adapter (and its trained vision weights)."""
    from peft import PeftModel

    base = str(base_model_name_or_path or config.base_model_name_or_path)
    try:
        model = backbone_lib.load_qwen3_vl(base, config, trust_remote_code)
    except (OSError, ValueError) as error:
        raise ValueError(
            f"{directory} is an adapter checkpoint and its base model {base} cannot be loaded "
            f"({_first_line(error)}); pass the base model's folder or hub id (read-vla infer --base, "
            "base_model_name_or_path=...)"
        ) from None
    rows = model.get_input_embeddings().weight.shape[0]
    if config.backbone_vocab_size is not None and rows < config.backbone_vocab_size:
        model.resize_token_embeddings(config.backbone_vocab_size, mean_resizing=False)
    elif config.backbone_vocab_size is not None and rows != config.backbone_vocab_size:
        raise ValueError(
            f"{base}: the base model has {rows} embedding rows but the checkpoint was trained with "
            f"{config.backbone_vocab_size}; pass the base model it was trained from"
        )
    with warnings.catch_warnings():
        # See backbone.apply_training_mode: the tied LM head is never run by the planner.
        warnings.filterwarnings("ignore", message=".*tie_word_embeddings.*", category=UserWarning)
        with _reading(directory / ADAPTER_DIR, "LoRA adapter"):
            backbone = PeftModel.from_pretrained(
                model, str(directory / ADAPTER_DIR), is_trainable=is_trainable
            )
    if is_trainable:
        # Before the copy below: trained vision weights come back into float32 storage exactly.
        backbone_lib.set_vision_trainable(backbone, config)
        upcast_trainable(None, backbone_lib.unwrap(backbone).model.visual)
    if (directory / VISION_FILE).is_file():
        tensors = _load_tensors(directory / VISION_FILE)
        inner = backbone_lib.unwrap(backbone)
        unknown = [n for n in tensors if n not in dict(inner.named_parameters())]
        if unknown:
            raise ValueError(f"{directory / VISION_FILE}: unknown backbone weights {unknown[:3]}")
        with torch.no_grad():
            for name, value in tensors.items():
                inner.get_parameter(name).copy_(value)
    return backbone


def _load_heads(planner, directory: Path) -> None:
    """The field decoder's and the trajectory head's weights, each checked against the config."""
    state = _load_tensors(directory / HEADS_FILE)
    expected = set(_heads_state(planner))
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise ValueError(
            f"{directory / HEADS_FILE}: does not match the config's heads "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    built = _heads_state(planner)
    for name in sorted(state):
        if state[name].shape != built[name].shape:
            raise ValueError(
                f"{directory / HEADS_FILE}: weight {name} has shape {tuple(state[name].shape)} but "
                f"{directory / 'config.json'} builds {tuple(built[name].shape)}; the config no longer matches "
                "the weights: restore it from the training run (its model/config.json)"
            )
    for prefix in ("field_decoder", "trajectory_head"):
        part = {k[len(prefix) + 1 :]: v for k, v in state.items() if k.startswith(prefix + ".")}
        getattr(planner, prefix).load_state_dict(part, strict=False)


def load(cls, directory, *, base_model_name_or_path=None, is_trainable=False, trust_remote_code=False):
    """Load a planner written by ``save`` (adapter, full or merged layout)."""

    directory = Path(directory)
    if not (directory / "config.json").is_file():
        raise FileNotFoundError(
            f"{directory}: no config.json; expected a read_vla checkpoint written by save_pretrained"
        )
    try:
        config = ReadVLAConfig.from_pretrained(str(directory))
    except (OSError, ValueError, TypeError, KeyError) as error:
        raise ValueError(
            f"{directory / 'config.json'} is not a valid read_vla config ({_first_line(error)}); restore it "
            "from the training run's output (model/config.json) or export the model again"
        ) from None
    if not (directory / HEADS_FILE).is_file():
        raise FileNotFoundError(f"{directory}: missing {HEADS_FILE}; the checkpoint is incomplete")

    if (directory / BACKBONE_DIR / "config.json").is_file():
        with _reading(directory / BACKBONE_DIR, "backbone"):
            model = backbone_lib.load_qwen3_vl(directory / BACKBONE_DIR, config, trust_remote_code)
        backbone = backbone_lib.apply_training_mode(model, config) if is_trainable else model
    elif (directory / ADAPTER_DIR / "adapter_config.json").is_file():
        backbone = _load_adapter_backbone(
            directory, config, base_model_name_or_path, is_trainable, trust_remote_code
        )
    else:
        raise FileNotFoundError(
            f"{directory}: holds neither {ADAPTER_DIR}/adapter_config.json nor {BACKBONE_DIR}/config.json; "
            "the checkpoint is incomplete"
        )
    if not is_trainable:
        backbone_lib.freeze(backbone)

    planner = cls(config, backbone)
    _load_heads(planner, directory)
    if not (directory / STATISTICS_FILE).is_file():
        # Without them the targets would be de-normalised with the identity: different plans, no error.
        raise FileNotFoundError(
            f"{directory}: missing {STATISTICS_FILE}, the dataset statistics its targets were normalised with; "
            "the checkpoint is incomplete: copy it from the training run's model folder"
        )
    statistics, extra = read_statistics(directory / STATISTICS_FILE, config.num_poses)
    planner.set_statistics({**statistics, **extra}, source=str(directory / STATISTICS_FILE))
    if (directory / PROCESSOR_DIR).is_dir():
        from transformers import AutoProcessor

        with _reading(directory / PROCESSOR_DIR, "processor"):
            planner.processor = AutoProcessor.from_pretrained(
                str(directory / PROCESSOR_DIR), trust_remote_code=trust_remote_code
            )
    if is_trainable:
        return planner.train()
    planner.requires_grad_(False)
    return planner.eval()
