"""Does the planner follow its command? Counterfactual groups, and errors split by command and turn.

A counterfactual group is one scene (image, ego state, traffic) present once per reachable
branch of an intersection, each member with its own command and its own expert
(``group_id`` in the scene schema). Only the command tells the members apart, so

- ``command_following``: the share of group members whose plan ends closer to its own
  expert's final position than to any other member's. A planner that ignores the command
  plans the same for every member and succeeds for one member per group: its expected share
  is ``command_following_chance`` = the mean of ``1 / group size`` over members.

Beside it, ``CommandScorer`` splits ADE and FDE by command (``ade_turn_left``, ...) and by
whether the expert turns (heading change above ``TURN_HEADING_THRESHOLD``: ``ade_turning``)
or not (``ade_straight``); a scene outside a subset is NaN there, so ``evaluate`` averages
each over its own scenes and reports how many. ``fde_lateral`` (and ``fde_lateral_turning``)
is the final position's error across the expert's final heading: how far beside the road the
plan ends, whatever its progress along it.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from read_vla.conventions import COMMANDS

from .sensitivity import TURN_HEADING_THRESHOLD, turning_mask


def group_members(groups: Sequence[str]) -> list[list[int]]:
    """Indices of every counterfactual group with at least two members (``""`` = no group)."""
    members: dict[str, list[int]] = defaultdict(list)
    for index, group in enumerate(groups):
        if group:
            members[str(group)].append(index)
    return [indices for indices in members.values() if len(indices) >= 2]


def command_following_per_scene(plans: np.ndarray, experts: np.ndarray, groups: Sequence[str]) -> np.ndarray:
    """``(N,)``: 1 where the plan ends closest to its own expert within its group, 0 where
    another member's expert is closer, NaN outside groups. Ties go against the plan.

    Args:
        plans: ``(N, K, 3)`` planned poses.
        experts: ``(N, K, 3)`` expert poses.
        groups: ``(N,)`` group ids.
    """
    plans = np.asarray(plans, dtype=np.float64)
    experts = np.asarray(experts, dtype=np.float64)
    if plans.shape != experts.shape or len(groups) != len(plans):
        raise ValueError(
            f"plans {plans.shape}, experts {experts.shape} and {len(groups)} group ids must describe the same scenes"
        )
    out = np.full(len(plans), np.nan)
    for indices in group_members(groups):
        ends = experts[indices, -1, :2]  # (G, 2)
        for position, index in enumerate(indices):
            distance = np.linalg.norm(ends - plans[index, -1, :2], axis=-1)  # (G,)
            others = np.delete(distance, position)
            out[index] = float(distance[position] < others.min())
    return out


def command_following(plans: np.ndarray, experts: np.ndarray, groups: Sequence[str]) -> dict:
    """The share of group members whose plan ends closest to its own branch's expert.

    Returns:
        ``{"command_following", "command_following_chance", "num_groups", "num_members"}``
        (NaN shares when there is no group).
    """
    per_scene = command_following_per_scene(plans, experts, groups)
    members = group_members(groups)
    judged = ~np.isnan(per_scene)
    sizes = [len(m) for m in members]
    return {
        "command_following": float(per_scene[judged].mean()) if judged.any() else float("nan"),
        "command_following_chance": float(np.mean([1.0 / n for n in sizes for _ in range(n)]))
        if sizes
        else float("nan"),
        "num_groups": len(members),
        "num_members": int(sum(sizes)),
    }


def command_key(command: str) -> str:
    """``"turn left"`` -> ``"turn_left"``: the suffix of the per-command metric names."""
    return command.replace(" ", "_")


@dataclass
class CommandScorer:
    """Per-scene errors split by command and by turning, and command following (a ``Scorer``)."""

    threshold: float = TURN_HEADING_THRESHOLD  # radians of expert heading change that make a turn
    name: str = "command"

    def __call__(self, trajectories: np.ndarray, scenes) -> dict[str, np.ndarray]:
        plans = np.asarray(trajectories, dtype=np.float64)
        experts = np.stack([s.trajectory for s in scenes]).astype(np.float64)
        distance = np.linalg.norm(plans[..., :2] - experts[..., :2], axis=-1)  # (N, K)
        ade, fde = distance.mean(axis=1), distance[:, -1]
        heading = experts[:, -1, 2]
        offset = plans[:, -1, :2] - experts[:, -1, :2]
        lateral = np.abs(-np.sin(heading) * offset[:, 0] + np.cos(heading) * offset[:, 1])
        turning = turning_mask(experts, self.threshold)
        out_lateral = {"fde_lateral": lateral, "fde_lateral_turning": np.where(turning, lateral, np.nan)}
        commands = np.array([s.command for s in scenes])
        out: dict[str, np.ndarray] = dict(out_lateral)
        for name, subset in (("turning", turning), ("straight", ~turning)):
            out[f"ade_{name}"] = np.where(subset, ade, np.nan)
            out[f"fde_{name}"] = np.where(subset, fde, np.nan)
        for command in COMMANDS:
            subset = commands == command
            if subset.any():
                out[f"ade_{command_key(command)}"] = np.where(subset, ade, np.nan)
                out[f"fde_{command_key(command)}"] = np.where(subset, fde, np.nan)
        groups = [getattr(s, "group_id", "") for s in scenes]
        if group_members(groups):
            out["command_following"] = command_following_per_scene(plans, experts, groups)
        return out
