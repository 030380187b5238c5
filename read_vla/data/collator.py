"""Turn scene rows into model batches: the chat prompt, image tokens, and field/trajectory targets.

``ReadVLACollator`` is the only place that tokenises (``STYLE.md``: the model never does):
it builds the prompt of ``read_vla.data.prompt`` for each row, resizes the image with
qwen-vl-utils' ``smart_resize`` into ``[min_pixels, max_pixels]`` (both sides multiples of
``patch_size * merge_size``, so the processor keeps the size and every image token), runs
the model's processor, and adds the targets of the field constraints and the planner.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from read_vla.conventions import COMMANDS, POSE_DT, normalize_command, risk_tokens, traj_tokens
from read_vla.data.field_inputs import rule_based_target
from read_vla.data.prompt import DEFAULT_SYSTEM_PROMPT, build_messages, render_prompt
from read_vla.data.schema import ARRAY_FIELDS, NON_DRIVABLE_SHAPE, NUM_AGENT_SLICES
from read_vla.field.grid import FieldGrid
from read_vla.field.targets import rasterize_boxes, rasterize_polygons

# Below one image token (32 x 32 pixels) a side, an image shows nothing the model could read.
MIN_IMAGE_SIDE = 32
# Image budget per sample: 16 to 256 image tokens of 32 x 32 pixels (Qwen3-VL: 16 px patches
# merged 2 x 2). A 512 x 256 front camera gives 128 tokens.
DEFAULT_MIN_PIXELS = 16 * 32 * 32
DEFAULT_MAX_PIXELS = 256 * 32 * 32
TRAJECTORY_SHAPE = ARRAY_FIELDS["trajectory"][0]  # (K, 3)


class MissingPlaceholderTokensError(ValueError):
    """The processor's tokenizer does not know the risk/trajectory placeholder tokens."""


def load_image(image, where: str = "image"):
    """An RGB PIL image from a PIL image, a datasets ``{"bytes", "path"}`` dict, a path or an array."""
    from PIL import Image

    if isinstance(image, Image.Image):
        pass
    elif isinstance(image, Mapping) and (image.get("bytes") or image.get("path")):
        image = Image.open(io.BytesIO(image["bytes"])) if image.get("bytes") else Image.open(image["path"])
    elif isinstance(image, (str, Path)):
        if not Path(image).is_file():
            raise ValueError(f"{where}: image file {str(image)!r} does not exist")
        image = Image.open(image)
    elif isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[-1] in (3, 4):
        if image.dtype != np.uint8:
            hint = (
                " (for values in [0, 1]: (array * 255).round().astype(np.uint8))"
                if image.dtype.kind == "f"
                else ""
            )
            raise ValueError(f"{where}: an image array must be uint8 (0-255), got {image.dtype}{hint}")
        image = Image.fromarray(image)
    else:
        raise ValueError(
            f"{where}: expected a PIL image, a datasets image dict, a file path or an (H, W, 3) uint8 array, "
            f"got {type(image).__name__}"
            + (f" of shape {image.shape}" if isinstance(image, np.ndarray) else "")
        )
    width, height = image.size
    if min(width, height) < MIN_IMAGE_SIDE:
        raise ValueError(
            f"{where}: the image is {width} x {height} px; the planner needs at least {MIN_IMAGE_SIDE} px a side "
            "(one image token); pass the camera frame itself"
        )
    return image if image.mode == "RGB" else image.convert("RGB")


# ---------------------------------------------------------------------------- a row's inputs
# The ego state's keys are the scene schema's (read_vla.data.schema); the short names are the
# agents' velocities and Planner.plan's arguments, never a row's.
_NOT_ROW_KEYS = {"velocity": "ego_velocity", "acceleration": "ego_acceleration"}


@dataclass(frozen=True)
class RowInputs:
    """A row's command and ego state, as understood where the row enters the collator."""

    command: str  # canonical, one of read_vla.conventions.COMMANDS
    velocity: tuple[float, float]  # (vx, vy) m/s in the ego frame
    acceleration: tuple[float, float]  # (ax, ay) m/s^2 in the ego frame

    @property
    def command_index(self) -> int:
        """Index in NAVSIM's one-hot order (left, straight, right, unknown)."""
        return COMMANDS.index(self.command)


def _ego_pair(row: Mapping, key: str, where: str) -> tuple[float, float]:
    value = row.get(key)
    if value is None:
        raise ValueError(f"{where}: missing {key!r}")
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        array = np.empty(0)
    if array.ndim == 0:
        array = np.array([float(array), 0.0])  # a forward speed (or acceleration)
    if array.shape != (2,) or not np.isfinite(array.astype(np.float32)).all():
        raise ValueError(
            f"{where}: {key!r} must be a finite number (the forward component) or two finite numbers "
            f"(x, y), got {value!r}"
        )
    return float(array[0]), float(array[1])


def row_inputs(row: Mapping, where: str = "row") -> RowInputs:
    """Check a row's ``command``, ``ego_velocity`` and ``ego_acceleration``: the one place they are checked.

    Every row the model sees passes here (training rows, evaluation rows, the Planner's
    inference rows), so the prompt and the model never re-check them. The keys are the scene
    schema's; a number stands for a forward component ``(v, 0)``; the command may be a
    synonym (``read_vla.conventions.normalize_command``).

    Raises:
        ValueError: naming ``where`` and the key: a missing or unknown command, a missing or
            non-finite ego state, or a row that spells the ego state ``velocity`` /
            ``acceleration``.
    """
    for wrong, right in _NOT_ROW_KEYS.items():
        if wrong in row:
            raise ValueError(
                f"{where}: rows carry the ego state as {right!r} (the scene schema's key), not {wrong!r}; "
                f"rename {wrong!r} to {right!r}"
            )
    if row.get("command") is None:
        raise ValueError(f"{where}: missing 'command'")
    try:
        command = normalize_command(row["command"])
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    return RowInputs(
        command, _ego_pair(row, "ego_velocity", where), _ego_pair(row, "ego_acceleration", where)
    )


def processor_batch(processor, texts: list[str], images: list, padding_side: str) -> dict:
    """The processor's tensors for ``texts`` and their ``images``, already sized by
    ``resize_to_budget`` (the processor does not resize them again), padded on ``padding_side``."""
    return dict(
        processor(
            text=texts,
            images=images,
            padding=True,
            padding_side=padding_side,
            do_resize=False,  # already sized to multiples of the patch factor
            return_tensors="pt",
        )
    )


def resize_to_budget(image, factor: int, min_pixels: int, max_pixels: int):
    """``image`` (PIL) resized so both sides are multiples of ``factor`` (the processor's patch
    size times its merge size) and its area lies within ``[min_pixels, max_pixels]``; returned
    unchanged when it already does (``qwen_vl_utils.smart_resize`` picks the size)."""
    from PIL import Image
    from qwen_vl_utils import smart_resize

    height, width = smart_resize(
        image.height, image.width, factor=factor, min_pixels=min_pixels, max_pixels=max_pixels
    )
    if (height, width) == (image.height, image.width):
        return image
    return image.resize((width, height), Image.Resampling.BICUBIC)


class ReadVLACollator:
    """Collate scene rows (or plain inference dicts) into a READ VLA batch.

    Args:
        processor: the base model's ``Qwen3VLProcessor`` whose tokenizer already holds the
            placeholder tokens (``read_vla.conventions.add_placeholder_tokens``); a tokenizer
            without them is refused, since the model's embedding rows must match.
        num_risk_tokens: risk latents ``Nr`` in the prompt.
        num_queries: trajectory queries ``M`` in the prompt.
        grid: field grid of the targets; rasters are re-made from polygons when it differs
            from the stored 80 x 64 m grid.
        min_pixels, max_pixels: image budget in pixels (qwen-vl-utils ``smart_resize``);
            ``None`` takes the processor's own setting (``image_processor.size``).
        padding_side: ``"right"`` for training, ``"left"`` for batched inference (the last
            trajectory query then ends every row).
        with_targets: add the trajectory and the masks (training / evaluation).
        system_prompt: system turn text (``None`` leaves it out).
        rule_based_target: with targets, also ``rule_based_target`` (B, T, H, W): the
            rule-based field's grid values, the dense target of the Table-5 control
            (``ReadVLAConfig.field_weight_dense``; ``read_vla.data.field_inputs``).

    Calling it on a list of rows returns a dict of tensors: the processor's ``input_ids``,
    ``attention_mask`` (B, L), ``mm_token_type_ids`` (B, L), ``pixel_values`` (sum of patches,
    C * 2 * 16 * 16), ``image_grid_thw`` (B, 3); ``velocity``, ``acceleration`` (B, 2) and
    ``command_index`` (B,) always; with targets also ``trajectory`` (B, K, 3),
    ``non_drivable`` (B, H, W) bool and ``agent_occupancy`` (B, T, H, W) bool. The residual
    scale of the kinematic constraint is not a batch entry: the model holds it, from the
    dataset statistics it was built with.
    """

    def __init__(
        self,
        processor,
        num_risk_tokens: int,
        num_queries: int,
        grid: FieldGrid | None = None,
        min_pixels: int | None = DEFAULT_MIN_PIXELS,
        max_pixels: int | None = DEFAULT_MAX_PIXELS,
        padding_side: str = "right",
        with_targets: bool = True,
        system_prompt: str | None = DEFAULT_SYSTEM_PROMPT,
        rule_based_target: bool = False,
    ):
        self.processor = processor
        self.num_risk_tokens = num_risk_tokens
        self.num_queries = num_queries
        self.grid = grid or FieldGrid()
        self.padding_side = padding_side
        self.with_targets = with_targets
        self.system_prompt = system_prompt
        self.rule_based_target = rule_based_target
        build_messages(
            "go straight", (0.0, 0.0), (0.0, 0.0), num_risk_tokens, num_queries
        )  # checks the counts
        if padding_side not in ("left", "right"):
            raise ValueError(f"padding_side must be 'left' or 'right', got {padding_side!r}")
        image_processor = processor.image_processor
        self.merge_size = int(image_processor.merge_size)
        self.factor = int(image_processor.patch_size) * self.merge_size
        size = image_processor.size
        size = size if isinstance(size, Mapping) else vars(size)
        min_pixels = size.get("shortest_edge") if min_pixels is None else min_pixels
        max_pixels = size.get("longest_edge") if max_pixels is None else max_pixels
        if not (isinstance(min_pixels, int) and isinstance(max_pixels, int) and 0 < min_pixels <= max_pixels):
            raise ValueError(
                f"need integers 0 < min_pixels <= max_pixels, got {min_pixels!r} and {max_pixels!r}"
            )
        if max_pixels < self.factor**2:
            raise ValueError(f"max_pixels={max_pixels} is below one image token ({self.factor}^2 pixels)")
        self.min_pixels, self.max_pixels = min_pixels, max_pixels
        self.risk_token_ids, self.traj_token_ids = self._placeholder_ids(processor.tokenizer)
        self.image_token_id = processor.tokenizer.convert_tokens_to_ids(processor.image_token)
        self._special_tokens = [t for t in processor.tokenizer.get_added_vocab() if t.startswith("<")]
        if self.grid.num_slices > NUM_AGENT_SLICES - 1 or abs(self.grid.slice_dt - POSE_DT) > 1e-9:
            raise ValueError(
                f"grid has {self.grid.num_slices} slices every {self.grid.slice_dt} s, but scenes store "
                f"{NUM_AGENT_SLICES - 1} future agent boxes every {POSE_DT} s; use num_slices <= "
                f"{NUM_AGENT_SLICES - 1} and slice_dt={POSE_DT}"
            )
        default = FieldGrid()
        self._stored_grid = all(
            getattr(self.grid, name) == getattr(default, name)
            for name in ("x_min", "x_max", "y_min", "y_max", "resolution")
        )

    def _placeholder_ids(self, tokenizer) -> tuple[list[int], list[int]]:
        risk, traj = risk_tokens(self.num_risk_tokens), traj_tokens(self.num_queries)
        vocab = tokenizer.get_vocab()
        missing = [t for t in risk + traj if t not in vocab]
        if missing:
            shown = ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
            raise MissingPlaceholderTokensError(
                f"the processor's tokenizer lacks the placeholder tokens {shown}. Add them with "
                f"read_vla.conventions.add_placeholder_tokens(processor.tokenizer, {self.num_risk_tokens}, "
                f"{self.num_queries}) and resize the model's embeddings to len(tokenizer), or use the "
                "processor saved with the READ VLA checkpoint"
            )
        ids = [vocab[t] for t in risk + traj]
        encoded = tokenizer("".join(risk + traj), add_special_tokens=False)["input_ids"]
        if list(encoded) != ids:
            raise MissingPlaceholderTokensError(
                "the placeholder tokens are in the vocabulary but do not tokenise as single tokens; "
                "add them as special tokens with read_vla.conventions.add_placeholder_tokens"
            )
        return ids[: self.num_risk_tokens], ids[self.num_risk_tokens :]

    # ------------------------------------------------------------------ pieces
    def resize(self, image):
        """``image`` resized so both sides are multiples of the patch factor within the pixel budget."""
        return resize_to_budget(image, self.factor, self.min_pixels, self.max_pixels)

    def prompt_text(self, row: Mapping, where: str = "row") -> str:
        """The rendered chat prompt of one row (image placeholder not yet expanded)."""
        return self._text(row, row_inputs(row, where), where)

    def _text(self, row: Mapping, inputs: RowInputs, where: str) -> str:
        for name in ("instruction", "prompt"):
            text = row.get(name)
            if text and any(token in text for token in self._special_tokens):
                raise ValueError(f"{where}: {name!r} contains a special token of the tokenizer; remove it")
        messages = build_messages(
            command=inputs.command,
            # float32, the values the model reads as numbers
            velocity=np.asarray(inputs.velocity, dtype=np.float32),
            acceleration=np.asarray(inputs.acceleration, dtype=np.float32),
            num_risk_tokens=self.num_risk_tokens,
            num_queries=self.num_queries,
            instruction=row.get("instruction") or None,
            prompt=row.get("prompt") or None,
            system_prompt=self.system_prompt,
        )
        return render_prompt(self.processor, messages)

    def _non_drivable(self, row: Mapping, where: str) -> torch.Tensor:
        stored = row.get("non_drivable")
        stored = None if stored is None else np.asarray(stored, dtype=bool)
        if stored is not None and stored.shape != NON_DRIVABLE_SHAPE:
            raise ValueError(
                f"{where}: 'non_drivable' must have shape {NON_DRIVABLE_SHAPE}, got {stored.shape}"
            )
        if self._stored_grid:
            return (
                torch.from_numpy(stored)
                if stored is not None
                else torch.zeros(NON_DRIVABLE_SHAPE, dtype=torch.bool)
            )
        polygons = row.get("drivable_area") or []
        if len(polygons):
            return ~rasterize_polygons([np.asarray(p, dtype=np.float64) for p in polygons], self.grid)
        if stored is None or not stored.any():
            return torch.zeros(self.grid.height, self.grid.width, dtype=torch.bool)
        raise ValueError(
            f"{where}: the collator's grid differs from the stored 80 x 64 m raster and the row has no "
            "'drivable_area' polygons to re-rasterise it from; use the default FieldGrid"
        )

    def _agent_occupancy(self, row: Mapping, where: str) -> torch.Tensor:
        T = self.grid.num_slices
        agents = row.get("agents") or {}
        boxes = np.asarray(agents.get("boxes", []), dtype=np.float32)
        if boxes.size == 0:
            return torch.zeros(T, self.grid.height, self.grid.width, dtype=torch.bool)
        if boxes.ndim != 3 or boxes.shape[1:] != (NUM_AGENT_SLICES, 5):
            raise ValueError(
                f"{where}: 'agents.boxes' must have shape (A, {NUM_AGENT_SLICES}, 5), got {boxes.shape}"
            )
        valid = np.asarray(agents.get("valid", np.ones(boxes.shape[:2])), dtype=bool)
        if valid.shape != boxes.shape[:2]:
            raise ValueError(f"{where}: 'agents.valid' must have shape {boxes.shape[:2]}, got {valid.shape}")
        future = np.ascontiguousarray(boxes[:, 1 : T + 1].transpose(1, 0, 2))  # (T, A, 5): slice 0 is t = 0
        return rasterize_boxes(torch.from_numpy(future), self.grid, valid=valid[:, 1 : T + 1].T)

    # ------------------------------------------------------------------ batch
    def __call__(self, rows: Sequence[Mapping]) -> dict[str, torch.Tensor]:
        return self.collate(rows)[0]

    def collate(self, rows: Sequence[Mapping]) -> tuple[dict[str, torch.Tensor], list[RowInputs]]:
        """The batch of ``rows`` and each row's inputs as understood (``row_inputs``)."""
        if isinstance(rows, Mapping) or not len(rows):
            raise ValueError("the collator takes a non-empty list of rows")
        texts, images, inputs = [], [], []
        for index, row in enumerate(rows):
            if not isinstance(row, Mapping):
                raise ValueError(f"row {index}: expected a dict, got {type(row).__name__}")
            where = f"row {index}" + (f" (token {row['token']!r})" if row.get("token") else "")
            if row.get("image") is None:
                raise ValueError(f"{where}: missing 'image'")
            inputs.append(row_inputs(row, where))
            texts.append(self._text(row, inputs[-1], where))
            images.append(self.resize(load_image(row["image"], where)))
        batch = processor_batch(self.processor, texts, images, self.padding_side)
        self._check_tokens(batch)
        batch["velocity"] = torch.tensor([i.velocity for i in inputs], dtype=torch.float32)  # (B, 2)
        batch["acceleration"] = torch.tensor([i.acceleration for i in inputs], dtype=torch.float32)  # (B, 2)
        batch["command_index"] = torch.tensor([i.command_index for i in inputs], dtype=torch.long)  # (B,)
        if self.with_targets:
            batch.update(self._targets(rows))
        return batch, inputs

    def _targets(self, rows: Sequence[Mapping]) -> dict[str, torch.Tensor]:
        trajectories, non_drivable, occupancy = [], [], []
        for index, row in enumerate(rows):
            where = f"row {index}"
            if row.get("trajectory") is None:
                raise ValueError(f"{where}: missing 'trajectory' (needed with with_targets=True)")
            trajectory = np.asarray(row["trajectory"], dtype=np.float32)
            if trajectory.shape != TRAJECTORY_SHAPE or not np.isfinite(trajectory).all():
                raise ValueError(
                    f"{where}: 'trajectory' must be finite of shape {TRAJECTORY_SHAPE}, got shape {trajectory.shape}"
                )
            trajectories.append(trajectory)
            non_drivable.append(self._non_drivable(row, where))
            occupancy.append(self._agent_occupancy(row, where))
        targets = {
            "trajectory": torch.from_numpy(np.stack(trajectories)),  # (B, K, 3)
            "non_drivable": torch.stack(non_drivable),  # (B, H, W)
            "agent_occupancy": torch.stack(occupancy),  # (B, T, H, W)
        }
        if self.rule_based_target:  # the dense target of the rule-based control (Table 5)
            targets["rule_based_target"] = rule_based_target(rows, self.grid, targets["non_drivable"])
        return targets

    def _check_tokens(self, batch: Mapping[str, torch.Tensor]) -> None:
        """Every image keeps all its tokens and every placeholder appears exactly once."""
        ids = batch["input_ids"]
        expected = batch["image_grid_thw"].prod(dim=-1) // self.merge_size**2  # (B,)
        found = (ids == self.image_token_id).sum(dim=-1)
        if not torch.equal(found, expected):
            raise ValueError(
                f"image tokens per row {found.tolist()} differ from image_grid_thw {expected.tolist()}; "
                "the prompt must not be truncated"
            )
        placeholders = torch.tensor(self.risk_token_ids + self.traj_token_ids)
        counts = (ids[:, None, :] == placeholders[None, :, None]).sum(dim=-1)  # (B, Nr + M)
        if not (counts == 1).all():
            row = int((counts != 1).any(dim=1).nonzero()[0])
            raise ValueError(f"row {row}: every placeholder token must appear exactly once in the prompt")
