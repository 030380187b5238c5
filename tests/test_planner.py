"""Planner: image + command in, Plan out; batching, refinement, plotting, input errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from read_vla.field import GaussianRiskField
from read_vla.model import ReadVLAForPlanning
from read_vla.planner import Plan, Planner, settle_trajectory
from read_vla.refine import RefineConfig
from read_vla.viz.plan import plot_plan
from tests.model.conftest import random_image, small_config
from tests.pictures import assert_picture


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_base):
    root = tmp_path_factory.mktemp("planner")
    model = ReadVLAForPlanning.from_base(tiny_base, small_config())
    model.save_pretrained(root / "planner")
    return root / "planner"


@pytest.fixture(scope="module")
def planner(checkpoint):
    return Planner.from_pretrained(checkpoint)


def test_plan_returns_the_best_scored_proposal_and_its_risk(planner):
    plan = planner.plan(
        random_image(0), "left", velocity=5.2, acceleration=0.3, instruction="Mind the cyclist."
    )
    M, K = planner.model.config.num_queries, planner.model.config.num_poses
    assert isinstance(plan, Plan) and plan.command == "turn left"
    assert plan.velocity == (5.2, 0.0) and plan.acceleration == (0.3, 0.0)
    assert plan.trajectory.shape == (K, 3) and plan.proposals.shape == (M, K, 3)
    torch.testing.assert_close(plan.scores.sum(), torch.tensor(1.0))
    assert plan.best_index == int(plan.scores.argmax())
    assert torch.equal(plan.trajectory, plan.proposals[plan.best_index])
    assert not plan.refined and torch.equal(plan.trajectory, plan.initial_trajectory)
    expected_risk = plan.field.query_trajectory(plan.trajectory[None])[0]
    torch.testing.assert_close(plan.risk, expected_risk)
    assert plan.times.tolist() == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
    json.dumps(plan.to_dict())  # JSON-ready


def test_plan_batch_is_one_forward_and_matches_single_plans(planner):
    calls = []
    hook = planner.model.register_forward_hook(lambda *args: calls.append(1))
    images = [random_image(1), random_image(2), random_image(3)]
    plans = planner.plan_batch(
        images,
        ["turn right", "go straight", "unknown"],
        [3.0, (8.0, 0.2), 12.0],
        [0.0, -1.0, 0.5],
        [None, "Stop at the light.", None],
    )
    hook.remove()
    assert len(calls) == 1 and len(plans) == 3
    single = planner.plan(images[1], "go straight", (8.0, 0.2), -1.0, instruction="Stop at the light.")
    torch.testing.assert_close(plans[1].proposals, single.proposals, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(plans[1].field.weight, single.field.weight, atol=1e-4, rtol=1e-4)
    assert plans[1].velocity == (8.0, 0.2)


def _blob_field(grid):
    """A decoder stand-in: one risky blob 8-11 m ahead on the ego lane, nothing elsewhere."""

    def decode(states):
        B = states.shape[0]
        weight = torch.zeros(B, *grid.shape)
        weight[:, :, 8:11, 7:9] = 1.0
        sigma = torch.full((B, *grid.shape), 2.0)
        return GaussianRiskField(grid, weight, sigma, sigma.clone(), 0.25, 3.0)

    return decode


def test_refinement_moves_a_risky_plan_off_the_blob(checkpoint, monkeypatch):
    eager = Planner.from_pretrained(checkpoint, refine_config=RefineConfig(rho=0.01))
    monkeypatch.setattr(eager.model.field_decoder, "forward", _blob_field(eager.model.config.grid))
    plan = eager.plan(random_image(4), "go straight", 4.0, refine=True)
    assert plan.refined
    initial_risk = plan.field.query_trajectory(plan.initial_trajectory[None])[0]
    assert plan.mean_risk < float(initial_risk.mean())
    # Without refine=True the same scene keeps the predicted trajectory.
    kept = eager.plan(random_image(4), "go straight", 4.0)
    assert not kept.refined and torch.equal(kept.trajectory, plan.initial_trajectory)
    # A threshold above the plan's risk leaves it as predicted.
    lazy = Planner(eager.model, refine_config=RefineConfig(rho=1.0))
    untouched = lazy.plan(random_image(4), "go straight", 4.0, refine=True)
    assert not untouched.refined and torch.equal(untouched.trajectory, untouched.initial_trajectory)


CENTRE, SIGMA = (6.5, 0.5), (3.0, 2.0)  # one Gaussian on cell (6, 8) of the 1 m small grid


def _one_gaussian(grid):
    """A decoder stand-in: weight 1 on one cell in every slice, so R has a closed form."""

    def decode(states):
        B = states.shape[0]
        weight = torch.zeros(B, *grid.shape)
        weight[:, :, 6, 8] = 1.0
        sigma_x = torch.full((B, *grid.shape), SIGMA[0])
        return GaussianRiskField(grid, weight, sigma_x, torch.full_like(sigma_x, SIGMA[1]), 0.25, 3.0)

    return decode


def _closed_form_risk(points):
    dx, dy = points[..., 0] - CENTRE[0], points[..., 1] - CENTRE[1]
    peak = 1.0 / (2 * np.pi * SIGMA[0] * SIGMA[1])
    return peak * torch.exp(-(dx**2) / (2 * SIGMA[0] ** 2) - dy**2 / (2 * SIGMA[1] ** 2))


@pytest.fixture
def spread_planner(checkpoint, monkeypatch):
    """A planner whose proposals and scores differ (a new head scores every proposal alike)."""
    spread = Planner.from_pretrained(checkpoint)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in spread.model.trajectory_head.parameters():
            parameter.add_(0.2 * torch.randn(parameter.shape, generator=generator))
    monkeypatch.setattr(spread.model.field_decoder, "forward", _one_gaussian(spread.model.config.grid))
    return spread


def others(plan):
    return [p for m, p in enumerate(plan.proposals) if m != plan.best_index]


def test_the_plan_is_the_top_scored_proposal_not_the_bottom(spread_planner):
    for seed, command in ((0, "turn left"), (1, "go straight")):
        plan = spread_planner.plan(random_image(seed), command, 4.0)
        assert int(plan.scores.argmax()) != int(plan.scores.argmin())  # best and worst differ
        assert plan.best_index == int(plan.scores.argmax())
        # The plan starts from that proposal (settled: never backwards), not from another one.
        best = plan.proposals[plan.best_index]
        assert torch.equal(plan.initial_trajectory, settle_trajectory(best[None])[0])
        assert not any(
            torch.equal(plan.initial_trajectory, settle_trajectory(p[None])[0]) for p in others(plan)
        )


def test_plan_risk_and_its_gradient_match_the_closed_form_field(spread_planner):
    plan = spread_planner.plan(random_image(5), "turn left", 4.0)
    points = plan.trajectory[None, :, :2].clone().requires_grad_(True)
    expected = _closed_form_risk(points.detach())[0]
    assert expected.max() > 1e-3  # the poses pass near enough to the Gaussian to test it
    torch.testing.assert_close(plan.risk, expected, atol=1e-5, rtol=1e-4)
    risk = plan.field.query(points, torch.arange(8)[None])
    risk.sum().backward()
    # dR/dx = -R (x - cx) / sigma_x^2, dR/dy = -R (y - cy) / sigma_y^2
    offset = points.detach()[0] - torch.tensor(CENTRE)
    gradient = -expected[:, None] * offset / torch.tensor(SIGMA) ** 2
    torch.testing.assert_close(points.grad[0], gradient, atol=1e-5, rtol=1e-3)


def test_bad_inputs_name_the_scene_and_the_problem(planner, tmp_path):
    # The collator checks the rows the planner hands it (one check for training and planning).
    with pytest.raises(ValueError, match="^row 0: unknown command 'sideways'; use one of"):
        planner.plan(random_image(0), "sideways", 3.0)
    message = (
        r"^row 1: 'ego_velocity' must be a finite number \(the forward component\) or two finite numbers "
        r"\(x, y\), got nan$"
    )
    with pytest.raises(ValueError, match=message):
        planner.plan_batch([random_image(0), random_image(1)], ["left", "left"], [3.0, float("nan")])
    with pytest.raises(ValueError, match="does not exist"):
        planner.plan(tmp_path / "missing.png", "left", 3.0)
    with pytest.raises(ValueError, match="commands has 1 entries for 2 images"):
        planner.plan_batch([random_image(0), random_image(1)], ["left"], [1.0, 2.0])


def test_the_api_refuses_what_the_command_line_refuses(planner):
    with pytest.raises(ValueError, match=r"^the scene: speed 1e\+06 m/s exceeds 70 m/s \(252 km/h\)"):
        planner.plan(random_image(0), "left", velocity=(1e6, 0.0))
    with pytest.raises(
        ValueError, match=r"^the scene: forward speed -30 m/s is below -0.5 m/s; the planner plans forward"
    ):
        planner.plan(random_image(0), "left", velocity=(-30.0, 0.0))
    with pytest.raises(ValueError, match=r"^scene 1: acceleration 25 m/s\^2 exceeds 20 m/s\^2"):
        planner.plan_batch([random_image(0)] * 2, ["left"] * 2, [3.0, 3.0], [0.0, (0.0, 25.0)])
    planner.plan(random_image(0), "left", velocity=(-0.2, 0.0))  # a standstill's sensor noise is fine
    nan = np.full((96, 128, 3), np.nan, dtype=np.float32)
    with pytest.raises(
        ValueError, match=r"^row 0: an image array must be uint8 \(0-255\), got float32 \(for values"
    ):
        planner.plan(nan, "left", 3.0)
    for width, height in ((1, 1), (0, 0), (256, 8)):
        image = Image.new("RGB", (width, height)) if width else np.zeros((0, 0, 3), dtype=np.uint8)
        with pytest.raises(
            ValueError, match=rf"^row 0: the image is {width} x {height} px; the planner needs at least 32"
        ):
            planner.plan(image, "left", 3.0)


def test_plot_plan_draws_the_field_slices_with_every_trajectory(planner, tmp_path):
    plan = planner.plan(random_image(6), "turn right", 7.0)
    fig = plot_plan(plan)
    panels = [ax for ax in fig.axes if ax.get_title().startswith("t = ")]
    assert [ax.get_title() for ax in panels] == [
        f"t = {t:.1f} s (slice {k})" for k, t in ((1, 1), (3, 2), (5, 3), (7, 4))
    ]
    main = next(ax for ax in fig.axes if ax.get_title() == "time-averaged field")
    # The large panel: M proposals, the chosen path and the ego; each slice: the path, its star, the ego.
    assert len(main.lines) >= plan.proposals.shape[0] + 2
    assert all(len(ax.lines) >= 3 for ax in panels)
    x_left, x_right = panels[0].get_xlim()
    assert x_left > x_right  # +y (left) is drawn on the left of the page
    # Every pose in view, even beyond this small test grid.
    low, high = sorted(main.get_ylim())
    assert low <= float(plan.proposals[..., 0].min()) and float(plan.proposals[..., 0].max()) <= high
    whole = plot_plan(plan, view="grid")
    assert sorted(whole.axes[0].get_ylim()) == [plan.field.grid.x_min, plan.field.grid.x_max]
    out = plot_plan(plan, tmp_path / "plan.png")
    assert_picture(out)
    with pytest.raises(FileExistsError, match="pass overwrite=True"):
        plot_plan(plan, tmp_path / "plan.png")
    # Every slice panel says what its axes are: x along the bottom row, y down the first column.
    assert panels[-1].get_xlabel() == "y left (m)" and panels[0].get_ylabel() == "x forward (m)"


def test_several_commands_stay_apart_in_one_picture(planner):
    plans = planner.plan_batch([random_image(6)] * 3, ["left", "straight", "right"], [7.0] * 3)
    main = next(ax for ax in plot_plan(plans).axes if ax.get_title() == "time-averaged field")
    chosen = [line for line in main.lines if (line.get_label() or "").endswith("(chosen)")]
    assert [line.get_label() for line in chosen] == [f"{p.command} (chosen)" for p in plans]
    assert len({repr(line._dash_pattern) for line in chosen}) == 3  # three dash patterns
    labels = [text.get_text() for text in main.texts if text.get_text() in {p.command for p in plans}]
    assert labels == [p.command for p in plans]  # each plan's command at its end point


def _plan_on(field, command="go straight"):
    times = field.grid.slice_times()
    trajectory = torch.stack([8.0 * times, torch.zeros_like(times), torch.zeros_like(times)], dim=-1)
    return Plan(
        trajectory=trajectory,
        proposals=trajectory[None],
        scores=torch.ones(1),
        best_index=0,
        field=field,
        risk=field.query_trajectory(trajectory[None])[0],
        refined=False,
        initial_trajectory=trajectory,
        times=times,
        command=command,
        velocity=(8.0, 0.0),
        acceleration=(0.0, 0.0),
    )


def test_plot_plan_shows_what_a_field_marks_and_a_flat_one_looks_flat():
    from read_vla.field.rule_based import rule_based_field
    from read_vla.viz.field import demo_scene

    scene = demo_scene()
    grid = scene["grid"]
    real = rule_based_field(grid, scene["boxes"], scene["valid"], scene["velocities"], scene["non_drivable"])
    shape = (1, grid.num_slices, grid.height, grid.width)
    generator = torch.Generator().manual_seed(0)
    flat = GaussianRiskField(
        grid, 0.02 + 0.01 * torch.rand(shape, generator=generator), torch.ones(shape), torch.full(shape, 1.5)
    )
    pictures = {}
    for name, field in (("real", real), ("flat", flat)):
        fig = plot_plan(_plan_on(field))
        main = next(ax for ax in fig.axes if ax.get_title() == "time-averaged field")
        image = main.images[0]
        assert image.get_clim() == pytest.approx((0.0, 1.0), abs=1e-5)  # the target, never the max
        pictures[name] = (np.asarray(image.get_array()), len(main.collections))
        low, high = sorted(main.get_ylim())  # framed on the 28 m plan, not the 80 m grid
        assert low < 0.0 and 32.0 <= high <= 45.0
    (real_values, real_contours), (flat_values, flat_contours) = pictures["real"], pictures["flat"]
    assert real_contours > 0 and flat_contours == 0  # contours only where the field marks something
    assert real_values.max() > 0.9 and flat_values.max() < 0.1
    # Several plans (one per command) over one picture.
    fig = plot_plan([_plan_on(real), _plan_on(real, "turn left")])
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert labels == ["go straight (chosen)", "turn left (chosen)"]
