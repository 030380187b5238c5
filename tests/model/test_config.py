"""ReadVLAConfig: defaults from the paper, validation that names the field, JSON round trip."""

from __future__ import annotations

import re

import pytest
from transformers import AutoConfig

from read_vla.model import ConfigError, ReadVLAConfig


def test_defaults_follow_the_paper_and_design():
    config = ReadVLAConfig()
    assert config.model_type == "read_vla"
    assert config.base_model_name_or_path == "Qwen/Qwen3-VL-2B-Instruct"
    assert (config.num_risk_tokens, tuple(config.risk_grid), config.num_queries) == (80, (10, 8), 6)
    assert config.grid.shape == (8, 80, 64)
    assert (config.sigma_min, config.sigma_max) == (0.25, 3.0)
    weights = config.field_loss_weights
    assert (weights.ndr, weights.agent, weights.reg, weights.gt, weights.res, weights.r0) == (
        1,
        1,
        0.5,
        1,
        1,
        1,
    )
    assert config.llm_training == "lora" and not config.train_vision
    assert config.head_uses_ego_state and config.predict_residual
    assert config.pose_times == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            {"num_risk_tokens": 81},
            "ReadVLAConfig.num_risk_tokens must equal risk_grid rows * columns = 10 * 8 = 80",
        ),
        ({"llm_training": "qlora"}, "ReadVLAConfig.llm_training must be one of lora, full, frozen"),
        (
            {"decoder_cell_projection": "yes"},
            "ReadVLAConfig.decoder_cell_projection must be true or false, got 'yes'",
        ),
        ({"train_vision": 1}, "ReadVLAConfig.train_vision must be true or false, got 1"),
        ({"sigma_min": 0.0}, "ReadVLAConfig.sigma_min must be > 0.0, got 0.0"),
        ({"sigma_max": 0.1}, "ReadVLAConfig.sigma_max must be >= 0.25, got 0.1"),
        ({"lora_dropout": 1.0}, "ReadVLAConfig.lora_dropout must lie in [0, 1)"),
        ({"field_weight_reg": -0.5}, "ReadVLAConfig.field_weight_reg must be >= 0.0, got -0.5"),
        ({"beta_field": float("nan")}, "ReadVLAConfig.beta_field must be a finite number"),
        ({"decoder_channels": [64, 32]}, "the field grid is 80 x 64; use one entry per doubling"),
        ({"field_grid": {"num_slices": 4}}, "ReadVLAConfig.field_grid must have num_slices == num_poses = 8"),
        ({"field_grid": {"resolution": 0.0}}, "ReadVLAConfig.field_grid is not a valid FieldGrid"),
        (
            {"backbone_dtype": "int8"},
            "ReadVLAConfig.backbone_dtype must be one of float32, bfloat16, float16",
        ),
        ({"lora_target_modules": []}, "ReadVLAConfig.lora_target_modules must be a non-empty list"),
        ({"head_num_layers": 0}, "ReadVLAConfig.head_num_layers must be a positive integer"),
        ({"risk_token_ids": [1, 2]}, "ReadVLAConfig.risk_token_ids must list 80 non-negative token ids"),
    ],
)
def test_bad_values_fail_naming_the_field(overrides, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        ReadVLAConfig(**overrides)


def test_round_trip_through_config_json_and_autoconfig(tmp_path):
    config = ReadVLAConfig(
        risk_grid=[5, 4],
        num_risk_tokens=20,
        field_grid={"x_max": 20.0, "y_min": -8.0, "y_max": 8.0},
        decoder_channels=[16, 8, 8],
        lambda_score=0.3,
        field_weight_agent=0.0,
        llm_training="full",
    )
    config.save_pretrained(tmp_path)
    loaded = AutoConfig.from_pretrained(tmp_path)
    assert isinstance(loaded, ReadVLAConfig)
    assert loaded.to_diff_dict() == config.to_diff_dict()
    assert loaded.grid == config.grid and loaded.field_loss_weights == config.field_loss_weights


@pytest.mark.parametrize(
    "name",
    [
        "lambda_score",
        "beta_field",
        "field_weight_ndr",
        "field_weight_agent",
        "field_weight_reg",
        "field_weight_gt",
        "field_weight_res",
        "field_weight_dense",
        "field_risk_target",
    ],
)
def test_every_loss_weight_is_checked_once_and_named(name):
    with pytest.raises(ConfigError, match=rf"^ReadVLAConfig\.{name} must be >= 0.0, got -1.0$"):
        ReadVLAConfig(**{name: -1.0})
    with pytest.raises(ConfigError, match=rf"^ReadVLAConfig\.{name} must be a finite number, got nan$"):
        ReadVLAConfig(**{name: float("nan")})


def test_one_config_error_for_the_model_and_the_training_configuration():
    from read_vla.errors import ConfigError as shared
    from read_vla.training import ConfigError as training_error

    assert ConfigError is shared is training_error
    with pytest.raises(training_error, match="ReadVLAConfig.lora_dropout must lie in"):
        ReadVLAConfig(lora_dropout=1.5)


def test_pose_times_are_the_field_grids_slice_times():
    fine = ReadVLAConfig(field_grid={"slice_dt": 0.25})
    assert fine.pose_times == [0.25 * (k + 1) for k in range(8)]
    assert ReadVLAConfig(pose_dt=0.5).pose_times == ReadVLAConfig().pose_times  # configs saved with pose_dt
    message = (
        r"^ReadVLAConfig\.pose_dt is no longer a field: pose k is at field_grid's slice_dt \* \(k \+ 1\) = "
        r"0\.5 \* \(k \+ 1\) s; set field_grid=\{'slice_dt': 0\.25\} instead of pose_dt=0\.25$"
    )
    with pytest.raises(ConfigError, match=message):
        ReadVLAConfig(pose_dt=0.25)
