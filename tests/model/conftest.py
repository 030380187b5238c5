"""Shared fixtures of the model tests: a tiny random Qwen3-VL base and batches built offline."""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from read_vla.data.collator import ReadVLACollator
from read_vla.model import ReadVLAConfig

# A small field grid (20 x 16 m) keeps the field losses cheap in tests that step many times.
SMALL_GRID = {"x_min": 0.0, "x_max": 20.0, "y_min": -8.0, "y_max": 8.0}


def tiny_config(**overrides) -> ReadVLAConfig:
    """Planner settings sized for the tiny backbone (NAVSIM grid unless overridden)."""
    settings = {
        "head_hidden_size": 32,
        "decoder_channels": [32, 16, 16, 8],
        "lora_rank": 4,
        "lora_alpha": 8.0,
        "lora_dropout": 0.0,
    }
    settings.update(overrides)
    return ReadVLAConfig(**settings)


def small_config(**overrides) -> ReadVLAConfig:
    """A 5 x 4 risk grid decoded onto a 20 x 16 field: fast enough to train for hundreds of steps."""
    settings = {
        "risk_grid": [5, 4],
        "num_risk_tokens": 20,
        "field_grid": dict(SMALL_GRID),
        "decoder_channels": [16, 8, 8],
    }
    settings.update(overrides)
    return tiny_config(**settings)


def random_image(seed: int, size=(128, 96)) -> Image.Image:
    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))


def make_batch(
    processor,
    config: ReadVLAConfig,
    batch_size: int = 2,
    seed: int = 0,
    targets: bool = True,
    image_seed=None,
):
    """A batch from the project's collator (left padding), plus hand-made targets.

    ``image_seed`` changes only the pictures (same size, so the same token ids). Odd rows
    carry an instruction, so prompt lengths differ and padding is exercised.
    """
    image_seed = seed if image_seed is None else image_seed
    rng = np.random.default_rng(seed)
    commands = ["turn left", "go straight", "turn right", "unknown"]
    rows = []
    for b in range(batch_size):
        rows.append(
            {
                "image": random_image(image_seed * 100 + b),
                "command": commands[(seed + b) % len(commands)],
                "ego_velocity": [float(rng.uniform(2.0, 10.0)), 0.0],
                "ego_acceleration": [float(rng.uniform(-1.0, 1.0)), 0.0],
                "instruction": "Yield to pedestrians crossing the road." if b % 2 else None,
            }
        )
    collator = ReadVLACollator(
        processor,
        config.num_risk_tokens,
        config.num_queries,
        grid=config.grid,
        min_pixels=4 * 32 * 32,
        padding_side="left",
        with_targets=False,
    )
    batch = collator(rows)
    if targets:
        grid = config.grid
        K = config.num_poses
        t = torch.tensor(config.pose_times)
        curvature = torch.tensor(rng.uniform(-0.05, 0.05, batch_size), dtype=torch.float32)
        braking = torch.tensor(rng.uniform(0.5, 1.5, batch_size), dtype=torch.float32)
        # Braking and a gentle curve: the expert departs from the constant-velocity rollout.
        x = (batch["velocity"][:, :1] * t - 0.5 * braking[:, None] * t**2).clamp_min(0.0)  # (B, K)
        y = 0.5 * curvature[:, None] * x**2
        heading = torch.atan(curvature[:, None] * x)
        batch["trajectory"] = torch.stack([x, y, heading], dim=-1)
        non_drivable = torch.zeros(batch_size, grid.height, grid.width, dtype=torch.bool)
        non_drivable[:, :, :3] = True
        non_drivable[:, :, -3:] = True
        agents = torch.zeros(batch_size, K, grid.height, grid.width, dtype=torch.bool)
        agents[:, :, 10:13, 4:6] = True
        batch["non_drivable"] = non_drivable
        batch["agent_occupancy"] = agents
    return batch
