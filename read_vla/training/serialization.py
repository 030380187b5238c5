"""Safe (pickle-free) serialisation of optimizer, scheduler and RNG states.

Optimizer and RNG states are nested Python structures with tensors inside. They are
stored as one safetensors file each: the tensors as entries, the structure as JSON in
the file's metadata, with tensors replaced by ``{"__tensor__": key}``, tuples by
``{"__tuple__": [...]}`` and mappings with non-string keys by ``{"__items__": [[k, v], ...]}``.
Nothing is ever unpickled on load.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

_METADATA_KEY = "read_vla_structure"


def encode_structure(obj: Any, tensors: dict[str, torch.Tensor], path: str = "") -> Any:
    """Replace tensors in ``obj`` by references into ``tensors`` (filled in place).

    Raises:
        TypeError: naming the path of a value that is neither a tensor, a number, a string,
            None, nor a list/tuple/dict of those.
    """
    if isinstance(obj, torch.Tensor):
        key = path or "value"
        tensors[key] = obj.detach().cpu().contiguous()
        return {"__tensor__": key}
    if isinstance(obj, np.ndarray):
        key = path or "value"
        tensors[key] = torch.from_numpy(np.ascontiguousarray(obj))
        return {"__ndarray__": key}
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, tuple):
        return {"__tuple__": [encode_structure(v, tensors, f"{path}.{i}") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [encode_structure(v, tensors, f"{path}.{i}") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj) and not any(k.startswith("__") for k in obj):
            return {k: encode_structure(v, tensors, f"{path}.{k}" if path else k) for k, v in obj.items()}
        return {
            "__items__": [
                [encode_structure(k, tensors, f"{path}.key{i}"), encode_structure(v, tensors, f"{path}.{k}")]
                for i, (k, v) in enumerate(obj.items())
            ]
        }
    raise TypeError(f"cannot serialise {type(obj).__name__} at '{path or 'root'}' without pickle")


def decode_structure(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Inverse of ``encode_structure``."""
    if isinstance(obj, list):
        return [decode_structure(v, tensors) for v in obj]
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__ndarray__" in obj:
            return tensors[obj["__ndarray__"]].numpy()
        if "__tuple__" in obj:
            return tuple(decode_structure(v, tensors) for v in obj["__tuple__"])
        if "__items__" in obj:
            return {decode_structure(k, tensors): decode_structure(v, tensors) for k, v in obj["__items__"]}
        return {k: decode_structure(v, tensors) for k, v in obj.items()}
    return obj


def save_structure(obj: Any, path: str | Path) -> None:
    """Write a nested structure with tensors as one safetensors file (no pickle)."""
    tensors: dict[str, torch.Tensor] = {}
    structure = encode_structure(obj, tensors)
    save_file(tensors, str(path), metadata={_METADATA_KEY: json.dumps(structure)})


def load_structure(path: str | Path) -> Any:
    """Read what ``save_structure`` wrote.

    Raises:
        ValueError: when the file was not written by ``save_structure``.
    """
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata() or {}
        if _METADATA_KEY not in metadata:
            raise ValueError(f"{path} holds no {_METADATA_KEY} metadata; it was not written by read_vla")
        tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    return decode_structure(json.loads(metadata[_METADATA_KEY]), tensors)


# ---------------------------------------------------------------------------- RNG
def rng_state() -> dict:
    """The Python, NumPy, torch CPU and (when initialised) CUDA generator states."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),  # noqa: NPY002 - the legacy global generator is what libraries draw from
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore generators from ``rng_state()``'s output (CUDA only when present on both sides)."""

    def as_tuple(value):
        return tuple(as_tuple(v) for v in value) if isinstance(value, (list, tuple)) else value

    random.setstate(as_tuple(state["python"]))
    name, keys, pos, has_gauss, cached = state["numpy"]
    numpy_state = (name, np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(cached))
    np.random.set_state(numpy_state)  # noqa: NPY002
    torch.set_rng_state(state["torch"].to(torch.uint8))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.to(torch.uint8) for s in state["cuda"]])
