"""Configuration of the READ VLA planner (Sec. 3.3.2): backbone, placeholders, heads, losses, training.

``ReadVLAConfig`` is a transformers ``PretrainedConfig`` (``model_type = "read_vla"``) so it
saves as ``config.json`` beside the checkpoint and loads with ``AutoConfig``. Every field has
a default that reproduces the paper's setting where the paper gives one; the whole config is
validated on construction and a bad value fails with the field's name and the allowed range.
"""

from __future__ import annotations

import math

import torch
from huggingface_hub.dataclasses import strict
from transformers import PretrainedConfig

from read_vla.conventions import NUM_POSES
from read_vla.errors import ConfigError
from read_vla.field.grid import FieldGrid
from read_vla.field.losses import FieldLossWeights

LLM_TRAINING_MODES = ("lora", "full", "frozen")
BACKBONE_DTYPES = ("float32", "bfloat16", "float16")
ATTN_IMPLEMENTATIONS = ("sdpa", "eager", "flash_attention_2", "flash_attention_3", "flex_attention")

BOOLEAN_FIELDS = (
    "decoder_standardize_tokens",
    "decoder_cell_projection",
    "decoder_image_view",
    "head_uses_ego_state",
    "predict_residual",
    "head_standardize_states",
    "head_reads_cells",
    "train_vision",
    "train_merger",
    "gradient_checkpointing",
)

# The linear layers of Qwen3-VL's language model (the vision tower names its layers
# ``qkv``/``proj``/``linear_fc*``, so these names never touch it).
DEFAULT_LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@strict
class ReadVLAConfig(PretrainedConfig):
    """Everything that defines a READ VLA planner, saved as ``config.json`` with every checkpoint.

    The fields ``risk_token_ids``, ``traj_token_ids``, ``backbone_hidden_size``,
    ``backbone_vocab_size`` and ``backbone_config`` are filled by ``ReadVLAForPlanning.from_base``
    from the base model and its tokenizer; leave them ``None`` when writing a config by hand.
    """

    model_type = "read_vla"

    # ---- backbone
    base_model_name_or_path: str = "Qwen/Qwen3-VL-2B-Instruct"  # hub id or local Qwen3-VL directory
    backbone_dtype: str = "float32"  # dtype of the backbone weights: float32, bfloat16 or float16
    backbone_attn_implementation: str = "sdpa"  # attention kernel of the backbone (sdpa, eager, flash_...)
    # ---- placeholders: risk latents Z_r and trajectory queries Z_a
    num_risk_tokens: int = 80  # Nr risk latents, one per cell of the coarse grid
    risk_grid: list[int] | tuple[int, ...] = (10, 8)  # coarse grid (rows along x, columns along y)
    num_queries: int = 6  # M trajectory queries = proposals
    num_poses: int = NUM_POSES  # K future poses per proposal, at the field grid's K slice times
    # ---- risk field and its decoder
    field_grid: dict | None = None  # FieldGrid fields (extents, resolution, slices); None = NAVSIM grid
    sigma_min: float = 0.25  # smallest Gaussian scale in metres
    sigma_max: float = 3.0  # largest Gaussian scale in metres
    decoder_channels: list[int] | tuple[int, ...] = (256, 128, 64, 32)  # widths per resolution, 2x apart
    decoder_initial_weight: float = 0.02  # field weight every cell starts at (a near-empty field)
    decoder_standardize_tokens: bool = False  # standardise H_r per token and feature (running statistics)
    decoder_cell_projection: bool = False  # a linear map of each risk token's own cell after the shared one
    decoder_image_view: bool = False  # the decoder also reads the image-token states, a learned view per cell
    # ---- action head
    head_hidden_size: int = 512  # width of the per-query MLP
    head_num_layers: int = 2  # hidden layers of the per-query MLP
    head_uses_ego_state: bool = True  # feed normalised velocity, acceleration and command to the head
    predict_residual: bool = True  # predict offsets from the constant-velocity rollout v * t_k
    head_standardize_states: bool = False  # standardise the query states per feature (running statistics)
    head_reads_cells: bool = False  # the head also reads the field decoder's coarse map, flattened
    # ---- loss: L = L_traj + lambda_score L_score + beta_field L_field
    lambda_score: float = 1.0  # weight of the proposal-score cross-entropy
    beta_field: float = 1.0  # beta of Sec. 3.3.2, weight of the whole field loss
    field_weight_ndr: float = 1.0  # lambda_n, non-drivable constraint
    field_weight_agent: float = 1.0  # lambda_a, future-agent constraint
    field_weight_reg: float = 0.5  # lambda_r, sparsity prior (the paper's best)
    field_weight_gt: float = 1.0  # lambda_g, expert-path constraint
    field_weight_res: float = 1.0  # lambda_k, kinematic-residual constraint
    field_risk_target: float = 1.0  # r0, target risk on non-drivable and agent cells
    field_turn_scale: float = 0.5  # radians of heading change that scale the residual term by 1/e
    field_weight_dense: float = 0.0  # lambda_d, dense rule-based target instead of the constraints (Table 5)
    field_border_cells: int = 1  # outer rings of the grid left out of ndr, agent and dense
    # ---- what trains
    llm_training: str = "lora"  # lora (adapters + token rows), full (every LLM weight) or frozen (token rows)
    lora_rank: int = 16  # LoRA rank r
    lora_alpha: float = 32.0  # LoRA scaling numerator (scale = alpha / r)
    lora_dropout: float = 0.05  # dropout on the LoRA branch
    lora_target_modules: list[str] | tuple[str, ...] = DEFAULT_LORA_TARGETS  # LLM linear layers with LoRA
    train_vision: bool = False  # train the vision tower (otherwise frozen)
    train_merger: bool = False  # train the vision-to-LLM mergers (main and deepstack)
    gradient_checkpointing: bool = False  # recompute backbone activations in backward to save memory
    init_seed: int = 0  # seed of the placeholder rows and head initialisation
    # ---- filled from the base model by ReadVLAForPlanning.from_base
    risk_token_ids: list[int] | None = None  # token ids of <|risk_0|> ... in order
    traj_token_ids: list[int] | None = None  # token ids of <|traj_0|> ... in order
    backbone_hidden_size: int | None = None  # width d of the backbone's hidden states
    backbone_vocab_size: int | None = None  # rows of the embedding matrix after adding placeholders
    # The base's Qwen3-VL config (``to_dict()``), so ``ReadVLAForPlanning(config)`` and
    # ``AutoModel.from_config(config)`` can build the whole planner (random weights) from it alone.
    backbone_config: dict | None = None

    def __post_init__(self, **kwargs):
        super().__post_init__(**kwargs)
        self.check()

    # ------------------------------------------------------------------ derived
    @property
    def grid(self) -> FieldGrid:
        """The ``FieldGrid`` the risk field lives on."""
        return FieldGrid(**(self.field_grid or {}))

    @property
    def field_loss_weights(self) -> FieldLossWeights:
        """The five constraint weights (plus ``r0`` and the turn scale) as ``FieldLossWeights``."""
        return FieldLossWeights(
            ndr=self.field_weight_ndr,
            agent=self.field_weight_agent,
            reg=self.field_weight_reg,
            gt=self.field_weight_gt,
            res=self.field_weight_res,
            r0=self.field_risk_target,
            turn_scale=self.field_turn_scale,
            dense=self.field_weight_dense,
            border_cells=self.field_border_cells,
        )

    @property
    def uses_field(self) -> bool:
        """Whether the field is decoded at all: ``beta_field = 0`` skips the decoder and its losses."""
        return self.beta_field > 0

    @property
    def pose_times(self) -> list[float]:
        """The ``K`` pose times in seconds: the field grid's ``slice_times`` (pose ``k`` at slice ``k``)."""
        return self.grid.slice_times(dtype=torch.float64).tolist()

    # ------------------------------------------------------------------ validation
    def check(self) -> None:
        """Validate every field; raises ``ConfigError`` naming the field and the allowed values."""
        self._check_scalars()
        self._check_grids()
        self._check_ids()

    def _fail(self, name: str, message: str):
        raise ConfigError(f"ReadVLAConfig.{name} {message}")

    def _positive_int(self, name: str) -> None:
        value = getattr(self, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            self._fail(name, f"must be a positive integer, got {value!r}")

    def _number(
        self, name: str, low: float = -math.inf, high: float = math.inf, low_open: bool = False
    ) -> None:
        value = getattr(self, name)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            self._fail(name, f"must be a finite number, got {value!r}")
        if value < low or value > high or (low_open and value == low):
            if math.isinf(high):
                self._fail(name, f"must be {'>' if low_open else '>='} {low}, got {value}")
            self._fail(name, f"must lie in {'(' if low_open else '['}{low}, {high}], got {value}")

    def _choice(self, name: str, allowed: tuple[str, ...]) -> None:
        value = getattr(self, name)
        if value not in allowed:
            self._fail(name, f"must be one of {', '.join(allowed)}; got {value!r}")

    def _check_scalars(self) -> None:
        """Flags, choices, counts, rates and weights, each against its own range."""
        for name in BOOLEAN_FIELDS:
            if not isinstance(getattr(self, name), bool):
                self._fail(name, f"must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.base_model_name_or_path, str) or not self.base_model_name_or_path:
            self._fail("base_model_name_or_path", "must be a hub id or a local directory")
        self._choice("backbone_dtype", BACKBONE_DTYPES)
        self._choice("backbone_attn_implementation", ATTN_IMPLEMENTATIONS)
        self._choice("llm_training", LLM_TRAINING_MODES)
        for name in ("num_risk_tokens", "num_queries", "num_poses", "head_hidden_size", "head_num_layers"):
            self._positive_int(name)
        self._positive_int("lora_rank")
        self._number("sigma_min", 0.0, low_open=True)
        self._number("sigma_max", self.sigma_min)
        self._number("decoder_initial_weight", 0.0, 1.0, low_open=True)
        if self.decoder_initial_weight >= 1.0:
            self._fail("decoder_initial_weight", f"must lie in (0, 1), got {self.decoder_initial_weight}")
        self._number("lora_alpha", 0.0, low_open=True)
        self._number("lora_dropout", 0.0, 1.0)
        if self.lora_dropout >= 1.0:
            self._fail("lora_dropout", f"must lie in [0, 1), got {self.lora_dropout}")
        for name in (
            "lambda_score",
            "beta_field",
            "field_weight_ndr",
            "field_weight_agent",
            "field_weight_reg",
            "field_weight_gt",
            "field_weight_res",
            "field_weight_dense",
            "field_risk_target",
        ):
            self._number(name, 0.0)
        self._number("field_turn_scale", 0.0, low_open=True)
        if (
            isinstance(self.field_border_cells, bool)
            or not isinstance(self.field_border_cells, int)
            or self.field_border_cells < 0
        ):
            self._fail("field_border_cells", f"must be an integer >= 0, got {self.field_border_cells!r}")
        if not isinstance(self.init_seed, int) or self.init_seed < 0:
            self._fail("init_seed", f"must be a non-negative integer, got {self.init_seed!r}")

    def _check_grids(self) -> None:
        """The coarse risk grid, the field grid and the decoder that joins them agree."""
        # Placeholders: the risk tokens tile the coarse grid row by row.
        grid_shape = tuple(self.risk_grid)
        if len(grid_shape) != 2 or any(not isinstance(n, int) or n < 1 for n in grid_shape):
            self._fail(
                "risk_grid",
                f"must be two positive integers (rows along x, columns along y), got {grid_shape}",
            )
        if grid_shape[0] * grid_shape[1] != self.num_risk_tokens:
            self._fail(
                "num_risk_tokens",
                f"must equal risk_grid rows * columns = {grid_shape[0]} * {grid_shape[1]} = "
                f"{grid_shape[0] * grid_shape[1]}, got {self.num_risk_tokens}",
            )

        # Field grid: the decoder doubles the coarse grid once per extra entry of decoder_channels.
        try:
            grid = self.grid
        except (TypeError, ValueError) as error:
            self._fail("field_grid", f"is not a valid FieldGrid ({error})")
        if grid.num_slices != self.num_poses:
            self._fail(
                "field_grid", f"must have num_slices == num_poses = {self.num_poses}, got {grid.num_slices}"
            )
        # Configs saved before the pose times became the grid's carry a pose_dt equal to its slice_dt.
        legacy_dt = getattr(self, "pose_dt", None)
        if legacy_dt is not None and legacy_dt != grid.slice_dt:
            self._fail(
                "pose_dt",
                f"is no longer a field: pose k is at field_grid's slice_dt * (k + 1) = {grid.slice_dt} * (k + 1) "
                f"s; set field_grid={{'slice_dt': {legacy_dt}}} instead of pose_dt={legacy_dt}",
            )
        channels = tuple(self.decoder_channels)
        if not channels or any(not isinstance(c, int) or c < 1 for c in channels):
            self._fail("decoder_channels", f"must be a non-empty list of positive integers, got {channels}")
        factor = 2 ** (len(channels) - 1)
        if (grid_shape[0] * factor, grid_shape[1] * factor) != (grid.height, grid.width):
            self._fail(
                "decoder_channels",
                f"has {len(channels)} entries, so the decoder upsamples the {grid_shape[0]} x {grid_shape[1]} "
                f"risk grid by {factor} to {grid_shape[0] * factor} x {grid_shape[1] * factor}, but the field "
                f"grid is {grid.height} x {grid.width}; use one entry per doubling "
                "(risk_grid * 2^(len - 1) must equal the field grid)",
            )

    def _check_ids(self) -> None:
        """LoRA targets, placeholder token ids and the backbone's own settings."""
        targets = tuple(self.lora_target_modules)
        if not targets or any(not isinstance(t, str) or not t.isidentifier() for t in targets):
            self._fail("lora_target_modules", f"must be a non-empty list of module names, got {targets}")

        for name, count in (("risk_token_ids", self.num_risk_tokens), ("traj_token_ids", self.num_queries)):
            ids = getattr(self, name)
            if ids is None:
                continue
            if len(ids) != count or any(not isinstance(i, int) or i < 0 for i in ids):
                self._fail(name, f"must list {count} non-negative token ids, got {ids}")
        if self.risk_token_ids is not None and self.traj_token_ids is not None:
            if (
                len(set(self.risk_token_ids) | set(self.traj_token_ids))
                != self.num_risk_tokens + self.num_queries
            ):
                self._fail(
                    "traj_token_ids", "must not share ids with risk_token_ids, and ids must be distinct"
                )
        for name in ("backbone_hidden_size", "backbone_vocab_size"):
            if getattr(self, name) is not None:
                self._positive_int(name)
        if self.backbone_config is not None:
            if (
                not isinstance(self.backbone_config, dict)
                or self.backbone_config.get("model_type") != "qwen3_vl"
            ):
                self._fail(
                    "backbone_config", "must be a Qwen3-VL config as a dict (model_type 'qwen3_vl'), or None"
                )

    @property
    def placeholder_ids(self) -> list[int]:
        """Risk then trajectory token ids (filled by ``from_base``)."""
        if self.risk_token_ids is None or self.traj_token_ids is None:
            raise ConfigError(
                "ReadVLAConfig.risk_token_ids / traj_token_ids are unset; build the model with "
                "ReadVLAForPlanning.from_base(base, config), which adds the placeholder tokens"
            )
        return list(self.risk_token_ids) + list(self.traj_token_ids)
