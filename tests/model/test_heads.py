"""The field decoder and the action head on their own: shapes, ranges, layout, closed-form losses."""

from __future__ import annotations

import math

import pytest
import torch

from read_vla.field import FieldGrid
from read_vla.model import RiskFieldDecoder, TrajectoryHead, match_proposals, planning_losses, wrap_angle
from read_vla.model.standardizer import TokenStandardizer
from read_vla.statistics import check_statistics, default_statistics

GRID = FieldGrid(x_max=20.0, y_min=-8.0, y_max=8.0)  # 20 x 16 cells, 8 slices
TIMES = [0.5 * (k + 1) for k in range(8)]


def _decoder(**kwargs):
    torch.manual_seed(0)
    settings = dict(input_dim=12, grid=GRID, channels=[8, 8, 8], token_grid=(5, 4))
    settings.update(kwargs)
    return RiskFieldDecoder(**settings)


def test_decoder_maps_risk_states_to_a_field_within_the_configured_ranges():
    decoder = _decoder(sigma_min=0.5, sigma_max=2.0)
    field = decoder(10.0 * torch.randn(3, 20, 12))
    for tensor in field.parameters():
        assert tensor.shape == (3, 8, 20, 16) and tensor.dtype == torch.float32
    assert (field.weight > 0).all() and (field.weight < 1).all()
    assert (field.sigma_x >= 0.5).all() and (field.sigma_x <= 2.0).all()
    assert (field.sigma_y >= 0.5).all() and (field.sigma_y <= 2.0).all()
    assert field.sample_grid().shape == (3, 8, 20, 16)


def test_a_new_decoder_starts_near_the_initial_weight_everywhere():
    with torch.no_grad():
        field = _decoder(initial_weight=0.02)(torch.randn(2, 20, 12))
    assert abs(float(field.weight.mean()) - 0.02) < 0.005


def test_risk_token_n_sits_at_coarse_row_n_div_w_and_column_n_mod_w():
    decoder = _decoder()
    states = torch.randn(1, 20, 12)
    base = decoder._coarse_map(states)
    bumped = states.clone()
    bumped[0, 13] += 5.0  # token 13 of a 5 x 4 grid: row 3, column 1
    changed = (decoder._coarse_map(bumped) - base).abs().sum(dim=1)[0]  # (5, 4)
    assert changed[3, 1] > 0 and changed.flatten().count_nonzero() == 1


def test_decoder_accepts_a_bev_map_with_the_same_projection():
    decoder = _decoder()
    states = torch.randn(2, 20, 12)
    as_map = states.transpose(1, 2).reshape(2, 12, 5, 4)  # the same cells laid out as (B, C, h, w)
    torch.testing.assert_close(decoder(as_map).weight, decoder(states).weight)
    # Any BEV size works: the upsampled map is resized onto the field grid.
    assert decoder(torch.randn(1, 12, 7, 9)).weight.shape == (1, 8, 20, 16)
    with pytest.raises(ValueError, match=r"must have 12 channels \(B, C, h, w\), got \(1, 5, 5, 4\)"):
        decoder(torch.randn(1, 5, 5, 4))
    with pytest.raises(ValueError, match=r"risk states must have shape \(B, 20, 12\) for a 5 x 4 token grid"):
        decoder(torch.randn(1, 19, 12))


def test_decoder_runs_in_float32_under_bfloat16_autocast():
    decoder = _decoder()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        field = decoder(torch.randn(1, 20, 12, dtype=torch.bfloat16))
    assert field.weight.dtype == torch.float32 and field.sigma_x.dtype == torch.float32


def test_wrap_angle_maps_into_minus_pi_exclusive_pi_inclusive():
    angles = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi, 1.5 * math.pi, -1.5 * math.pi, 7.0])
    expected = torch.tensor(
        [0.0, math.pi, math.pi, math.pi, -0.5 * math.pi, 0.5 * math.pi, 7.0 - 2 * math.pi]
    )
    torch.testing.assert_close(wrap_angle(angles), expected)


def _head(**kwargs):
    torch.manual_seed(0)
    settings = dict(input_dim=16, num_poses=8, pose_times=TIMES, hidden_size=32, num_layers=2)
    settings.update(kwargs)
    return TrajectoryHead(**settings)


def test_a_new_residual_head_starts_near_the_constant_velocity_rollout():
    head = _head()
    velocity = torch.tensor([[6.0, 0.5], [0.0, 0.0]])
    proposals, scores = head(torch.randn(2, 6, 16), velocity, torch.zeros(2, 2), torch.tensor([0, 3]))
    assert proposals.shape == (2, 6, 8, 3) and scores.shape == (2, 6)
    rollout = velocity[:, None, :] * torch.tensor(TIMES)[None, :, None]  # (B, K, 2)
    assert (proposals[..., :2] - rollout[:, None]).abs().max() < 0.5
    torch.testing.assert_close(scores, torch.zeros(2, 6))  # uniform scores to start
    assert not torch.equal(proposals[:, 0], proposals[:, 1])  # distinct candidates


def test_statistics_denormalise_the_head_output():
    head = _head(predict_residual=True, uses_ego_state=False)
    stats = default_statistics(8)
    stats["residual_mean"] = torch.full((8, 2), 0.25)
    stats["residual_std"] = torch.full((8, 2), 2.0)
    stats["trajectory_mean"][:, 2] = 0.1
    stats["trajectory_std"][:, 2] = 0.5
    head.set_statistics(stats)
    with torch.no_grad():
        head.pose_out.weight.zero_()
        head.pose_out.bias.copy_(torch.tensor([1.0, -1.0, 2.0] * 8))
    velocity = torch.tensor([[4.0, 0.0]])
    proposals, _ = head(torch.randn(1, 2, 16), velocity)
    t = torch.tensor(TIMES)
    torch.testing.assert_close(proposals[0, 0, :, 0], 4.0 * t + 0.25 + 2.0)
    torch.testing.assert_close(proposals[0, 0, :, 1], torch.full((8,), 0.25 - 2.0))
    torch.testing.assert_close(proposals[0, 0, :, 2], torch.full((8,), 0.1 + 0.5 * 2.0))
    torch.testing.assert_close(head.error_scale(), torch.tensor([[2.0, 2.0, 0.5]] * 8))


def test_head_without_ego_state_or_residual_needs_only_the_query_states():
    head = _head(predict_residual=False, uses_ego_state=False)
    proposals, _ = head(torch.randn(1, 3, 16))
    assert proposals.shape == (1, 3, 8, 3)
    with pytest.raises(ValueError, match="pass velocity, acceleration and command_index"):
        _head()(torch.randn(1, 3, 16), torch.zeros(1, 2))
    with pytest.raises(ValueError, match=r"command_index must hold integers in \[0, 4\)"):
        _head()(torch.randn(1, 3, 16), torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([4]))


def test_winner_takes_all_picks_the_closest_proposal_and_scores_it():
    expert = torch.zeros(1, 8, 3)
    expert[..., 0] = torch.arange(1.0, 9.0)
    far = expert.clone()
    far[..., 1] += 3.0
    near = expert.clone()
    near[..., 1] += 1.0
    near[..., 2] = 2 * math.pi - 0.1  # wraps to -0.1: a heading error of 0.1 rad, not 6.18
    proposals = torch.stack([far, near], dim=1)  # (1, 2, 8, 3)
    scores = torch.tensor([[0.0, 0.0]])
    assert match_proposals(proposals, expert).tolist() == [1]
    trajectory_loss, score_loss, winner = planning_losses(proposals, scores, expert, torch.ones(8, 3))
    assert winner.tolist() == [1]
    torch.testing.assert_close(trajectory_loss, torch.tensor((0.0 + 1.0 + 0.1) / 3))
    torch.testing.assert_close(score_loss, torch.tensor(math.log(2.0)))
    scaled, _, _ = planning_losses(proposals, scores, expert, torch.tensor([[1.0, 2.0, 0.5]] * 8))
    torch.testing.assert_close(scaled, torch.tensor((0.0 + 0.5 + 0.2) / 3))


def test_bad_statistics_name_the_key_and_the_fix():
    stats = default_statistics(8)
    with pytest.raises(ValueError, match=r"data.json: missing key 'residual_scale'"):
        check_statistics({k: v for k, v in stats.items() if k != "residual_scale"}, 8, "data.json")
    with pytest.raises(ValueError, match=r"'trajectory_std' must have shape \[8, 3\], got \[7, 3\]"):
        check_statistics({**stats, "trajectory_std": torch.ones(7, 3)}, 8)
    with pytest.raises(ValueError, match="'residual_scale' must be positive everywhere"):
        check_statistics({**stats, "residual_scale": torch.zeros(8)}, 8)
    with pytest.raises(ValueError, match="'velocity_mean' contains NaN or Inf"):
        check_statistics({**stats, "velocity_mean": [float("nan"), 0.0]}, 8)


def test_score_loss_is_cross_entropy_toward_the_closest_proposal_not_the_top_scored():
    # The model prefers proposal 0 (logit 2), but proposal 1 is the expert's: the loss must pull
    # the scores toward 1. With uniform scores every target gives log M, so the logits differ here.
    expert = torch.zeros(1, 8, 3)
    expert[..., 0] = torch.arange(1.0, 9.0)
    far = expert.clone()
    far[..., 1] += 3.0
    proposals = torch.stack([far, expert.clone()], dim=1)  # (1, 2, 8, 3): proposal 1 is exact
    scores = torch.tensor([[2.0, 0.0]], requires_grad=True)
    _, score_loss, winner = planning_losses(proposals, scores, expert, torch.ones(8, 3))
    assert winner.tolist() == [1]
    torch.testing.assert_close(score_loss, torch.tensor(math.log1p(math.exp(2.0))))  # -log softmax[1]
    (grad,) = torch.autograd.grad(score_loss, scores)
    p0 = 1.0 / (1.0 + math.exp(-2.0))  # softmax - one_hot(winner)
    torch.testing.assert_close(grad, torch.tensor([[p0, -p0]]))


def test_decoder_output_channels_are_weight_then_sigma_x_then_sigma_y_per_slice():
    # With the output layer's weights at zero the field is its bias through the documented maps:
    # weight = sigmoid(b[t]), sigma_x = lo + span sigmoid(b[T + t]), sigma_y = lo + span sigmoid(b[2T + t]).
    decoder = _decoder(sigma_min=0.5, sigma_max=2.5)
    T = GRID.num_slices
    bias = torch.cat(
        [torch.linspace(-2.0, 1.0, T), torch.linspace(-1.0, 2.0, T), torch.linspace(1.5, -1.5, T)]
    )
    with torch.no_grad():
        decoder.output.weight.zero_()
        decoder.output.bias.copy_(bias)
        field = decoder(torch.randn(2, 20, 12))
    expected = torch.sigmoid(bias).view(3, T)
    spread = 0.5 + 2.0 * expected
    for t in range(T):
        torch.testing.assert_close(field.weight[:, t], torch.full((2, 20, 16), float(expected[0, t])))
        torch.testing.assert_close(field.sigma_x[:, t], torch.full((2, 20, 16), float(spread[1, t])))
        torch.testing.assert_close(field.sigma_y[:, t], torch.full((2, 20, 16), float(spread[2, t])))


def test_token_standardizer_is_the_identity_until_it_has_seen_a_training_batch():
    standardizer = TokenStandardizer(3, 2)
    x = torch.randn(4, 3, 2)
    torch.testing.assert_close(standardizer.eval()(x), x)


def test_token_standardizer_gives_each_token_and_feature_mean_0_and_variance_1_on_what_it_saw():
    standardizer = TokenStandardizer(3, 2, momentum=0.1)
    batches = [5.0 + 3.0 * torch.randn(8, 3, 2) for _ in range(4)]  # 4 calls: a cumulative average
    standardizer.train()
    for batch in batches:
        standardizer(batch)
    seen = torch.cat(batches)
    torch.testing.assert_close(standardizer.running_mean, seen.mean(0))
    torch.testing.assert_close(standardizer.running_var, seen.var(0, unbiased=False))
    out = standardizer.eval()(seen)
    torch.testing.assert_close(out.mean(0), torch.zeros(3, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.var(0, unbiased=False), torch.ones(3, 2), atol=1e-4, rtol=0)


def test_token_standardizer_follows_an_exponential_average_after_1_over_momentum_calls():
    standardizer = TokenStandardizer(1, 1, momentum=0.5).train()
    for value in (1.0, 3.0, 7.0):  # rates 1, 1/2, then the momentum 1/2
        standardizer(torch.full((2, 1, 1), value))
    assert float(standardizer.running_mean) == pytest.approx(0.5 * (0.5 * (1.0 + 3.0)) + 0.5 * 7.0)


def test_token_standardizer_passes_gradients_as_a_fixed_affine_map():
    standardizer = TokenStandardizer(2, 3)
    standardizer.train()(4.0 * torch.randn(16, 2, 3))
    x = torch.randn(5, 2, 3, requires_grad=True)
    standardizer.eval()(x).sum().backward()
    expected = torch.rsqrt(standardizer.running_var + standardizer.eps).expand(5, 2, 3)
    torch.testing.assert_close(x.grad, expected)


def test_the_cell_projection_starts_as_the_identity_and_then_gives_each_cell_its_own_map():
    states = torch.randn(2, 20, 12)
    plain, celled = _decoder(), _decoder(cell_projection=True)
    torch.testing.assert_close(celled(states).weight, plain(states).weight)
    with torch.no_grad():
        celled.cell_weight[13].mul_(-1.0)  # token 13 of a 5 x 4 grid: row 3, column 1
    changed = (celled._coarse_map(states) - plain._coarse_map(states)).abs().sum(dim=1)  # (2, 5, 4)
    assert (changed[:, 3, 1] > 0).all() and changed.flatten(1).count_nonzero(dim=1).tolist() == [1, 1]


def test_a_decoder_with_standardised_tokens_reads_states_that_differ_by_little_at_full_scale():
    # Two scenes whose states differ by 1% of their norm reach the decoder 2 standard deviations apart.
    decoder = _decoder(standardize_tokens=True)
    common = 10.0 * torch.randn(1, 20, 12)
    scenes = common + 0.1 * torch.tensor([-1.0, 1.0]).view(2, 1, 1) * torch.ones(1, 20, 12)
    decoder.train()(scenes)
    standardized = decoder.standardizer.eval()(scenes)
    torch.testing.assert_close(
        standardized[1] - standardized[0], torch.full((20, 12), 2.0), atol=1e-3, rtol=0
    )


def test_a_new_image_view_gives_every_cell_the_mean_of_the_normalised_image_states():
    from read_vla.model.image_view import ImageView

    torch.manual_seed(0)
    view = ImageView(input_dim=6, num_cells=20, out_dim=5, view_grid=(4, 4))
    image = torch.randn(6, 4, 4)  # already on the view grid: resizing is the identity
    normalised = torch.nn.functional.layer_norm(image.flatten(1).T, (6,))  # (16, 6)
    expected = view.proj(normalised.mean(0)).expand(20, 5)
    torch.testing.assert_close(view([image])[0], expected)
    assert torch.allclose(view.weights().sum(dim=(1, 2)), torch.ones(20))


def test_each_cell_of_the_image_view_reads_the_image_where_its_weights_are():
    from read_vla.model.image_view import ImageView

    torch.manual_seed(0)
    view = ImageView(input_dim=6, num_cells=20, out_dim=5, view_grid=(4, 4), gain=1.0)
    with torch.no_grad():
        view.logits[7, 9] = 60.0  # cell 7 reads view position (2, 1) alone
    image = torch.randn(6, 4, 4)
    bumped = image.clone()
    bumped[:, 2, 1] = torch.randn(6)
    normalised = torch.nn.functional.layer_norm(bumped[:, 2, 1], (6,))
    torch.testing.assert_close(view([bumped])[0, 7], view.proj(normalised))
    elsewhere = image.clone()
    elsewhere[:, 0, 3] = torch.randn(6)
    torch.testing.assert_close(view([elsewhere])[0, 7], view([image])[0, 7], atol=1e-5, rtol=0)


def test_the_image_view_does_not_depend_on_the_images_token_grid():
    from read_vla.model.image_view import ImageView

    torch.manual_seed(0)
    view = ImageView(input_dim=6, num_cells=20, out_dim=5)
    with torch.no_grad():
        view.logits.normal_()
    features = torch.randn(6)
    small, large = features.view(6, 1, 1).expand(6, 3, 5), features.view(6, 1, 1).expand(6, 13, 7)
    out = view([small, large])  # one batch may hold images of different sizes
    torch.testing.assert_close(out[0], out[1])
    logits = view.logits
    view(torch.randn(2, 6, 3, 5)).square().sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_a_decoder_that_reads_the_image_needs_the_image_maps():
    decoder = _decoder(image_view=True, image_dim=7)
    states = torch.randn(2, 20, 12)
    with pytest.raises(ValueError, match=r"reads the image \(image_view\): pass image_maps, one \(d, h, w\)"):
        decoder(states)
    image = torch.randn(2, 7, 3, 4)
    other = image.clone()
    other[1] += 1.0 + torch.randn(7, 3, 4)
    a, b = decoder(states, image).weight, decoder(states, other).weight
    torch.testing.assert_close(a[0], b[0])
    assert not torch.allclose(a[1], b[1])
    torch.testing.assert_close(decoder.decode(decoder.coarse_map(states, image)).weight, a)
    with pytest.raises(
        ValueError, match=r"a BEV map has its own cells: build the decoder with image_view=False"
    ):
        decoder(torch.randn(2, 12, 5, 4), image)


def test_a_head_that_reads_the_cells_needs_the_map_and_moves_its_plans_with_it():
    torch.manual_seed(0)
    head = TrajectoryHead(12, 8, TIMES, hidden_size=16, num_queries=2, cell_features=(8, 20))
    states, v = torch.randn(3, 2, 12), torch.full((3, 2), 5.0)
    a, command = torch.zeros(3, 2), torch.tensor([0, 1, 2])
    with pytest.raises(ValueError, match=r"reads the field decoder's cells: pass cell_map \(B, C, h, w\)"):
        head(states, v, a, command)
    cells = torch.randn(3, 8, 5, 4)
    moved = cells.clone()
    moved[2, :, 3, 1] = torch.randn(8)  # a new cell, not only a shift (LayerNorm removes shifts)
    before, _ = head(states, v, a, command, cells)
    after, _ = head(states, v, a, command, moved)
    torch.testing.assert_close(before[:2], after[:2])
    assert not torch.allclose(before[2], after[2])


def test_the_decoder_hands_out_its_coarse_map_through_its_own_call():
    decoder = _decoder()
    states = torch.randn(2, 20, 12)
    field, coarse = decoder(states, parts="both")
    torch.testing.assert_close(coarse, decoder(states, parts="coarse_map"))
    torch.testing.assert_close(field.weight, decoder(states).weight)
    assert coarse.shape == (2, 8, 5, 4)
    with pytest.raises(ValueError, match=r"parts must be 'field', 'coarse_map' or 'both', got 'map'"):
        decoder(states, parts="map")
