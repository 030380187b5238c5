"""Training configuration: presets, ``extends``, ``--set`` overrides and errors that name the key."""

from pathlib import Path

import pytest
import yaml

from read_vla.training.config import (
    ConfigError,
    TrainingConfig,
    apply_overrides,
    config_from_dict,
    flatten,
    load_config,
    parse_override,
)

PRESETS = Path(__file__).resolve().parents[2] / "recipes" / "configs"


def test_defaults_and_output_dir():
    config = load_config()
    assert isinstance(config, TrainingConfig)
    assert config.resolved_output_dir == Path("outputs") / "custom"
    assert load_config(overrides=["output_dir=/tmp/x"]).resolved_output_dir == Path("/tmp/x")


def test_overrides_parse_types():
    config = load_config(
        overrides=[
            "optim.lr=1e-4",  # YAML 1.1 reads this as a string; float fields accept it
            "train.max_steps=12",
            "train.epochs=null",
            "train.mixed_precision=bf16",
            "optim.betas=[0.9, 0.95]",
            "model.config.beta_field=0",
            "logging.trackers=[]",
        ]
    )
    assert config.optim.lr == pytest.approx(1e-4)
    assert config.train.max_steps == 12 and config.train.epochs is None
    assert config.optim.betas == [0.9, 0.95]
    assert config.model.config == {"beta_field": 0}
    assert config.logging.trackers == []


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.lrr=1", "unknown config key 'optim.lrr' .*did you mean 'optim.lr'"),
        (
            "train.per_device_batch_size=two",
            "config key 'train.per_device_batch_size' expects an integer, got 'two'",
        ),
        ("train.per_device_batch_size=0", "config key 'train.per_device_batch_size' must be >= 1, got 0"),
        ("train.mixed_precision=fp8", "config key 'train.mixed_precision' must be no, fp16, bf16 or null"),
        ("checkpoint.keep_last=1.5", "config key 'checkpoint.keep_last' expects an integer, got 1.5"),
        ("logging.trackers=[mlflow]", "config key 'logging.trackers' unknown tracker 'mlflow'"),
        ("train.max_steps=5", "set exactly one of train.max_steps and train.epochs"),
        ("optim=3", "config section 'optim' must be a mapping"),
        ("optim.lr.base=3", "config key 'optim.lr' expects a number, got {'base': 3}"),
        ("noequals", "must look like key=value"),
        ("schedule.warmup_ratio=1.0", "config key 'schedule.warmup_ratio' must lie in \\[0, 1\\)"),
        ("checkpoint.export_final=yes please", "config key .checkpoint.export_final. expects true or false"),
    ],
)
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(overrides=[override])


def test_extends_merges_sections(tmp_path):
    (tmp_path / "base.yaml").write_text(
        yaml.safe_dump(
            {"preset": "base", "optim": {"lr": 0.5, "lr_heads": 0.1}, "model": {"config": {"a": 1}}}
        )
    )
    (tmp_path / "child.yaml").write_text(
        yaml.safe_dump(
            {"extends": "base.yaml", "preset": "child", "optim": {"lr": 0.2}, "model": {"config": {"b": 2}}}
        )
    )
    config = load_config(tmp_path / "child.yaml")
    assert config.preset == "child"
    assert config.optim.lr == 0.2 and config.optim.lr_heads == 0.1
    assert config.model.config == {"a": 1, "b": 2}


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="config file .*missing.yaml does not exist"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("optim: [unclosed\n")
    with pytest.raises(ConfigError, match="is not valid YAML"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "loop.yaml").write_text("extends: loop.yaml\n")
    with pytest.raises(ConfigError, match="extends itself"):
        load_config(tmp_path / "loop.yaml")
    (tmp_path / "typo.yaml").write_text("trian:\n  max_steps: 3\n")
    with pytest.raises(
        ConfigError, match=r"unknown config key 'trian' \(from .*typo.yaml\); did you mean 'train'"
    ):
        load_config(tmp_path / "typo.yaml")


def test_round_trip_through_yaml():
    config = load_config(overrides=["optim.lr=0.003", "model.config.num_queries=4", "preset=x"])
    again = config_from_dict(yaml.safe_load(config.to_yaml()))
    assert again == config


def test_parse_override_and_flatten():
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    assert parse_override("a=") == (["a"], "")
    assert apply_overrides({"a": {"b": 1}}, ["a.c=2"]) == {"a": {"b": 1, "c": 2}}
    assert flatten({"a": {"b": 1, "c": [1, 2]}, "d": None}) == {"a.b": 1, "a.c": "[1, 2]", "d": "None"}


@pytest.mark.parametrize(
    "name", ["debug", "tiny", "tiny_bev", "paper_head", "qwen3vl_2b_navsim", "qwen3vl_2b_navsim_no_field"]
)
def test_presets_load(name):
    config = load_config(PRESETS / f"{name}.yaml")
    assert config.preset == name
    assert config.resolved_output_dir == Path("outputs") / name


def test_the_demo_reads_its_image_and_tiny_bev_keeps_its_measured_settings():
    tiny = flatten(load_config(PRESETS / "tiny.yaml").to_dict())
    for key in ("decoder_image_view", "decoder_cell_projection", "head_reads_cells"):
        assert tiny[f"model.config.{key}"] is True
    bev = flatten(load_config(PRESETS / "tiny_bev.yaml").to_dict())
    differences = {k: bev.get(k) for k in set(tiny) | set(bev) if tiny.get(k) != bev.get(k)}
    assert differences == {
        "preset": "tiny_bev",
        "data.path": "outputs/data/synthetic_tiny_bev",
        "data.synthetic.image": "bev",
        "model.config.decoder_cell_projection": False,
        "model.config.field_weight_agent": 1.0,
        "train.max_steps": 400,
        "train.field_compile": False,
    }


def test_field_compile_must_be_a_boolean():
    with pytest.raises(ConfigError, match=r"train.field_compile.*true or false"):
        load_config(overrides=["train.field_compile=3"])


def test_no_field_preset_differs_only_in_beta():
    full = load_config(PRESETS / "qwen3vl_2b_navsim.yaml").to_dict()
    control = load_config(PRESETS / "qwen3vl_2b_navsim_no_field.yaml").to_dict()
    differences = {k for k, v in flatten(full).items() if flatten(control).get(k) != v}
    differences |= {k for k in flatten(control) if k not in flatten(full)}
    assert differences == {"preset", "model.config.beta_field"}
    assert control["model"]["config"]["beta_field"] == 0
