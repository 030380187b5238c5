"""What ``train_vla.py`` checks before it loads anything heavy, and the inputs it builds if asked.

The recipe, not the library, joins the configuration to the model, the data builders, the
evaluation and ``read_vla.testing``: this module is the recipe's, beside it.

``preflight(config)`` turns every configuration problem that can be found without a model
into a ``ConfigError`` naming the key or path: unknown ``model.config`` fields, an unknown
baseline, an uninstalled tracker, a dataset folder or a local backbone that is missing (and
not to be built) or a dataset that lacks its ``statistics.json`` or a split.
``ensure_inputs`` then writes the tiny backbone and the synthetic dataset when the preset
opts in (``model.build_tiny_base``, ``data.build_synthetic``: only ``debug`` and ``tiny`` do)
and they are not there yet.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from read_vla.statistics import STATISTICS_FILE
from read_vla.training.config import ConfigError, TrainingConfig


def read_vla_config(config: TrainingConfig):
    """The ``ReadVLAConfig`` of ``model.config`` (validated), with the backbone path filled in.

    Raises:
        ConfigError: for a key ``ReadVLAConfig`` does not have, or a value it rejects.
    """
    from read_vla.model import ReadVLAConfig

    known = set(ReadVLAConfig().to_dict())
    # Filled by from_base from the backbone; a user value would be silently replaced.
    derived = {"risk_token_ids", "traj_token_ids", "backbone_hidden_size", "backbone_vocab_size"}
    for key in config.model.config:
        if key not in known or key in derived or key == "base_model_name_or_path":
            import difflib

            close = difflib.get_close_matches(key, sorted(known - derived), n=1)
            hint = f"; did you mean 'model.config.{close[0]}'?" if close else ""
            why = (
                "is set from the backbone, not by hand"
                if key in derived
                else "is set by model.base"
                if key == "base_model_name_or_path"
                else "is not a ReadVLAConfig field"
            )
            raise ConfigError(f"config key 'model.config.{key}' {why}{hint}")
    try:
        return ReadVLAConfig(base_model_name_or_path=resolve_base(config), **config.model.config)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"config section 'model.config' is invalid: {error}") from None


def resolve_base(config: TrainingConfig) -> str:
    """``model.base`` as an absolute path when it is (or will be) a local folder, else the hub id."""
    base = Path(config.model.base).expanduser()
    if base.exists() or config.model.build_tiny_base:
        return str(base.resolve())
    return config.model.base


def _looks_like_path(text: str) -> bool:
    # Hub ids are "organisation/name"; anything else that is not on disk is a mistyped path.
    return Path(text).expanduser().is_absolute() or text.startswith((".", "~")) or text.count("/") != 1


def _check_dataset(path: Path, splits: list[str]) -> None:
    if not path.is_dir():
        raise ConfigError(f"config key 'data.path': {path} is not a folder")
    if not (path / STATISTICS_FILE).is_file():
        raise ConfigError(
            f"config key 'data.path': {path} has no {STATISTICS_FILE} beside the data; the data_prep builders "
            "write it, and for data built another way create it with "
            f"python -c \"from read_vla.data.io import write_dataset_statistics; write_dataset_statistics('{path}')\""
        )
    if (path / "dataset_dict.json").is_file():
        import json

        present = json.loads((path / "dataset_dict.json").read_text()).get("splits", [])
        missing = [s for s in splits if s not in present]
        if missing:
            raise ConfigError(
                f"config key 'data.{_split_key(missing[0])}': {path} has no split {missing[0]!r} "
                f"(it has {', '.join(present)})"
            )


def _split_key(split_name: str) -> str:
    return {"train": "train_split", "validation": "eval_split", "test": "test_split"}.get(
        split_name, "train_split"
    )


def required_splits(config: TrainingConfig) -> list[str]:
    """The splits this run reads: train, plus validation/test when it evaluates on them."""
    splits = [config.data.train_split]
    if config.eval.every_steps > 0:
        splits.append(config.data.eval_split)
    if config.eval.final:
        splits.append(config.data.test_split)
    return list(dict.fromkeys(splits))


def check_baselines(config: TrainingConfig) -> None:
    """``eval.baselines`` names planners of ``read_vla.eval.baselines.BASELINES``."""
    from read_vla.eval.baselines import BASELINES

    for name in config.eval.baselines:
        if name not in BASELINES:
            raise ConfigError(
                f"config key 'eval.baselines' unknown baseline {name!r}; available: {', '.join(sorted(BASELINES))}"
            )


def synthetic_config(config: TrainingConfig):
    """The ``SyntheticConfig`` of ``data.synthetic`` (lists become the config's ranges), or ``None``."""
    if not config.data.synthetic:
        return None
    from dataclasses import fields

    from read_vla.data.synthetic import SyntheticConfig

    known = {item.name for item in fields(SyntheticConfig)}
    for key in config.data.synthetic:
        if key not in known:
            raise ConfigError(
                f"config key 'data.synthetic.{key}' is not a SyntheticConfig field; known: {', '.join(sorted(known))}"
            )
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in config.data.synthetic.items()}
    try:
        return SyntheticConfig(**values)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"config key 'data.synthetic': {error}") from None


def preflight(config: TrainingConfig, resume: str | None = None) -> None:
    """Fail fast, before any model is loaded, on whatever can be checked from the configuration.

    Raises:
        ConfigError: naming the key or path and what to do.
    """
    read_vla_config(config)
    check_baselines(config)
    if config.data.build_synthetic:
        synthetic_config(config)
    if "wandb" in config.logging.trackers and importlib.util.find_spec("wandb") is None:
        raise ConfigError(
            "config key 'logging.trackers' asks for wandb, which is not installed; pip install wandb "
            "or remove it from the list"
        )
    if "tensorboard" in config.logging.trackers and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError(
            "config key 'logging.trackers' asks for tensorboard, which is not installed; pip install tensorboard"
        )
    data = Path(config.data.path)
    if data.exists():
        _check_dataset(data, required_splits(config))
    elif not config.data.build_synthetic:
        raise ConfigError(
            f"config key 'data.path': dataset {data} does not exist; build it with data_prep/ "
            f"(e.g. python data_prep/build_synthetic.py --out {data}) or set data.build_synthetic=true "
            "in the preset (or --set data.build_synthetic=true) to build a synthetic one there, as the "
            "debug and tiny presets do"
        )
    base = Path(config.model.base).expanduser()
    if not base.exists() and not config.model.build_tiny_base and _looks_like_path(config.model.base):
        raise ConfigError(
            f"config key 'model.base': {base} does not exist; give a local Qwen3-VL folder or a hub id "
            "such as Qwen/Qwen3-VL-2B-Instruct, or set model.build_tiny_base=true in the preset (or --set "
            "model.build_tiny_base=true) to write a tiny random backbone there, as the debug and tiny "
            "presets do"
        )
    if resume not in (None, "auto") and not Path(resume).is_dir():
        raise ConfigError(f"--resume {resume}: no such checkpoint folder (use --resume auto for the newest)")
    check_writable(config.resolved_output_dir, "output_dir (--output-dir)")
    if config.data.build_synthetic and not data.exists():
        check_writable(data, "data.path")
    if config.model.build_tiny_base and not base.exists():
        check_writable(base, "model.base")


def check_writable(path: Path, key: str) -> None:
    """Refuse a folder the run could not create or write into, before any work.

    Raises:
        ConfigError: naming the key, the path and the folder that is not writable (or is a file).
    """
    path = Path(path).expanduser()
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing != path and not existing.is_dir():
        raise ConfigError(f"{key} {path}: {existing} is a file, so the folder cannot be created")
    if existing.is_dir() and not os.access(existing, os.W_OK | os.X_OK):
        action = "write into it" if existing == path else f"create it in {existing}"
        raise ConfigError(f"{key} {path}: permission denied (cannot {action}); choose a folder you can write")


def ensure_inputs(config: TrainingConfig, log=print) -> None:
    """Write the tiny random backbone and the synthetic dataset when asked for and missing.

    Call on one process (the recipe uses ``accelerator.main_process_first``).
    """
    base = Path(config.model.base).expanduser()
    if config.model.build_tiny_base and not base.exists():
        from read_vla.testing import make_tiny_base

        log(f"writing a tiny random Qwen3-VL backbone to {base}")
        make_tiny_base(base)
    data = Path(config.data.path)
    if config.data.build_synthetic and not data.exists():
        from read_vla.data.builders import build_synthetic

        log(f"building {config.data.num_scenes} synthetic scenes in {data}")
        report = build_synthetic(
            data,
            config.data.num_scenes,
            seed=config.data.synthetic_seed,
            val_fraction=config.data.val_fraction,
            test_fraction=config.data.test_fraction,
            config=synthetic_config(config),
            num_proc=config.data.build_num_proc,
            progress=True,
        )
        log(report.summary())
    _check_dataset(data, required_splits(config))
