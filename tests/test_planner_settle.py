"""Plans a person can trust: no backward creep, headings only where there is motion, real devices."""

import pytest
import torch

from read_vla.planner import check_device, settle_trajectory


def test_a_stopping_plan_stops_instead_of_driving_backwards():
    # The demo planner's end of a stop: x 8.83 -> 8.68 -> 8.24 m at 3 - 4 s, heading swinging.
    plan = torch.tensor(
        [
            [2.0, 0, 0],
            [4, 0, 0],
            [6, 0, 0],
            [7.5, 0, 0],
            [8.5, 0, 0],
            [8.83, 0.0, 0.05],
            [8.68, 0.02, 0.9],
            [8.24, 0.05, 1.5],
        ]
    )
    settled = settle_trajectory(plan)
    torch.testing.assert_close(settled[:6], plan[:6])  # forward motion is left alone
    torch.testing.assert_close(settled[6:, :2], plan[5, :2].expand(2, 2))  # then it stands
    torch.testing.assert_close(settled[6:, 2], torch.full((2,), 0.05))  # and keeps its heading
    assert bool((settled[1:, 0] >= settled[:-1, 0]).all())
    kept = settle_trajectory(plan, allow_reverse=True)
    torch.testing.assert_close(kept[:, :2], plan[:, :2])


def test_headings_follow_motion_only_when_there_is_motion():
    creep = torch.tensor([[0.05 * (k + 1), 0.0, 0.3 * k] for k in range(8)])  # 0.1 m/s, spinning
    settled = settle_trajectory(creep)
    assert torch.equal(settled[:, 2], torch.zeros(8))  # the ego's heading 0 throughout
    torch.testing.assert_close(settled[:, :2], creep[:, :2])
    turning = torch.tensor([[3.0 * (k + 1), 0.1 * k**2, 0.05 * k] for k in range(8)])  # 6 m/s
    assert torch.equal(settle_trajectory(turning), turning)
    batch = torch.stack([creep, turning])[None]  # any leading dims
    assert settle_trajectory(batch).shape == (1, 2, 8, 3)


def test_devices_this_machine_lacks_are_one_clear_error():
    assert check_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="not a torch device"):
        check_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no usable CUDA GPU .* use --device cpu"):
            check_device("cuda")
