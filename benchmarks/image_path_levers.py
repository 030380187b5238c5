"""``bench_image_path.py --levers``: the tiny preset's planner and the changes tried on it.

Each lever is a change of the tiny base or of the planner (``LEVERS``); ``lever_planner``
builds a fresh planner with it, which ``bench_image_path.run_levers`` trains and scores.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

PRESET = {  # the tiny preset's planner (recipes/configs/tiny.yaml, model.config)
    "num_risk_tokens": 80,
    "risk_grid": [10, 8],
    "decoder_channels": [32, 32, 16, 8],
    "num_queries": 1,
    "head_hidden_size": 128,
    "head_uses_ego_state": True,
    "predict_residual": True,
    "field_weight_ndr": 10.0,
    "field_weight_reg": 10.0,
    "beta_field": 0.5,
    "llm_training": "full",
    "train_vision": True,
}


# ---------------------------------------------------------------------------- levers
DECODER_READING = {"decoder_standardize_tokens": True, "decoder_cell_projection": True}
LEVERS = {  # name -> (what it changes, tiny-base shape, planner config, image budget, init)
    "preset": ("the tiny preset", {}, {}, None, None),
    "init": ("weights drawn at 1 / sqrt(width) instead of Qwen's 0.02", {}, {}, None, "width"),
    "risk20": (
        "20 risk tokens of 16 m (5 x 4) instead of 80 of 8 m",
        {},
        {"num_risk_tokens": 20, "risk_grid": [5, 4], "decoder_channels": [64, 32, 32, 16, 8]},
        None,
        None,
    ),
    "tokens128": ("143 image tokens (data.min_pixels=131072) instead of 30", {}, {}, 131072, None),
    "head64": (
        "a head width of 64 instead of 16 (the QK-norm logit cap 8 instead of 4)",
        {"head_dim": 64, "mrope_section": (8, 12, 12)},
        {},
        None,
        None,
    ),
    "risk_code": (
        "risk-token rows started from a 2-D sinusoidal code of their cell instead of independent noise",
        {},
        {},
        None,
        "risk_code",
    ),
    "risk_code_positions": (
        "both: risk rows from their cell's code and the vision position table 25x larger",
        {},
        {},
        None,
        "risk_code+positions",
    ),
    "decoder_reading": (
        "the decoder reads H_r standardised per token and feature, each cell by its own projection",
        {},
        DECODER_READING,
        None,
        None,
    ),
    "head_reading": (
        "that, and the action head reads its query states standardised too",
        {},
        {
            "decoder_standardize_tokens": True,
            "decoder_cell_projection": True,
            "head_standardize_states": True,
        },
        None,
        None,
    ),
    "image_view": (
        "each cell also reads the LM image states through its own learned view (decoder_image_view)",
        {},
        {"decoder_image_view": True},
        None,
        None,
    ),
    "image_view_cells": (
        "that, and the head reads the decoder's coarse map (head_reads_cells)",
        {},
        {"decoder_image_view": True, "head_reads_cells": True},
        None,
        None,
    ),
    "image_view_cell_projection": (
        "the image view, and each cell's own projection after it (decoder_cell_projection)",
        {},
        {"decoder_image_view": True, "decoder_cell_projection": True},
        None,
        None,
    ),
    "image_view_cell_projection_no_agent": (
        "that, without the agent constraint",
        {},
        {"decoder_image_view": True, "decoder_cell_projection": True, "field_weight_agent": 0.0},
        None,
        None,
    ),
    "image_view_tokens128": (
        "the image view with 143 image tokens (data.min_pixels=131072)",
        {},
        {"decoder_image_view": True, "decoder_cell_projection": True},
        131072,
        None,
    ),
    "frozen": (
        "the backbone frozen (only the placeholder rows, the decoder and the head train)",
        {},
        {"llm_training": "frozen", "train_vision": False},
        None,
        None,
    ),
    "frozen_decoder_reading": (
        "the backbone frozen, the decoder reading H_r standardised and by cell",
        {},
        {"llm_training": "frozen", "train_vision": False, **DECODER_READING},
        None,
        None,
    ),
    "frozen_decoder_reading_no_agent": (
        "that, without the agent constraint",
        {},
        {"llm_training": "frozen", "train_vision": False, "field_weight_agent": 0.0, **DECODER_READING},
        None,
        None,
    ),
    "frozen_decoder_reading_ndr_only": (
        "that, and without the expert-path and kinematic constraints (non-drivable and sparsity only)",
        {},
        {
            "llm_training": "frozen",
            "train_vision": False,
            "field_weight_agent": 0.0,
            "field_weight_gt": 0.0,
            "field_weight_res": 0.0,
            **DECODER_READING,
        },
        None,
        None,
    ),
    "stage1": (
        "the stage-1 (driving QA) model of --stage1-base as the base, instead of the random tiny base",
        {},
        {},
        None,
        None,
    ),
    "positions": (
        "the vision tower's position table 25x larger, on the scale of the patch features",
        {},
        {},
        None,
        "positions",
    ),
}


def set_risk_rows_to_cell_code(planner) -> None:
    """Overwrite the risk tokens' embedding rows with a 2-D sinusoidal code of their cells.

    Token ``n`` sits at cell ``(n // w, n % w)`` of the risk grid; its row becomes the
    embedding table's mean plus its per-dimension spread times a code of that cell (sines and
    cosines of both coordinates at geometric frequencies, scaled to unit variance), so that
    neighbouring cells start with similar queries.
    """
    h, w = planner.config.risk_grid
    weight = planner.backbone.get_input_embeddings().weight
    d = weight.shape[1]
    ids = planner.risk_token_ids
    with torch.no_grad():
        others = torch.ones(weight.shape[0], dtype=torch.bool)
        others[planner.risk_token_ids] = False
        others[planner.traj_token_ids] = False
        mean, spread = weight[others].mean(0), weight[others].std(0)
        rows = torch.arange(h * w) // w
        cols = torch.arange(h * w) % w
        frequencies = torch.logspace(0, -2, -(-d // 4))  # cycles per cell, 1 down to 0.01
        code = torch.cat(
            [
                f(math.pi * frequencies * c[:, None])
                for c in (rows.float(), cols.float())
                for f in (torch.sin, torch.cos)
            ],
            dim=1,
        )  # (Nr, d)
        code = (code - code.mean(0)) / (code.std(0) + 1e-6)
        weight[ids] = (mean + spread * code[:, :d]).to(weight.dtype)


def lever_planner(name: str, folder: Path, stage1_base: str | None = None):
    """A fresh planner for lever ``name``, on a tiny base of its own written to ``folder``
    (lever ``stage1``: on the stage-1 model ``stage1_base``)."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    from read_vla.model import ReadVLAConfig, ReadVLAForPlanning
    from read_vla.testing import TinyQwen3VLShape, make_tiny_base

    _, shape, config, min_pixels, init = LEVERS[name]
    if name == "stage1":
        if not stage1_base or not (Path(stage1_base) / "config.json").is_file():
            raise SystemExit(
                f"bench_image_path.py: lever stage1 needs a stage-1 model, {stage1_base!r} has none; make one "
                "with `accelerate launch recipes/train_qa.py --set data.synthetic.image=bev --set "
                "data.path=outputs/data/driving_qa_bev --set data.scenes=outputs/data/synthetic_qa_bev "
                "--output-dir outputs/qa_tiny_bev` or pass --stage1-base"
            )
        return ReadVLAForPlanning.from_base(stage1_base, ReadVLAConfig(**{**PRESET, **config}))
    make_tiny_base(folder, shape=TinyQwen3VLShape(**shape), overwrite=True)
    inits = set(init.split("+")) if init else set()
    if inits & {"width", "positions"}:
        if "width" in inits:  # the same base drawn again at 1 / sqrt(width)
            model_config = Qwen3VLConfig.from_pretrained(folder)
            text, vision = model_config.text_config, model_config.vision_config
            text.initializer_range = text.hidden_size**-0.5
            vision.initializer_range = vision.hidden_size**-0.5
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                model = Qwen3VLForConditionalGeneration(model_config)
        else:
            model = Qwen3VLForConditionalGeneration.from_pretrained(folder)
        if "positions" in inits:
            with torch.no_grad():
                model.model.visual.pos_embed.weight.mul_(25.0)
        model.save_pretrained(folder)
    planner = ReadVLAForPlanning.from_base(folder, ReadVLAConfig(**{**PRESET, **config}))
    if "risk_code" in inits:
        set_risk_rows_to_cell_code(planner)
    if min_pixels is not None:  # as the training recipe's data.min_pixels does
        size = planner.processor.image_processor.size
        planner.processor.image_processor.size = {
            "shortest_edge": min_pixels,
            "longest_edge": size["longest_edge"],
        }
    return planner
