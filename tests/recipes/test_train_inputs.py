"""The recipe's checks and builders (recipes/train_inputs.py): presets opt in to building inputs,
a missing input with its builder off stops with the key to set, and the library stays out of it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from read_vla.training.config import ConfigError, load_config

REPO = Path(__file__).resolve().parents[2]
PRESETS = REPO / "recipes" / "configs"


@pytest.fixture(scope="module")
def train_inputs():
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import train_inputs

        yield train_inputs
    finally:
        sys.path.remove(str(REPO / "recipes"))


def test_only_the_debug_and_tiny_presets_build_their_inputs():
    defaults = load_config()
    assert not defaults.data.build_synthetic and not defaults.model.build_tiny_base
    for name in ("debug", "tiny"):
        config = load_config(PRESETS / f"{name}.yaml")
        assert config.data.build_synthetic and config.model.build_tiny_base, name
    for name in ("qwen3vl_2b_navsim", "qwen3vl_2b_navsim_no_field"):
        config = load_config(PRESETS / f"{name}.yaml")
        assert not config.data.build_synthetic and not config.model.build_tiny_base, name


def test_a_missing_dataset_with_the_builder_off_names_the_key_and_the_fix(train_inputs, tmp_path):
    missing = tmp_path / "nowhere"
    config = load_config(
        PRESETS / "debug.yaml",
        [f"data.path={missing}", "data.build_synthetic=false", f"model.base={tmp_path}"],
    )
    with pytest.raises(ConfigError) as info:
        train_inputs.preflight(config)
    assert str(info.value) == (
        f"config key 'data.path': dataset {missing} does not exist; build it with data_prep/ "
        f"(e.g. python data_prep/build_synthetic.py --out {missing}) or set data.build_synthetic=true "
        "in the preset (or --set data.build_synthetic=true) to build a synthetic one there, as the "
        "debug and tiny presets do"
    )
    # The same missing folder is fine when the preset builds it.
    train_inputs.preflight(
        load_config(PRESETS / "debug.yaml", [f"data.path={missing}", f"model.base={tmp_path}"])
    )


def test_a_missing_local_backbone_with_the_builder_off_names_the_key_and_the_fix(train_inputs, tmp_path):
    base = tmp_path / "no_base"
    overrides = [f"data.path={tmp_path / 'data'}", f"model.base={base}", "model.build_tiny_base=false"]
    with pytest.raises(ConfigError) as info:
        train_inputs.preflight(load_config(PRESETS / "debug.yaml", overrides))
    assert str(info.value) == (
        f"config key 'model.base': {base} does not exist; give a local Qwen3-VL folder or a hub id "
        "such as Qwen/Qwen3-VL-2B-Instruct, or set model.build_tiny_base=true in the preset (or --set "
        "model.build_tiny_base=true) to write a tiny random backbone there, as the debug and tiny "
        "presets do"
    )


def test_unknown_baselines_are_the_recipes_check_not_the_configs(train_inputs, tmp_path):
    config = load_config(PRESETS / "debug.yaml", ["eval.baselines=[oracle]", f"data.path={tmp_path}"])
    with pytest.raises(
        ConfigError, match="config key 'eval.baselines' unknown baseline 'oracle'; available: "
    ):
        train_inputs.preflight(config)


def test_the_training_library_imports_no_model_data_builder_or_evaluation():
    code = (
        "import sys, read_vla.training as t\n"
        "from read_vla.training import checkpoint, config, optim, runtime, sampling, serialization, signals\n"
        "config.load_config(sys.argv[1])\n"
        "print(sorted(m for m in sys.modules if m.startswith(('read_vla.model', 'read_vla.data', "
        "'read_vla.eval', 'read_vla.testing', 'transformers'))))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, str(PRESETS / "tiny.yaml")], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "[]"
