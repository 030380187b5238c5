"""Rows -> the rule-based field's inputs, and the collator's dense target."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from read_vla.data.field_inputs import agent_inputs, rule_based_target, stored_non_drivable
from read_vla.data.schema import NUM_AGENT_SLICES
from read_vla.field import FieldGrid, rule_based_values


def _row(boxes, velocity, valid=None):
    boxes = np.asarray(boxes, dtype=np.float32)
    return {
        "agents": {
            "boxes": boxes.tolist(),
            "valid": (np.ones(boxes.shape[:2], bool) if valid is None else valid).tolist(),
            "velocity": velocity,
        },
        "non_drivable": np.zeros((80, 64), bool),
    }


def _track(x0, vx, y=0.0):
    t = 0.5 * np.arange(NUM_AGENT_SLICES)
    return [[x0 + vx * ti, y, 0.0, 4.5, 2.0] for ti in t]


def test_agent_inputs_take_the_future_slices_and_pad_to_the_largest_count():
    valid = np.ones((2, NUM_AGENT_SLICES), bool)
    valid[1, 3] = False
    rows = [
        _row([_track(10.0, 2.0)], [[2.0, 0.0]]),
        _row([_track(20, 0), _track(30, 1, 3)], [[0, 0], [1, 0]], valid),
        {},
    ]
    boxes, mask, velocities = agent_inputs(rows, 8)
    assert boxes.shape == (3, 8, 2, 5) and mask.shape == (3, 8, 2) and velocities.shape == (3, 2, 2)
    # slice k is t = 0.5 (k + 1): the stored slice 0 (the present) is dropped
    assert boxes[0, :, 0, 0].tolist() == pytest.approx([10.0 + 2.0 * 0.5 * (k + 1) for k in range(8)])
    assert mask[0].tolist() == [[True, False]] * 8  # padding is invalid
    assert not mask[1, 2, 1] and mask[1, 1, 1]  # stored slice 3 is output slice 2
    assert not mask[2].any()
    assert velocities[1, 1].tolist() == [1.0, 0.0]


def test_rule_based_target_equals_the_field_module_on_the_rows():
    grid = FieldGrid()
    row = _row([_track(15.0, 3.0, -2.0)], [[3.0, 0.0]])
    row["non_drivable"][:, :10] = True
    non_drivable = stored_non_drivable([row])
    target = rule_based_target([row], grid, non_drivable)
    boxes = torch.tensor(np.asarray(row["agents"]["boxes"], np.float32)[:, 1:9].transpose(1, 0, 2))[None]
    expected = rule_based_values(grid, boxes, None, torch.tensor([[[3.0, 0.0]]]), non_drivable)
    torch.testing.assert_close(target, expected)
    assert target.shape == (1, 8, 80, 64)
    assert target[0, :, :, 0].min() == 1.0  # non-drivable cells carry the full boundary risk
    road = target[0, 3].clone()
    road[:, :16] = 0.0  # away from the boundary's reach
    i, j = divmod(int(road.argmax()), 64)
    # the agent's repulsion peak moves with it (x = 15 + 3 * 2 s, shifted ahead by its speed)
    assert 20.0 <= grid.cell_centers()[i, j, 0] <= 24.0


def test_agent_inputs_reject_a_wrong_box_shape():
    row = _row([_track(10.0, 0.0)[:5]], [[0.0, 0.0]])
    with pytest.raises(
        ValueError, match=r"row 0: 'agents.boxes' must have shape \(A, 9, 5\), got \(1, 5, 5\)"
    ):
        agent_inputs([row], 8)
