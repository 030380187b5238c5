"""Datasets of prompt + image + trajectory: schema, builders, the synthetic world, the collators, driving QA.

The model never tokenises: prompts, image sizing and field targets are built here. Names
are imported lazily so ``import read_vla.data`` stays light.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "SCHEMA_VERSION": "read_vla.data.schema",
    "scene_features": "read_vla.data.schema",
    "validate_row": "read_vla.data.schema",
    "encode_row": "read_vla.data.schema",
    "decode_row": "read_vla.data.schema",
    "check_compatible": "read_vla.data.schema",
    "DatasetStatistics": "read_vla.data.dataset_statistics",
    "compute_statistics": "read_vla.data.dataset_statistics",
    "load_scenes": "read_vla.data.io",
    "load_statistics": "read_vla.data.io",
    "write_dataset_statistics": "read_vla.data.io",
    "build_synthetic": "read_vla.data.builders",
    "build_from_records": "read_vla.data.builders",
    "build_driving_qa": "read_vla.data.qa_builder",
    "load_driving_qa": "read_vla.data.qa_builder",
    "RecordError": "read_vla.data.records",
    "record_to_row": "read_vla.data.records",
    "ReadVLACollator": "read_vla.data.collator",
    "build_messages": "read_vla.data.prompt",
    "make_scene": "read_vla.data.synthetic",
    "SyntheticConfig": "read_vla.data.synthetic",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'read_vla.data' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
