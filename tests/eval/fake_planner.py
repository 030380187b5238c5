"""A stand-in planning model for the evaluation tests: no backbone, plans in closed form.

It plans each scene at ``speed_factor`` times the ego's speed, straight ahead (pose ``k`` at
``x = factor * v * t_k``), so every score of its plans can be computed without it.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

TIMES = 0.5 * (np.arange(8) + 1)


def closed_form_plans(rows, factor: float) -> np.ndarray:
    """``(N, 8, 3)``: the fake model's plans of ``rows``, float32 as a model's output is."""
    speeds = np.array([float(np.hypot(*row["ego_velocity"])) for row in rows])
    plans = np.zeros((len(rows), 8, 3))
    plans[:, :, 0] = factor * speeds[:, None] * TIMES
    return plans.astype(np.float32)


class FakeModel(torch.nn.Module):
    """Plans at ``factor`` times the ego speed; records every batch it is called on."""

    def __init__(self, factor: float = 0.5):
        super().__init__()
        self.factor = factor
        self.config = SimpleNamespace(uses_field=False, num_poses=8)
        self.calls: list[dict] = []
        self.modes: list[bool] = []

    def forward(self, velocity=None, trajectory=None):
        if trajectory is not None:
            raise AssertionError("a training target reached the model")
        self.calls.append({"velocity": velocity})
        self.modes.append(self.training)
        speed = velocity.norm(dim=-1, keepdim=True)  # (B, 1)
        times = torch.tensor(TIMES, dtype=torch.float32)
        plans = torch.zeros(len(velocity), 8, 3)
        plans[:, :, 0] = self.factor * speed * times
        return SimpleNamespace(
            trajectory=plans, proposals=plans[:, None], scores=torch.zeros(len(velocity), 1)
        )


def fake_collator(rows) -> dict:
    """The ego velocity of each row, and its expert as a training target the model must not see."""
    return {
        "velocity": torch.tensor(np.array([row["ego_velocity"] for row in rows]), dtype=torch.float32),
        "trajectory": torch.tensor(np.array([row["trajectory"] for row in rows]), dtype=torch.float32),
    }
