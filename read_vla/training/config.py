"""Training configuration: dataclasses, YAML presets and ``--set key=value`` overrides.

A configuration is a tree of dataclasses (``TrainingConfig`` and its sections). It is read
from a YAML file, optionally ``extends`` another YAML file, takes dotted overrides such as
``--set optim.lr=2e-4``, and validates itself on construction: an unknown key, a value of
the wrong type or out of range fails with the dotted key, where it came from, and what is
allowed. The resolved configuration is what the recipe prints and saves beside every
checkpoint (``to_dict`` / ``to_yaml``).

The ``model.config`` section is a free mapping of ``ReadVLAConfig`` fields; the recipe
checks its keys against ``ReadVLAConfig`` (and ``eval.baselines`` against the evaluation's
baselines) before any model is loaded: this module imports nothing of the model, the data
builders or the evaluation. Building missing inputs is off unless a preset opts in.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from read_vla.conventions import TEST_FRACTION, VAL_FRACTION
from read_vla.errors import ConfigError


# ---------------------------------------------------------------------------- sections
@dataclass
class DataConfig:
    """Where the scenes come from and how they become batches."""

    path: str = "outputs/data/synthetic"  # dataset directory written by a builder (load_scenes)
    build_synthetic: bool = False  # when `path` is missing, build it with the synthetic world (debug, tiny)
    num_scenes: int = 1000  # synthetic build only: scenes over all splits
    synthetic_seed: int = 0  # synthetic build only: base seed of the world
    val_fraction: float = VAL_FRACTION  # synthetic build only: share of scenes in the validation split
    test_fraction: float = TEST_FRACTION  # synthetic build only: share of scenes in the test split
    build_num_proc: int = 1  # synthetic build only: worker processes generating scenes
    synthetic: dict = field(default_factory=dict)  # synthetic build only: SyntheticConfig fields to change
    train_split: str = "train"  # split the model trains on
    eval_split: str = "validation"  # split of the periodic evaluation
    test_split: str = "test"  # split of the final evaluation (eval_results.json)
    num_workers: int = 0  # DataLoader worker processes per training process
    min_pixels: int | None = None  # image pixel budget for the processor (None: processor's)
    max_pixels: int | None = None  # upper pixel budget; images are resized, never truncated

    def __post_init__(self) -> None:
        _require(bool(self.path), "data.path", "must name a dataset directory")
        _require(self.num_scenes >= 3, "data.num_scenes", f"must be at least 3, got {self.num_scenes}")
        _require(self.num_workers >= 0, "data.num_workers", f"must be >= 0, got {self.num_workers}")
        _require(self.build_num_proc >= 1, "data.build_num_proc", f"must be >= 1, got {self.build_num_proc}")
        for name in ("val_fraction", "test_fraction"):
            value = getattr(self, name)
            _require(0 <= value < 1, f"data.{name}", f"must lie in [0, 1), got {value}")
        _require(
            self.val_fraction + self.test_fraction < 1,
            "data.val_fraction",
            f"plus data.test_fraction must leave scenes to train on, got {self.val_fraction} + {self.test_fraction}",
        )
        for name in ("train_split", "eval_split", "test_split"):
            _require(bool(getattr(self, name)), f"data.{name}", "must name a split")
        for name in ("min_pixels", "max_pixels"):
            value = getattr(self, name)
            _require(value is None or value > 0, f"data.{name}", f"must be positive or null, got {value}")
        if self.min_pixels is not None and self.max_pixels is not None:
            _require(
                self.min_pixels <= self.max_pixels,
                "data.min_pixels",
                f"({self.min_pixels}) must not exceed data.max_pixels ({self.max_pixels})",
            )


@dataclass
class ModelConfig:
    """The backbone to start from and the READ model's settings."""

    base: str = "Qwen/Qwen3-VL-2B-Instruct"  # local Qwen3-VL directory or hub name of the backbone
    build_tiny_base: bool = False  # when `base` is a missing local path, write a tiny random one there
    config: dict = field(default_factory=dict)  # ReadVLAConfig fields (checked against it)

    def __post_init__(self) -> None:
        _require(bool(self.base), "model.base", "must name a backbone directory or hub id")
        for key in self.config:
            _require(isinstance(key, str), "model.config", f"keys must be strings, got {key!r}")


@dataclass
class OptimConfig:
    """AdamW with one learning rate per parameter group (null: use `lr`)."""

    lr: float = 1e-4  # base rate: fully trained LLM weights and anything in no named group
    lr_lora: float | None = None  # LoRA adapters
    lr_token_rows: float | None = None  # embedding rows of the risk and trajectory placeholders
    lr_heads: float | None = None  # field decoder and trajectory head
    lr_vision: float | None = None  # vision tower and merger, when trained
    weight_decay: float = 0.0  # decoupled weight decay on matrices (never on biases, norms, rows)
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])  # AdamW betas
    eps: float = 1e-8  # AdamW epsilon
    max_grad_norm: float = 1.0  # clip the global gradient norm to this (0: no clipping)

    def __post_init__(self) -> None:
        _require(self.lr > 0, "optim.lr", f"must be positive, got {self.lr}")
        for name in ("lr_lora", "lr_token_rows", "lr_heads", "lr_vision"):
            value = getattr(self, name)
            _require(value is None or value >= 0, f"optim.{name}", f"must be >= 0 or null, got {value}")
        _require(self.weight_decay >= 0, "optim.weight_decay", f"must be >= 0, got {self.weight_decay}")
        _require(
            len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
            "optim.betas",
            f"must be two numbers in [0, 1), got {self.betas}",
        )
        _require(self.eps > 0, "optim.eps", f"must be positive, got {self.eps}")
        _require(self.max_grad_norm >= 0, "optim.max_grad_norm", f"must be >= 0, got {self.max_grad_norm}")


@dataclass
class ScheduleConfig:
    """Learning-rate schedule: linear warmup, then cosine decay (or constant)."""

    name: str = "cosine"  # "cosine" or "constant" after warmup
    warmup_steps: int | None = None  # optimizer steps of linear warmup (null: use warmup_ratio)
    warmup_ratio: float = 0.05  # warmup as a fraction of all optimizer steps
    min_lr_ratio: float = 0.0  # the cosine ends at this fraction of each group's rate

    def __post_init__(self) -> None:
        _require(
            self.name in ("cosine", "constant"),
            "schedule.name",
            f"must be cosine or constant, got {self.name!r}",
        )
        _require(
            self.warmup_steps is None or self.warmup_steps >= 0,
            "schedule.warmup_steps",
            f"must be >= 0 or null, got {self.warmup_steps}",
        )
        _require(
            0 <= self.warmup_ratio < 1,
            "schedule.warmup_ratio",
            f"must lie in [0, 1), got {self.warmup_ratio}",
        )
        _require(
            0 <= self.min_lr_ratio <= 1,
            "schedule.min_lr_ratio",
            f"must lie in [0, 1], got {self.min_lr_ratio}",
        )


@dataclass
class TrainConfig:
    """Length, batch and precision of training."""

    max_steps: int | None = None  # optimizer steps to train (exactly one of max_steps and epochs)
    epochs: float | None = 1.0  # passes over the training split, converted to optimizer steps
    per_device_batch_size: int = 4  # samples per process per micro-batch
    gradient_accumulation_steps: int = 1  # micro-batches per optimizer step
    mixed_precision: str | None = None  # "no", "fp16" or "bf16"; null: the accelerate launch setting
    log_every_steps: int = 10  # optimizer steps between tracker logs
    exit_after_steps: int | None = None  # stop (with a checkpoint) after this many steps of this run
    # Threads of each training process on CPU. 0: the cores this process may run on, shared
    # among this machine's training processes. `accelerate launch` without a CPU config sets
    # OMP_NUM_THREADS=1, which leaves all but one core idle; N pins exactly N threads.
    cpu_threads: int = 0
    # Sample the risk field on CPU with the compiled kernels (read_vla.field.compiled_sampling;
    # the same values, about 3x faster, after about a minute of compiling on the first step).
    # READ_VLA_FIELD_COMPILE=1 turns them on as well. No effect on GPU.
    field_compile: bool = False
    # On CPU, let glibc keep freed memory for reuse (read_vla.training.runtime.keep_freed_memory):
    # steps no longer fault their buffers in afresh (0.196 s against 0.208-0.217 s a tiny-preset step),
    # and the process keeps up to 256 MB of freed memory mapped. No effect on GPU.
    cpu_keep_freed_memory: bool = True

    def __post_init__(self) -> None:
        _require(
            isinstance(self.field_compile, bool),
            "train.field_compile",
            f"must be true or false, got {self.field_compile!r}",
        )
        _require(
            (self.max_steps is None) != (self.epochs is None),
            "train.max_steps",
            f"set exactly one of train.max_steps and train.epochs (got {self.max_steps} and {self.epochs}); "
            "set the other to null",
        )
        _require(
            self.max_steps is None or self.max_steps >= 1,
            "train.max_steps",
            f"must be >= 1, got {self.max_steps}",
        )
        _require(
            self.epochs is None or self.epochs > 0, "train.epochs", f"must be positive, got {self.epochs}"
        )
        _require(
            self.per_device_batch_size >= 1,
            "train.per_device_batch_size",
            f"must be >= 1, got {self.per_device_batch_size}",
        )
        _require(
            self.gradient_accumulation_steps >= 1,
            "train.gradient_accumulation_steps",
            f"must be >= 1, got {self.gradient_accumulation_steps}",
        )
        _require(
            self.mixed_precision in (None, "no", "fp16", "bf16"),
            "train.mixed_precision",
            f"must be no, fp16, bf16 or null, got {self.mixed_precision!r}",
        )
        _require(
            self.log_every_steps >= 1, "train.log_every_steps", f"must be >= 1, got {self.log_every_steps}"
        )
        _require(self.cpu_threads >= 0, "train.cpu_threads", f"must be >= 0, got {self.cpu_threads}")
        _require(
            self.exit_after_steps is None or self.exit_after_steps >= 1,
            "train.exit_after_steps",
            f"must be >= 1 or null, got {self.exit_after_steps}",
        )


@dataclass
class CheckpointConfig:
    """Resumable checkpoints under `<output_dir>/checkpoints` and the final export."""

    every_steps: int = 500  # optimizer steps between checkpoints (0: only at the end)
    keep_last: int = 3  # complete checkpoints kept; older ones are deleted
    export_final: bool = True  # write `<output_dir>/model` with save_pretrained at the end

    def __post_init__(self) -> None:
        _require(self.every_steps >= 0, "checkpoint.every_steps", f"must be >= 0, got {self.every_steps}")
        _require(self.keep_last >= 1, "checkpoint.keep_last", f"must be >= 1, got {self.keep_last}")


@dataclass
class EvalConfig:
    """Evaluation against cheap baselines: open-loop metrics and NAVSIM's PDM score."""

    every_steps: int = 0  # optimizer steps between validation runs (0: none during training)
    num_scenes: int | None = 64  # validation scenes per periodic run (null: the whole split)
    test_scenes: int | None = None  # scenes of the final test evaluation (null: the whole split)
    batch_size: int = 8  # scenes per forward pass per process
    final: bool = True  # evaluate on the test split at the end and write eval_results.json
    # names of read_vla.eval.baselines.BASELINES (checked by the recipe before it loads anything)
    baselines: list[str] = field(default_factory=lambda: ["constant_velocity", "constant_acceleration"])
    input_checks: bool = True  # final evaluation: image/command sensitivity and field quality too
    input_check_scenes: int | None = None  # scenes of those checks (null: the test scenes)
    field_border: int = 4  # field quality: cells this far from the grid's edge count as interior
    pdm: bool = True  # also score NAVSIM's PDM score and its sub-scores (read_vla.eval.pdm)
    pdm_version: str = "v1"  # v1: PDMS; v2: EPDMS
    pdm_num_proc: int = 1  # processes of the PDM scorer

    def __post_init__(self) -> None:
        _require(self.every_steps >= 0, "eval.every_steps", f"must be >= 0, got {self.every_steps}")
        _require(
            self.pdm_version in ("v1", "v2"),
            "eval.pdm_version",
            f"must be v1 or v2, got {self.pdm_version!r}",
        )
        _require(self.pdm_num_proc >= 1, "eval.pdm_num_proc", f"must be >= 1, got {self.pdm_num_proc}")
        _require(
            self.input_check_scenes is None or self.input_check_scenes >= 2,
            "eval.input_check_scenes",
            f"must be >= 2 or null, got {self.input_check_scenes}",
        )
        _require(
            0 <= self.field_border < 32, "eval.field_border", f"must lie in [0, 32), got {self.field_border}"
        )
        for name in ("num_scenes", "test_scenes"):
            value = getattr(self, name)
            _require(value is None or value >= 1, f"eval.{name}", f"must be >= 1 or null, got {value}")
        _require(self.batch_size >= 1, "eval.batch_size", f"must be >= 1, got {self.batch_size}")


@dataclass
class LoggingConfig:
    """Accelerate trackers."""

    trackers: list[str] = field(default_factory=lambda: ["tensorboard"])  # tensorboard, wandb
    project: str = "read_vla"  # tracker project name
    run_name: str | None = None  # run name for W&B (null: the preset name)

    def __post_init__(self) -> None:
        allowed = ("tensorboard", "wandb")
        for name in self.trackers:
            _require(
                name in allowed, "logging.trackers", f"unknown tracker {name!r}; use {' or '.join(allowed)}"
            )


@dataclass
class TrainingConfig:
    """Everything one training run needs; `preset` names it and the default output folder."""

    preset: str = "custom"  # name of the preset (default output folder outputs/<preset>)
    seed: int = 0  # seeds model initialisation, data order and dropout
    output_dir: str | None = None  # where checkpoints, logs and results go (null: outputs/<preset>)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)

    def __post_init__(self) -> None:
        _require(bool(self.preset), "preset", "must be a non-empty name")

    @property
    def resolved_output_dir(self) -> Path:
        """``output_dir``, or ``outputs/<preset>`` when it is null."""
        return Path(self.output_dir) if self.output_dir else Path("outputs") / self.preset

    def to_dict(self) -> dict:
        """The whole configuration as plain YAML-able values."""
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)


def _require(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"config key '{key}' {message}")


# ---------------------------------------------------------------------------- building from mappings
def _type_name(tp) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", dict: "a mapping"}
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return " or ".join(_type_name(a) for a in args) + " or null"
    if origin is list:
        return f"a list of {_type_name(typing.get_args(tp)[0]).removeprefix('a ').removeprefix('an ')}s"
    return names.get(tp, getattr(tp, "__name__", str(tp)))


def _convert(value: Any, tp, key: str, source: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and return it converted (int -> float, etc.)."""

    def fail() -> typing.NoReturn:
        raise ConfigError(f"config key '{key}' expects {_type_name(tp)}, got {value!r} ({source})")

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        for arg in args:
            try:
                return _convert(value, arg, key, source)
            except ConfigError:
                continue
        fail()
    if origin is list:
        if not isinstance(value, (list, tuple)):
            fail()
        (item_tp,) = typing.get_args(tp)
        return [_convert(v, item_tp, f"{key}[{i}]", source) for i, v in enumerate(value)]
    if tp is bool:
        if isinstance(value, bool):
            return value
        fail()
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        fail()
    if tp is float:
        if isinstance(value, bool):
            fail()
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            # YAML 1.1 reads `1e-4` (no dot) as a string; accept any finite number written out.
            try:
                number = float(value)
            except ValueError:
                fail()
            if math.isfinite(number):
                return number
        fail()
    if tp is str:
        if isinstance(value, str):
            return value
        fail()
    if tp is dict:
        if isinstance(value, dict):
            return dict(value)
        fail()
    raise TypeError(f"unsupported annotation {tp!r} for {key}")


def _build(cls, data: dict, prefix: str, source: str):
    """Instantiate the dataclass ``cls`` from the mapping ``data``, recursing into sections."""
    if not isinstance(data, dict):
        raise ConfigError(f"config section '{prefix or 'root'}' must be a mapping, got {data!r} ({source})")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in known]
    if unknown:
        key = unknown[0]
        close = difflib.get_close_matches(str(key), known, n=1)
        hint = f"; did you mean '{_join(prefix, close[0])}'?" if close else ""
        raise ConfigError(
            f"unknown config key '{_join(prefix, key)}' ({source}){hint} "
            f"Known keys of '{prefix or 'root'}': {', '.join(known)}"
        )
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        key = _join(prefix, name)
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _build(tp, value if value is not None else {}, key, source)
        else:
            kwargs[name] = _convert(value, tp, key, source)
    return cls(**kwargs)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else str(name)


def _merge(base: dict, update: dict) -> dict:
    """Recursive dict merge; mappings merge key by key, everything else replaces."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------------------- YAML and overrides
def read_yaml(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """Read a config file, resolving ``extends: other.yaml`` (relative to the file) first.

    Raises:
        ConfigError: when the file is missing, is not valid YAML, is not a mapping, or the
            ``extends`` chain loops.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    resolved = path.resolve()
    if resolved in _seen:
        raise ConfigError(f"config file {path} extends itself (chain: {' -> '.join(str(p) for p in _seen)})")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise ConfigError(f"config file {path} is not valid YAML: {error}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of sections, got {type(data).__name__}")
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"config key 'extends' in {path} must be a file name, got {parent!r}")
    return _merge(read_yaml(path.parent / parent, (*_seen, resolved)), data)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``key.sub=value`` into the dotted key path and the YAML-parsed value.

    Raises:
        ConfigError: when there is no ``=`` or the key is empty.
    """
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key=value, e.g. optim.lr=2e-4")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"override {text!r} has an empty key part; use dotted keys like train.max_steps=10")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return parts, value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Return ``data`` with each ``key=value`` override applied (dotted keys create sections)."""
    out = _merge({}, data)
    for text in overrides:
        parts, value = parse_override(text)
        node = out
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                raise ConfigError(
                    f"override {text!r}: '{'.'.join(parts[: depth + 1])}' is a value, not a section"
                )
            node = child
        node[parts[-1]] = value
    return out


def config_from_dict(data: dict, source: str = "mapping", schema: type = TrainingConfig) -> TrainingConfig:
    """Validate a plain mapping into a ``TrainingConfig`` (``source`` appears in errors).

    ``schema`` is the configuration class to build: ``TrainingConfig`` or a subclass with its
    own sections (the driving-QA stage's ``QATrainingConfig``).
    """
    return _build(schema, data, "", source)


def load_config(
    path: str | Path | None = None, overrides: list[str] | None = None, schema: type = TrainingConfig
) -> TrainingConfig:
    """Read a YAML preset (or start from defaults), apply ``--set`` overrides and validate.

    Args:
        path: YAML file; ``None`` starts from the dataclass defaults.
        overrides: ``key=value`` strings with dotted keys, applied in order.
        schema: the configuration class (``TrainingConfig`` or a subclass).

    Returns:
        The validated configuration, an instance of ``schema``.

    Raises:
        ConfigError: naming the file or the dotted key that is wrong.
    """
    data = read_yaml(path) if path is not None else {}
    source = f"from {path}" if path is not None else "defaults"
    if overrides:
        data = apply_overrides(data, overrides)
        source += " with --set overrides"
    return config_from_dict(data, source, schema)


def flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """``{"optim": {"lr": 1}}`` -> ``{"optim.lr": 1}``; lists and empty mappings become strings."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = _join(prefix, key)
        if isinstance(value, dict) and value:
            out.update(flatten(value, name))
        elif isinstance(value, (int, float, str, bool)):
            out[name] = value
        else:
            out[name] = str(value)
    return out


def preset_summaries(
    folder: str | Path, prefix: str = "", exclude_prefix: str | tuple[str, ...] | None = None
) -> str:
    """One line per preset in ``folder`` (``--help``'s list): its name and its comment's first line.

    Each preset opens with ``# name: what it is``; ``prefix`` / ``exclude_prefix`` pick the
    stage's presets by file name (``qa_`` for stage 1, ``rl_`` for stage 3; a tuple excludes several).
    """
    lines = []
    for path in sorted(Path(folder).glob("*.yaml")):
        name = path.stem
        if not name.startswith(prefix) or (exclude_prefix and name.startswith(exclude_prefix)):
            continue
        comment = []
        for line in path.read_text().splitlines():
            if not line.startswith("#"):
                break
            comment.append(line.lstrip("#").strip())
        text = " ".join(comment)
        text = text.split(":", 1)[1].strip() if text.startswith(f"{name}:") else text
        sentence = re.split(r"(?<=[.;])\s(?=[A-Z`])", text, maxsplit=1)[0].rstrip(".;")
        if len(sentence) > 100:
            sentence = sentence[: sentence.rfind(" ", 0, 97)] + " ..."
        lines.append(f"  {name:28s} {sentence}")
    return "\n".join(lines)
