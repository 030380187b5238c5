"""Configuration of the reinforcement stage (stage 3, ``recipes/train_rl.py``).

``RLTrainingConfig`` is the READ stage's ``TrainingConfig`` with an ``rl`` section; its
``model.base`` names the stage-2 planner checkpoint to start from (a folder
``ReadVLAForPlanning.save_pretrained`` wrote), and the optimiser, schedule, training length,
checkpoint, evaluation and logging sections are read, overridden (``--set``), validated,
printed and saved as the READ stage's are (``load_config(path, overrides, schema=RLTrainingConfig)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from read_vla.conventions import PDM_V1_SUBSCORES, PDM_V2_SUBSCORES

from .config import TrainingConfig, _require

REWARDS = ("pdms", "epdms", "weighted")
V1_SUBSCORES = PDM_V1_SUBSCORES
V2_SUBSCORES = tuple(
    k for k in PDM_V2_SUBSCORES if k != "two_frame_extended_comfort"
)  # a group has no previous frame


@dataclass
class RLConfig:
    """Group-relative policy optimisation on the PDM score (``read_vla.training.rl``)."""

    group_size: int = 8  # G: trajectories sampled per scene
    sigma_xy: float = 0.5  # m: the policy's standard deviation of every pose's x and y
    sigma_heading: float = 0.05  # rad: and of its heading
    sample_proposal: bool = True  # draw the proposal from the score head (False: the best one)
    increments: bool = False  # the noise is a random walk along the poses (smooth samples), not per pose
    train: str = "all"  # all: what the stage-2 checkpoint trains; head: the trajectory head alone
    reward: str = "pdms"  # pdms (v1 score), epdms (v2 score) or weighted (reward_weights over sub-scores)
    reward_weights: dict = field(default_factory=dict)  # weighted only: sub-score -> weight
    risk_weight: float = 0.0  # subtract this times the sample's mean risk on the model's field
    clip: float = 0.2  # the ratio's clip range [1 - clip, 1 + clip]
    updates_per_batch: int = (
        2  # optimiser steps on each batch of samples (the ratio leaves 1 after the first)
    )
    kl_weight: float = 0.05  # KL to the frozen stage-2 policy (0: no reference copy kept)
    bc_weight: float = 0.0  # the expert's L1 on the deterministic plan, an anchor without a reference
    score_num_proc: int = 1  # processes scoring the groups (1: in the training process)

    def __post_init__(self) -> None:
        _require(
            self.group_size >= 2,
            "rl.group_size",
            f"must be at least 2 (advantages are relative to the group), got {self.group_size}",
        )
        for name in ("sigma_xy", "sigma_heading"):
            value = getattr(self, name)
            _require(value > 0, f"rl.{name}", f"must be positive, got {value}")
        _require(
            self.reward in REWARDS, "rl.reward", f"must be one of {', '.join(REWARDS)}, got {self.reward!r}"
        )
        if self.reward == "weighted":
            _require(
                bool(self.reward_weights),
                "rl.reward_weights",
                "must name at least one sub-score for reward: weighted",
            )
            known = set(V1_SUBSCORES) | set(V2_SUBSCORES)
            for name, weight in self.reward_weights.items():
                _require(
                    name in known,
                    "rl.reward_weights",
                    f"has unknown sub-score {name!r}; known: {', '.join(sorted(known))}",
                )
                _require(
                    isinstance(weight, (int, float)) and not isinstance(weight, bool),
                    "rl.reward_weights",
                    f"weight of {name} must be a number, got {weight!r}",
                )
        elif self.reward_weights:
            _require(
                False, "rl.reward_weights", f"is only read with reward: weighted (reward is {self.reward!r})"
            )
        _require(self.risk_weight >= 0, "rl.risk_weight", f"must be >= 0, got {self.risk_weight}")
        _require(0 < self.clip < 1, "rl.clip", f"must lie in (0, 1), got {self.clip}")
        _require(
            self.updates_per_batch >= 1, "rl.updates_per_batch", f"must be >= 1, got {self.updates_per_batch}"
        )
        _require(self.kl_weight >= 0, "rl.kl_weight", f"must be >= 0, got {self.kl_weight}")
        _require(self.bc_weight >= 0, "rl.bc_weight", f"must be >= 0, got {self.bc_weight}")
        _require(self.train in ("all", "head"), "rl.train", f"must be all or head, got {self.train!r}")
        _require(self.score_num_proc >= 1, "rl.score_num_proc", f"must be >= 1, got {self.score_num_proc}")

    @property
    def version(self) -> str:
        """The PDM version the reward is scored with (``weighted`` reads v2's sub-scores when it names one)."""
        if self.reward == "epdms":
            return "v2"
        if self.reward == "weighted" and set(self.reward_weights) - set(V1_SUBSCORES):
            return "v2"
        return "v1"

    def reward_of(self, subscores: dict) -> float:
        """The reward of one trajectory from its PDM result (``score`` and every sub-score)."""
        if self.reward in ("pdms", "epdms"):
            return float(subscores["score"])
        return float(sum(weight * subscores[name] for name, weight in self.reward_weights.items()))


@dataclass
class RLTrainingConfig(TrainingConfig):
    """Everything one reinforcement run needs; ``model.base`` is the stage-2 planner to start from."""

    preset: str = "rl"  # name of the preset (default output folder outputs/<preset>)
    rl: RLConfig = field(default_factory=RLConfig)
