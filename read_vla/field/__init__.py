"""The risk field: grid, Gaussian field, the five constraints, targets and the rule-based field.

Pure tensor math: nothing here holds ``nn.Module`` state or parses configuration, and
nothing here imports the rest of the project but the leaves ``conventions`` and ``geometry``.
"""

from .fused import compiled_sampling
from .gaussian import GaussianRiskField, truncation_radius
from .grid import FieldGrid
from .losses import (
    FieldLossWeights,
    FieldTargets,
    agent_loss,
    dense_target_loss,
    expert_path_loss,
    field_loss,
    interior_mask,
    kinematic_residual_loss,
    non_drivable_loss,
    sparsity_loss,
    turn_weights,
)
from .reference import dense_field
from .rule_based import RuleBasedFieldConfig, rule_based_field, rule_based_parameters, rule_based_values
from .targets import (
    constant_velocity_rollout,
    kinematic_residuals,
    points_in_boxes,
    points_in_polygon,
    rasterize_boxes,
    rasterize_polygons,
    residual_scales,
)

__all__ = [
    "FieldGrid",
    "FieldLossWeights",
    "FieldTargets",
    "GaussianRiskField",
    "agent_loss",
    "compiled_sampling",
    "dense_target_loss",
    "constant_velocity_rollout",
    "dense_field",
    "expert_path_loss",
    "field_loss",
    "interior_mask",
    "kinematic_residual_loss",
    "kinematic_residuals",
    "non_drivable_loss",
    "points_in_boxes",
    "points_in_polygon",
    "rasterize_boxes",
    "rasterize_polygons",
    "residual_scales",
    "RuleBasedFieldConfig",
    "rule_based_field",
    "rule_based_parameters",
    "rule_based_values",
    "sparsity_loss",
    "truncation_radius",
    "turn_weights",
]
