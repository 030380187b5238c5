"""Scoring plans: open-loop metrics, cheap baselines, NAVSIM's PDM score, and the one entry point
``evaluate_checkpoint`` (plan a split with a model and the baselines) -> ``ScoreReport`` ->
``eval_results.json``."""

from .baselines import BASELINES, constant_acceleration, constant_velocity
from .command_following import CommandScorer, command_following, command_following_per_scene
from .evaluate import (
    EvalScene,
    OpenLoopScorer,
    PDMScorer,
    Scorer,
    baseline_trajectories,
    format_table,
    scene_from_row,
    scenes_from_dataset,
    write_eval_results,
)
from .field_quality import auroc, field_quality, scene_blind_reference
from .metrics import (
    NAVSIM_EGO,
    EgoShape,
    average_displacement_error,
    box_corners,
    boxes_overlap,
    collides,
    collision_steps,
    displacement_errors,
    ego_boxes,
    ego_corners,
    final_displacement_error,
    offroad_polygons,
    offroad_raster,
)
from .model_rows import PlanningModel
from .pdm import ScoreTable, score_dataset, score_scene
from .report import PlannerRun, ScoreReport, score_planners
from .run import RowShard, evaluate_checkpoint
from .sensitivity import command_flip, image_sensitivity, shuffled_image_indices, state_spread, turning_mask

__all__ = [
    "BASELINES",
    "CommandScorer",
    "NAVSIM_EGO",
    "EgoShape",
    "EvalScene",
    "OpenLoopScorer",
    "PDMScorer",
    "PlannerRun",
    "PlanningModel",
    "RowShard",
    "ScoreReport",
    "ScoreTable",
    "Scorer",
    "average_displacement_error",
    "baseline_trajectories",
    "box_corners",
    "auroc",
    "boxes_overlap",
    "collides",
    "collision_steps",
    "command_flip",
    "command_following",
    "command_following_per_scene",
    "constant_acceleration",
    "constant_velocity",
    "displacement_errors",
    "ego_boxes",
    "ego_corners",
    "evaluate_checkpoint",
    "field_quality",
    "final_displacement_error",
    "format_table",
    "image_sensitivity",
    "offroad_polygons",
    "offroad_raster",
    "scene_blind_reference",
    "scene_from_row",
    "scenes_from_dataset",
    "score_dataset",
    "score_planners",
    "score_scene",
    "shuffled_image_indices",
    "state_spread",
    "turning_mask",
    "write_eval_results",
]
