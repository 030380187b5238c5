"""read_vla: fine-tune Qwen3-VL into a driving planner with a learned, continuous risk field (READ)."""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "Planner": "read_vla.planner",
    "Plan": "read_vla.planner",
    "FieldGrid": "read_vla.field",
    "GaussianRiskField": "read_vla.field",
    "RefineConfig": "read_vla.refine",
    "refine_trajectories": "read_vla.refine",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str):
    # Lazy: `import read_vla` must not pull in transformers.
    if name not in _EXPORTS:
        raise AttributeError(f"module 'read_vla' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
