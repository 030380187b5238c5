"""Does the planner read its inputs? Plans with another scene's image, and with flipped commands.

A planner that reads its image plans worse when it is shown another scene's image with the
same ego state and command; one that reads its command moves its final pose when "turn left"
becomes "turn right". ADE alone hides a planner that does neither (it can still beat the
kinematic baselines from the ego state alone).

The planner is a callable, so this module never sees a model:

- ``plan_with_images(scene_indices, image_indices) -> (N, K, 3)``: plans for the scenes,
  each shown the image of ``image_indices[n]`` (its own when equal);
- ``plan_with_commands(scene_indices, commands) -> (N, K, 3)``: plans for the scenes with
  the given command strings in place of their own.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .metrics import average_displacement_error, final_displacement_error

# Expert heading change (radians, over the horizon) above which a scene counts as turning.
TURN_HEADING_THRESHOLD = 0.3

PlanWithImages = Callable[[Sequence[int], Sequence[int]], np.ndarray]
PlanWithCommands = Callable[[Sequence[int], Sequence[str]], np.ndarray]


def turning_mask(experts: np.ndarray, threshold: float = TURN_HEADING_THRESHOLD) -> np.ndarray:
    """``(N,)`` bool: the expert's final heading differs from the current one by more than ``threshold``."""
    experts = np.asarray(experts, dtype=np.float64)
    return np.abs(experts[:, -1, 2]) > threshold


def shuffled_image_indices(num_scenes: int, groups: Sequence[str] | None = None, seed: int = 0) -> np.ndarray:
    """For every scene, the index of another scene whose image it is shown (never its own image).

    Members of a counterfactual group share one image, so a scene is never paired with a
    member of its own group (``groups[n]``; ``""`` = no group). Drawn uniformly among the
    allowed scenes, independently per scene.

    Raises:
        ValueError: when there are fewer than two distinct images.
    """
    keys = np.array([f"#{n}" if not groups or not groups[n] else f"g{groups[n]}" for n in range(num_scenes)])
    if len(set(keys.tolist())) < 2:
        raise ValueError("shuffling images needs scenes with at least two distinct images")
    rng = np.random.default_rng(seed)
    out = np.empty(num_scenes, dtype=np.int64)
    for n in range(num_scenes):
        allowed = np.flatnonzero(keys != keys[n])
        out[n] = allowed[rng.integers(len(allowed))]
    return out


def _errors(plans: np.ndarray, experts: np.ndarray) -> tuple[float, float]:
    import torch

    plans_t = torch.as_tensor(np.asarray(plans, dtype=np.float64))
    experts_t = torch.as_tensor(np.asarray(experts, dtype=np.float64))
    ade = float(average_displacement_error(plans_t, experts_t).mean())
    fde = float(final_displacement_error(plans_t, experts_t).mean())
    return ade, fde


def image_sensitivity(
    plan_with_images: PlanWithImages,
    experts: np.ndarray,
    groups: Sequence[str] | None = None,
    seed: int = 0,
) -> dict:
    """ADE/FDE with each scene's own image against another scene's (same ego state and command).

    Args:
        plan_with_images: see the module docstring.
        experts: ``(N, K, 3)`` expert poses of scenes ``0 .. N-1``.
        groups: counterfactual group ids (scenes of a group share an image), or ``None``.
        seed: seed of the shuffle.

    Returns:
        ``{"num_scenes", "ade_own_image", "fde_own_image", "ade_shuffled_image",
        "fde_shuffled_image", "ade_ratio"}``; ``ade_ratio`` = shuffled / own (1 = the image
        does not matter). The shuffled entries are NaN when the scenes hold fewer than two
        distinct images.
    """
    experts = np.asarray(experts, dtype=np.float64)
    N = len(experts)
    indices = list(range(N))
    own = np.asarray(plan_with_images(indices, indices))
    ade_own, fde_own = _errors(own, experts)
    try:
        shuffled = shuffled_image_indices(N, groups, seed)
    except ValueError:
        nan = float("nan")
        return {
            "num_scenes": N,
            "ade_own_image": ade_own,
            "fde_own_image": fde_own,
            "ade_shuffled_image": nan,
            "fde_shuffled_image": nan,
            "ade_ratio": nan,
        }
    other = np.asarray(plan_with_images(indices, shuffled.tolist()))
    ade_other, fde_other = _errors(other, experts)
    return {
        "num_scenes": N,
        "ade_own_image": ade_own,
        "fde_own_image": fde_own,
        "ade_shuffled_image": ade_other,
        "fde_shuffled_image": fde_other,
        "ade_ratio": ade_other / ade_own if ade_own > 0 else float("nan"),
    }


def command_flip(
    plan_with_commands: PlanWithCommands,
    experts: np.ndarray,
    threshold: float = TURN_HEADING_THRESHOLD,
) -> dict:
    """How far "turn left" and "turn right" move the final pose, on all and on turning scenes.

    Args:
        plan_with_commands: see the module docstring.
        experts: ``(N, K, 3)`` expert poses (they decide which scenes turn).
        threshold: heading change of a turning scene (radians).

    Returns:
        ``{"num_scenes", "num_turning", "final_gap", "final_gap_turning",
        "lateral_gap_turning"}``: mean distance between the two plans' final ``(x, y)``, and
        the mean of ``y_left - y_right`` on turning scenes (positive: "left" ends to the left).
    """
    experts = np.asarray(experts, dtype=np.float64)
    N = len(experts)
    indices = list(range(N))
    left = np.asarray(plan_with_commands(indices, ["turn left"] * N), dtype=np.float64)
    right = np.asarray(plan_with_commands(indices, ["turn right"] * N), dtype=np.float64)
    gap = np.linalg.norm(left[:, -1, :2] - right[:, -1, :2], axis=-1)  # (N,)
    lateral = left[:, -1, 1] - right[:, -1, 1]
    turning = turning_mask(experts, threshold)
    return {
        "num_scenes": N,
        "num_turning": int(turning.sum()),
        "final_gap": float(gap.mean()),
        "final_gap_turning": float(gap[turning].mean()) if turning.any() else float("nan"),
        "lateral_gap_turning": float(lateral[turning].mean()) if turning.any() else float("nan"),
    }


def state_spread(states: np.ndarray) -> float:
    """Across-scene spread of hidden states ``(N, ...)``: mean distance from their mean / mean norm.

    Near 0 when every scene yields the same states (the states carry nothing of the scene).
    """
    states = np.asarray(states, dtype=np.float64).reshape(len(states), -1)
    norm = np.linalg.norm(states, axis=1).mean()
    if len(states) < 2 or norm == 0:
        return float("nan")
    return float(np.linalg.norm(states - states.mean(axis=0), axis=1).mean() / norm)
