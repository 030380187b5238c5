"""NAVSIM / OpenScene logs, camera images and nuPlan maps as scene datasets, without the devkits.

``build_navsim`` (and ``data_prep/build_navsim.py``) reads ``navsim_logs/<split>/*.pkl``
with a restricted unpickler, chooses scenes as NAVSIM's ``SceneFilter`` does, and writes
one schema row per scene with the map read from the nuPlan GPKG files (pyogrio, shapely 2,
pyproj: ``pip install -e ".[navsim]"``).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "NavsimDataError": "read_vla.data.navsim.pickles",
    "load_log": "read_vla.data.navsim.pickles",
    "SceneFilter": "read_vla.data.navsim.scenes",
    "read_token_file": "read_vla.data.navsim.scenes",
    "select_scenes": "read_vla.data.navsim.scenes",
    "quaternion_yaw": "read_vla.data.navsim.scenes",
    "NuPlanMap": "read_vla.data.navsim.maps",
    "get_map": "read_vla.data.navsim.maps",
    "RowOptions": "read_vla.data.navsim.rows",
    "scene_row": "read_vla.data.navsim.rows",
    "build_navsim": "read_vla.data.navsim.build",
    "merge_datasets": "read_vla.data.navsim.merge",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'read_vla.data.navsim' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
