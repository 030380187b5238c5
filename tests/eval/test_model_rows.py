"""Running a model over rows: batches in order, targets kept from the model, eval mode, no rows."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from read_vla.eval import PlanningModel
from read_vla.eval.model_rows import as_planning_model, forward_rows, plan_rows
from tests.eval.fake_planner import FakeModel, closed_form_plans, fake_collator

ROWS = [
    {"ego_velocity": [v, 0.0], "trajectory": np.zeros((8, 3)), "token": f"t{v}"}
    for v in (2.0, 4.0, 6.0, 8.0, 10.0)
]


def test_forward_rows_plans_every_row_in_order_across_batches():
    model = FakeModel(factor=2.0)
    plans = forward_rows(PlanningModel(model, fake_collator, "cpu"), ROWS, batch_size=2)
    assert [len(call["velocity"]) for call in model.calls] == [2, 2, 1]
    np.testing.assert_allclose(plans, closed_form_plans(ROWS, 2.0), rtol=0, atol=1e-5)
    assert plans[4, -1, 0] == pytest.approx(2.0 * 10.0 * 4.0)  # the last row: 2 x 10 m/s for 4 s


def test_plan_rows_restores_the_training_mode_and_times_the_pass():
    model = FakeModel()
    chunk = plan_rows(PlanningModel(model, fake_collator, "cpu"), ROWS[:3])
    assert model.modes == [False] and model.training  # nn.Module starts in training mode
    assert chunk.field is None and chunk.selected is None
    assert chunk.trajectories.shape == (3, 8, 3) and chunk.proposals.shape == (3, 1, 8, 3)
    assert set(chunk.batch) == {"velocity", "trajectory"}  # the collator's batch, targets included
    with pytest.raises(ValueError, match="field selection needs a risk field"):
        plan_rows(PlanningModel(model, fake_collator, "cpu"), ROWS[:1], select_margin=0.1)


def test_no_rows_give_no_plans_without_calling_the_model():
    class Unused(torch.nn.Module):
        class config:
            num_poses = 8
            uses_field = True

        def forward(self, **batch):
            raise AssertionError("called")

    planner = PlanningModel(Unused(), collator=None, device="cpu")
    assert forward_rows(planner, [], batch_size=4).shape == (0, 8, 3)
    plans, values, *rest = forward_rows(planner, [], batch_size=4, with_field=True)
    assert plans.shape == (0, 8, 3) and values is None


def test_a_planner_is_anything_with_a_model_a_collator_and_a_device():
    class Loaded:  # as read_vla.planner.Planner is
        model, collator, device = FakeModel(), staticmethod(fake_collator), "cpu"

    planner = as_planning_model(Loaded())
    assert planner.module is Loaded.model and planner.model is Loaded.model
    with pytest.raises(
        TypeError, match="a planner needs model, collator and device .*; str has no model, collator, device"
    ):
        as_planning_model("outputs/tiny/model")
