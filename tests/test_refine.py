"""Post-hoc refinement (Sec. 3.4): who moves, where to, and what is kept."""

import math

import pytest
import torch

from read_vla.field import FieldGrid
from read_vla.field.rule_based import rule_based_field
from read_vla.refine import (
    RefineConfig,
    field_quantile,
    refine_trajectories,
    trajectory_regulariser,
    trajectory_risk,
)

GRID = FieldGrid(x_max=40.0, y_min=-16.0, y_max=16.0)
TIMES = GRID.slice_times()  # 0.5 .. 4.0 s


def straight(speed=6.0, y=0.0):
    """``(K, 3)`` constant-speed straight trajectory along +x at lateral offset ``y``."""
    return torch.stack([speed * TIMES, torch.full_like(TIMES, y), torch.zeros_like(TIMES)], dim=-1)


def blob_field(centers):
    """Rule-based field of static 4.5 x 2 m cars, one scene per entry of ``centers`` (None: empty)."""
    B = len(centers)
    boxes = torch.zeros(B, GRID.num_slices, 1, 5)
    valid = torch.zeros(B, GRID.num_slices, 1, dtype=torch.bool)
    for b, center in enumerate(centers):
        if center is not None:
            boxes[b, :, 0] = torch.tensor([center[0], center[1], 0.0, 4.5, 2.0])
            valid[b] = True
    return rule_based_field(GRID, boxes, valid)


def second_differences(trajectory):
    points = torch.cat([torch.zeros(1, 2), trajectory[:, :2]])
    return torch.linalg.vector_norm(points[2:] - 2 * points[1:-1] + points[:-2], dim=-1)


# ---------------------------------------------------------------------------- behaviour
def test_straight_trajectory_leaves_a_high_risk_blob_smoothly_and_keeps_progress():
    field = blob_field([(20.0, 0.5)])
    initial = straight()[None]
    result = refine_trajectories(initial, field)
    assert bool(result.refined[0])
    before, after = float(result.risk_before[0]), float(result.risk_after[0])
    assert before > 0.2
    assert after <= 0.5 * before
    out = result.trajectories[0]
    # Moved sideways, away from the blob's centre (it sits at y = +0.5).
    assert float(out[5:7, 1].max()) < -1.5
    # Smooth: second differences (origin prepended) stay below 0.3 m, i.e. 1.2 m/s^2 at 0.5 s.
    assert float(second_differences(out).max()) < 0.3
    # Progress along the initial direction (+x) is kept.
    assert float(out[-1, 0]) >= float(initial[0, -1, 0]) - 0.05
    # Headings follow the direction of motion and stay wrapped.
    points = torch.cat([torch.zeros(1, 2), out[:, :2]])
    motion = points[2:] - points[:-2]
    direction = torch.atan2(motion[:, 1], motion[:, 0])
    assert float((out[:-1, 2] - direction).abs().max()) < 0.1
    # risk_after is the field's mean risk of the returned trajectory.
    expected = trajectory_risk(field, out[None, None, :, :2]).mean()
    torch.testing.assert_close(result.risk_after[0], expected)


def test_trajectory_below_rho_is_returned_bit_for_bit():
    field = blob_field([(20.0, 0.5)])
    for dtype in (torch.float32, torch.bfloat16, torch.float64):
        initial = (straight(y=9.0) + torch.tensor([0.0, 0.0, 0.013])).to(dtype)[None]
        result = refine_trajectories(initial, field)
        assert not bool(result.refined[0])
        assert result.trajectories.dtype == dtype
        assert torch.equal(result.trajectories, initial)
        assert torch.equal(result.risk_after, result.risk_before)
    # A risky trajectory is left alone too when rho is above its risk.
    risky = straight()[None]
    result = refine_trajectories(risky, field, RefineConfig(rho=0.9))
    assert not bool(result.refined[0]) and torch.equal(result.trajectories, risky)


def test_mixed_batch_refines_only_trajectories_above_rho():
    field = blob_field([(20.0, 0.5), None])
    candidates = torch.stack(
        [
            torch.stack([straight(), straight(y=9.0), straight(y=-0.5)]),  # scene 0: risky, clear, risky
            torch.stack([straight(), straight(y=9.0), straight(y=-0.5)]),  # scene 1: no agents at all
        ]
    )  # (B=2, M=3, K, 3)
    result = refine_trajectories(candidates, field)
    assert result.refined.tolist() == [[True, False, True], [False, False, False]]
    assert result.trajectories.shape == candidates.shape
    unchanged = ~result.refined
    assert torch.equal(result.trajectories[unchanged], candidates[unchanged])
    assert torch.equal(result.risk_after[unchanged], result.risk_before[unchanged])
    assert (result.risk_after[result.refined] <= 0.5 * result.risk_before[result.refined]).all()
    # Each refined candidate ends as if refined alone.
    alone = refine_trajectories(candidates[0, 2][None], field[0])
    torch.testing.assert_close(result.trajectories[0, 2], alone.trajectories[0], atol=1e-5, rtol=0)


class Affine:
    """``offset + scale * field``, duck-typed with ``query``, ``grid`` and ``batch_size`` only
    (no ``sample_grid``): a learned field whose drivable cells sit at a floor above 0."""

    def __init__(self, field, offset, scale):
        self.field, self.offset, self.scale = field, offset, scale
        self.grid, self.batch_size = field.grid, field.batch_size

    def query(self, points, slice_index):
        return self.offset + self.scale * self.field.query(points, slice_index)


def test_quantile_threshold_is_the_scenes_own_field_quantile():
    field = blob_field([(20.0, 0.5), (10.0, -3.0)])
    for q in (0.0, 0.5, 0.97, 1.0):
        expected = torch.quantile(field.sample_grid().reshape(2, -1), q, dim=1)
        torch.testing.assert_close(field_quantile(field, q), expected)
        # Without sample_grid the cell centres are queried: the same values.
        torch.testing.assert_close(field_quantile(Affine(field, 0.0, 1.0), q), expected, atol=1e-5, rtol=0)
    candidates = torch.stack([straight(), straight(y=9.0)])[None].expand(2, -1, -1, -1)
    result = refine_trajectories(candidates, field, RefineConfig(rho_quantile=0.97))
    torch.testing.assert_close(result.threshold, field_quantile(field, 0.97))
    assert result.refined.tolist() == [[True, False], [False, False]]
    absolute = refine_trajectories(candidates, field, RefineConfig(rho=0.25))
    assert torch.equal(absolute.threshold, torch.full((2,), 0.25))


def test_quantile_threshold_does_not_depend_on_the_fields_floor_or_scale():
    field = blob_field([(20.0, 0.5), None])
    candidates = torch.stack([straight(), straight(y=9.0), straight(y=-0.5)])[None].expand(2, -1, -1, -1)
    config = RefineConfig(rho_quantile=0.97, steps=0)
    plain = refine_trajectories(candidates, field, config)
    assert plain.refined.tolist() == [[True, False, True], [False, False, False]]
    raised = Affine(field, offset=0.3, scale=0.5)
    shifted = refine_trajectories(candidates, raised, config)
    assert torch.equal(shifted.refined, plain.refined)
    torch.testing.assert_close(shifted.threshold, 0.3 + 0.5 * plain.threshold, atol=1e-5, rtol=0)
    # An absolute rho below the floor refines every plan, the clear ones too.
    assert bool(refine_trajectories(candidates, raised, RefineConfig(rho=0.1, steps=0)).refined.all())


class MovingBlob:
    """A duck-typed field, nothing but ``query``: an isotropic blob ahead, slower than the ego."""

    def __init__(self):
        self.calls = 0

    def query(self, points, slice_index):
        self.calls += 1
        t = 0.5 * (slice_index.to(points.dtype) + 1)
        center_x = 10.0 + 3.0 * t  # 3 m/s: a 6 m/s ego catches up with it near t = 3.3 s
        d2 = (points[..., 0] - center_x) ** 2 + (points[..., 1] - 0.4) ** 2
        return torch.exp(-d2 / (2 * 2.0**2))


def test_works_with_a_duck_typed_field_and_does_not_touch_its_gradients():
    blob = MovingBlob()
    initial = straight()[None]
    result = refine_trajectories(initial, blob, RefineConfig(rho=0.05))
    assert bool(result.refined[0])
    assert float(result.risk_after[0]) <= 0.5 * float(result.risk_before[0])
    # One query for the initial risk, one per step, one for the final iterate, one for risk_after.
    assert blob.calls == RefineConfig().steps + 3

    field = blob_field([(20.0, 0.5)])
    field.weight.requires_grad_(True)
    refine_trajectories(initial, field)
    assert field.weight.grad is None


def test_headings_stay_wrapped_for_a_trajectory_heading_backwards():
    class Blob:
        def query(self, points, slice_index):
            return torch.exp(-((points[..., 0] + 20.0) ** 2 + (points[..., 1] - 0.3) ** 2) / (2 * 1.5**2))

    initial = torch.stack([-6.0 * TIMES, torch.zeros_like(TIMES), torch.full_like(TIMES, math.pi)], dim=-1)[
        None
    ]
    result = refine_trajectories(initial, Blob(), RefineConfig(rho=0.05))
    assert bool(result.refined[0])
    headings = result.trajectories[0, :, 2]
    assert bool(((headings > -math.pi) & (headings <= math.pi)).all())
    assert float(torch.cos(headings).max()) < -0.95  # still pointing backwards


def test_chunking_does_not_change_results():
    field = blob_field([(20.0, 0.5)])
    candidates = torch.stack([straight(y=y) for y in (-1.0, 0.0, 0.5, 1.5)])[None]
    whole = refine_trajectories(candidates, field)
    chunked = refine_trajectories(candidates, field, RefineConfig(chunk_poses=8))
    torch.testing.assert_close(chunked.trajectories, whole.trajectories, atol=1e-5, rtol=0)
    assert torch.equal(chunked.refined, whole.refined)


def test_refined_trajectory_never_ends_worse_on_the_objective():
    field = blob_field([(20.0, 0.5)])
    config = RefineConfig(lr=0.5, steps=10)  # a step size that overshoots
    initial = straight()[None, None]
    result = refine_trajectories(initial, field, config)

    def objective(trajectory):
        risk = trajectory_risk(field, trajectory[..., :2]).mean(-1)
        reg = trajectory_regulariser(trajectory[..., :2], trajectory[..., 2], initial, TIMES, config)
        return float(config.lambda_risk * risk + config.lambda_traj * reg)

    assert objective(result.trajectories) <= objective(initial) + 1e-6


# ---------------------------------------------------------------------------- L_traj terms
def only(**weights):
    zero = {name: 0.0 for name in RefineConfig.__dataclass_fields__ if name.endswith("_weight")}
    return RefineConfig(**{**zero, **weights})


def test_regulariser_is_zero_on_a_consistent_constant_velocity_trajectory():
    traj = torch.stack([5.0 * TIMES, 2.0 * TIMES, torch.full_like(TIMES, math.atan2(2.0, 5.0))], dim=-1)
    value = trajectory_regulariser(traj[:, :2], traj[:, 2], traj, TIMES, RefineConfig())
    assert float(value.abs()) < 1e-6


def test_regulariser_terms_in_closed_form():
    accel = 6.0  # constant acceleration from rest: p = a t^2 / 2
    traj = torch.stack([0.5 * accel * TIMES**2, torch.zeros_like(TIMES), torch.zeros_like(TIMES)], dim=-1)
    value = trajectory_regulariser(traj[:, :2], traj[:, 2], traj, TIMES, only(accel_weight=1.0))
    assert float(value) == pytest.approx((accel - 4.0) ** 2, rel=1e-5)
    assert float(trajectory_regulariser(traj[:, :2], traj[:, 2], traj, TIMES, only(jerk_weight=1.0))) < 1e-6

    initial = straight()
    pulled_back = initial[:, :2] - torch.tensor([1.0, 0.0])  # 1 m less progress at the end
    assert float(
        trajectory_regulariser(pulled_back, initial[:, 2], initial, TIMES, only(progress_weight=1.0))
    ) == (pytest.approx(1.0, rel=1e-5))
    ahead = initial[:, :2] + torch.tensor([1.0, 0.0])  # more progress costs nothing
    assert (
        float(trajectory_regulariser(ahead, initial[:, 2], initial, TIMES, only(progress_weight=1.0))) == 0.0
    )
    # keep: mean squared displacement; heading 90 degrees off the motion: 1 - cos = 1.
    shifted = initial[:, :2] + torch.tensor([0.0, 2.0])
    assert float(trajectory_regulariser(shifted, initial[:, 2], initial, TIMES, only(keep_weight=1.0))) == (
        pytest.approx(4.0)
    )
    sideways = torch.full_like(TIMES, math.pi / 2)
    value = trajectory_regulariser(initial[:, :2], sideways, initial, TIMES, only(heading_weight=1.0))
    assert float(value) == pytest.approx(1.0, rel=1e-5)


# ---------------------------------------------------------------------------- bad input
def test_bad_inputs_name_the_argument():
    field = blob_field([(20.0, 0.5)])
    with pytest.raises(ValueError, match=r"trajectories must have shape \(B, K, 3\) or \(B, M, K, 3\)"):
        refine_trajectories(torch.zeros(1, 8, 2), field)
    with pytest.raises(ValueError, match="trajectories have batch 2 but the field has batch_size 1"):
        refine_trajectories(torch.zeros(2, 8, 3), field)
    with pytest.raises(ValueError, match="times must be finite, positive and strictly increasing"):
        refine_trajectories(straight()[None], field, times=torch.tensor([0.5, 1, 1, 2, 2.5, 3, 3.5, 4]))
    with pytest.raises(ValueError, match=r"times must have shape \(K,\) = \(8,\)"):
        refine_trajectories(straight()[None], field, times=torch.arange(1.0, 5.0))
    with pytest.raises(ValueError, match="trajectories contain NaN or Inf"):
        refine_trajectories(torch.full((1, 8, 3), math.nan), field)
    with pytest.raises(TypeError, match="field must have a query"):
        refine_trajectories(straight()[None], object())
    with pytest.raises(ValueError, match="RefineConfig.lr must be > 0"):
        RefineConfig(lr=0.0)
    with pytest.raises(ValueError, match="RefineConfig.steps must be an integer >= 0"):
        RefineConfig(steps=-1)
    with pytest.raises(ValueError, match="RefineConfig.keep_weight must be >= 0"):
        RefineConfig(keep_weight=-0.1)
    with pytest.raises(ValueError, match=r"RefineConfig.rho_quantile must lie in \[0, 1\], got 1.5"):
        RefineConfig(rho_quantile=1.5)
    with pytest.raises(TypeError, match="rho_quantile needs the whole field: MovingBlob has neither"):
        refine_trajectories(straight()[None], MovingBlob(), RefineConfig(rho_quantile=0.9))


def test_refinement_does_not_rotate_a_standing_vehicle():
    # A near-standstill plan (creeping 0.1 m per 0.5 s) beside a parked car: refinement may
    # shift it, but headings turn only as far as the motion supports.
    creep = straight(speed=0.2)
    field = blob_field([(1.5, 1.2)])
    result = refine_trajectories(creep[None], field, RefineConfig(rho=0.0))
    assert bool(result.refined[0])
    out = result.trajectories[0]
    assert float(out[:, 1].abs().max()) > 0.3  # nudged sideways, away from the car ...
    turned = out[:, 2].abs()
    driven = 0.1 * torch.arange(1, 9)  # metres the initial plan drives up to each pose
    assert bool((turned <= RefineConfig().max_curvature * driven + 1e-5).all())  # ... not turned
    assert float(turned.max()) < 0.2
    standing = torch.zeros(8, 3)
    standing[:, 2] = 0.4  # parked at an angle, not moving at all
    kept = refine_trajectories(standing[None], field, RefineConfig(rho=0.0)).trajectories[0]
    moved = torch.linalg.vector_norm(kept[:, :2], dim=-1)
    assert bool(((kept[:, 2] - 0.4).abs()[moved < 1e-3] < 1e-6).all())
