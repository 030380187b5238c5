"""Plots of risk fields, trajectories, refinement and data, drawn in the ego frame.

Every BEV plot shows the ego frame as a driver sees it: x forward points up the page and
y left points to the left of the page. Submodules import matplotlib (Agg canvas only, no
pyplot state) when they are first used, so ``import read_vla.viz`` stays cheap.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "plot_field": "field",
    "plot_refinement": "field",
    "plot_risk_distribution": "field",
    "field_demo": "field",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
