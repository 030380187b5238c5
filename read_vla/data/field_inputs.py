"""The rule-based field of scene rows: the agents' future boxes, velocities and the raster.

One conversion from schema rows to the inputs of ``read_vla.field.rule_based``, used by the
collator (the dense target of the rule-based control, ``field_weight_dense``) and by
``read-vla evaluate --rule-based-field``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from read_vla.data.schema import NON_DRIVABLE_SHAPE, NUM_AGENT_SLICES
from read_vla.field.grid import FieldGrid
from read_vla.field.rule_based import RuleBasedFieldConfig, rule_based_values


def agent_inputs(rows: Sequence[Mapping], num_slices: int):
    """``(boxes (B, T, N, 5), valid (B, T, N), velocities (B, N, 2))`` of the rows' agents.

    Slice ``k`` holds the boxes at ``t_{k+1}`` (the stored slice 0 is the present); ``N`` is
    the largest agent count of the batch (at least 1), padded with invalid boxes.
    """
    if num_slices > NUM_AGENT_SLICES - 1:
        raise ValueError(f"scenes store {NUM_AGENT_SLICES - 1} future agent slices, asked for {num_slices}")
    T = num_slices
    counts = [len((row.get("agents") or {}).get("boxes", [])) for row in rows]
    count = max(counts + [1])
    boxes = np.zeros((len(rows), T, count, 5), dtype=np.float32)
    valid = np.zeros((len(rows), T, count), dtype=bool)
    velocities = np.zeros((len(rows), count, 2), dtype=np.float32)
    for b, (row, a) in enumerate(zip(rows, counts)):
        if not a:
            continue
        agents = row["agents"]
        stored = np.asarray(agents["boxes"], dtype=np.float32)
        if stored.shape != (a, NUM_AGENT_SLICES, 5):
            raise ValueError(
                f"row {b}: 'agents.boxes' must have shape (A, {NUM_AGENT_SLICES}, 5), got {stored.shape}"
            )
        boxes[b, :, :a] = stored[:, 1 : T + 1].transpose(1, 0, 2)
        stored_valid = np.asarray(agents.get("valid", np.ones((a, NUM_AGENT_SLICES))), dtype=bool)
        valid[b, :, :a] = stored_valid[:, 1 : T + 1].T
        velocities[b, :a] = np.asarray(agents["velocity"], dtype=np.float32).reshape(a, 2)
    return torch.from_numpy(boxes), torch.from_numpy(valid), torch.from_numpy(velocities)


def stored_non_drivable(rows: Sequence[Mapping]) -> torch.Tensor:
    """``(B, 80, 64)`` bool: the rows' stored non-drivable rasters (all False where absent)."""
    out = np.zeros((len(rows), *NON_DRIVABLE_SHAPE), dtype=bool)
    for b, row in enumerate(rows):
        raster = row.get("non_drivable")
        if raster is not None:
            raster = np.asarray(raster, dtype=bool)
            if raster.shape == NON_DRIVABLE_SHAPE:
                out[b] = raster
    return torch.from_numpy(out)


def rule_based_target(
    rows: Sequence[Mapping],
    grid: FieldGrid,
    non_drivable: torch.Tensor,
    config: RuleBasedFieldConfig | None = None,
) -> torch.Tensor:
    """``(B, T, H, W)`` float32: the rule-based field's values at the cell centres of the rows."""
    boxes, valid, velocities = agent_inputs(rows, grid.num_slices)
    return rule_based_values(grid, boxes, valid, velocities, non_drivable, config)
