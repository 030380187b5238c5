"""Configuration of the driving-QA stage (stage 1, ``recipes/train_qa.py``).

``QATrainingConfig`` is a ``TrainingConfig`` with its own data, model and evaluation
sections; the optimiser, schedule, training length, checkpoint and logging sections are the
READ stage's, so both stages read, override (``--set``), validate, print and save their
configuration the same way (``load_config(path, overrides, schema=QATrainingConfig)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from read_vla.conventions import TEST_FRACTION, VAL_FRACTION

from .config import TrainingConfig, _require

QA_TRAINING_MODES = ("lora", "full")
QA_DTYPES = ("float32", "bfloat16", "float16")


@dataclass
class QADataConfig:
    """The driving-QA dataset, and how to build it when it is missing."""

    path: str = "outputs/data/driving_qa"  # driving-QA dataset folder (build_driving_qa's output)
    build: bool = False  # when `path` is missing, build it from the scene dataset `scenes`
    scenes: str = "outputs/data/synthetic"  # scene dataset the QA build reads (any builder's)
    build_synthetic: bool = False  # when `scenes` is missing too, build a synthetic one there
    num_scenes: int = 1000  # synthetic build only: scenes over all splits
    synthetic_seed: int = 0  # synthetic build only: base seed of the world
    val_fraction: float = VAL_FRACTION  # synthetic build only: share of scenes in the validation split
    test_fraction: float = TEST_FRACTION  # synthetic build only: share of scenes in the test split
    build_num_proc: int = 1  # synthetic build only: worker processes generating scenes
    synthetic: dict = field(default_factory=dict)  # synthetic build only: SyntheticConfig fields to change
    qa_seed: int = 0  # QA build only: seed of the answer balancing
    max_answer_ratio: float | None = (
        2.0  # QA build only: cap of an answer over its kind's rarest (null: none)
    )
    kinds: list[str] = field(default_factory=list)  # question kinds trained and scored (empty: all)
    conversations: bool = (
        False  # train on one sample per scene, all its questions as turns (held-out: one at a time)
    )
    train_split: str = "train"  # split the model trains on
    eval_split: str = "validation"  # split of the periodic evaluation
    test_split: str = "test"  # split of the final evaluation (eval_results.json)
    num_workers: int = 0  # DataLoader worker processes per training process
    min_pixels: int | None = None  # image pixel budget for the processor (None: processor's)
    max_pixels: int | None = None  # upper pixel budget; images are resized, never truncated

    def __post_init__(self) -> None:
        _require(bool(self.path), "data.path", "must name a driving-QA dataset directory")
        _require(self.num_scenes >= 3, "data.num_scenes", f"must be at least 3, got {self.num_scenes}")
        _require(self.num_workers >= 0, "data.num_workers", f"must be >= 0, got {self.num_workers}")
        _require(self.build_num_proc >= 1, "data.build_num_proc", f"must be >= 1, got {self.build_num_proc}")
        for name in ("val_fraction", "test_fraction"):
            value = getattr(self, name)
            _require(0 <= value < 1, f"data.{name}", f"must lie in [0, 1), got {value}")
        _require(
            self.max_answer_ratio is None or self.max_answer_ratio >= 1,
            "data.max_answer_ratio",
            f"must be >= 1 or null, got {self.max_answer_ratio}",
        )
        for name in ("min_pixels", "max_pixels"):
            value = getattr(self, name)
            _require(value is None or value > 0, f"data.{name}", f"must be positive or null, got {value}")
        from read_vla.data.driving_qa import QUESTION_KINDS  # a leaf of data: no builder, no model

        for kind in self.kinds:
            _require(
                kind in QUESTION_KINDS,
                "data.kinds",
                f"has unknown kind {kind!r}; known: {', '.join(QUESTION_KINDS)}",
            )


@dataclass
class QAModelConfig:
    """The Qwen3-VL to teach the scene in text, and what of it trains."""

    base: str = "Qwen/Qwen3-VL-2B-Instruct"  # local Qwen3-VL directory or hub name
    build_tiny_base: bool = False  # when `base` is a missing local path, write a tiny random one there
    training: str = "lora"  # lora (adapters on the language model) or full (every language-model weight)
    lora_rank: int = 16  # LoRA rank r
    lora_alpha: float = 32.0  # LoRA scaling numerator (scale = alpha / r)
    lora_dropout: float = 0.05  # dropout on the LoRA branch
    lora_target_modules: list[str] = field(
        default_factory=list
    )  # LLM linear layers (empty: the READ stage's)
    train_vision: bool = False  # train the vision tower and its mergers too
    dtype: str = "float32"  # storage dtype of the loaded weights (bfloat16 for the 2B model on GPU)
    attn_implementation: str = "sdpa"  # attention kernel passed to from_pretrained
    gradient_checkpointing: bool = False  # recompute activations in backward to save memory

    def __post_init__(self) -> None:
        _require(bool(self.base), "model.base", "must name a backbone directory or hub id")
        _require(
            self.training in QA_TRAINING_MODES,
            "model.training",
            f"must be one of {', '.join(QA_TRAINING_MODES)}, got {self.training!r}",
        )
        _require(self.lora_rank >= 1, "model.lora_rank", f"must be >= 1, got {self.lora_rank}")
        _require(self.lora_alpha > 0, "model.lora_alpha", f"must be positive, got {self.lora_alpha}")
        _require(
            0 <= self.lora_dropout < 1, "model.lora_dropout", f"must lie in [0, 1), got {self.lora_dropout}"
        )
        _require(
            self.dtype in QA_DTYPES,
            "model.dtype",
            f"must be one of {', '.join(QA_DTYPES)}, got {self.dtype!r}",
        )


@dataclass
class QAEvalConfig:
    """Held-out exact-match accuracy per question kind, by greedy generation."""

    every_steps: int = 0  # optimizer steps between validation runs (0: none during training)
    num_questions: int | None = 256  # validation questions per periodic run (null: the whole split)
    final: bool = True  # evaluate on the test split at the end and write eval_results.json
    test_questions: int | None = None  # questions of the final evaluation (null: the whole split)
    batch_size: int = 16  # questions per generate call per process
    max_new_tokens: int = 12  # tokens generated per answer (the longest answer is a few words)
    num_examples: int = 8  # questions written to eval_results.json with the model's answer

    def __post_init__(self) -> None:
        _require(self.every_steps >= 0, "eval.every_steps", f"must be >= 0, got {self.every_steps}")
        for name in ("num_questions", "test_questions"):
            value = getattr(self, name)
            _require(value is None or value >= 1, f"eval.{name}", f"must be >= 1 or null, got {value}")
        _require(self.batch_size >= 1, "eval.batch_size", f"must be >= 1, got {self.batch_size}")
        _require(self.max_new_tokens >= 1, "eval.max_new_tokens", f"must be >= 1, got {self.max_new_tokens}")
        _require(self.num_examples >= 0, "eval.num_examples", f"must be >= 0, got {self.num_examples}")


@dataclass
class QATrainingConfig(TrainingConfig):
    """Everything one driving-QA run needs; `preset` names it and the default output folder."""

    preset: str = "qa"  # name of the preset (default output folder outputs/<preset>)
    data: QADataConfig = field(default_factory=QADataConfig)
    model: QAModelConfig = field(default_factory=QAModelConfig)
    eval: QAEvalConfig = field(default_factory=QAEvalConfig)
