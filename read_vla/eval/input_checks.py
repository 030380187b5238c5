"""Does a trained planner read its inputs? Its image and command, and what its field marks.

Run over held-out rows after training (``recipes/train_vla.py`` writes the result into
``eval_results.json``): the ADE with each scene's own image against another scene's
(``eval.sensitivity``), the left/right command flip and command following, the spread of the
risk states across scenes, and the field's AUROCs on non-drivable cells and agents beside the
scene-blind reference (``eval.field_quality``). The model is only called: this module imports
nothing of ``read_vla.model`` (``model_rows`` runs it).
"""

from __future__ import annotations

import numpy as np

from read_vla.eval.field_quality import field_quality, scene_blind_reference
from read_vla.eval.model_rows import as_planning_model, forward_rows
from read_vla.eval.sensitivity import command_flip, image_sensitivity, state_spread


def input_checks(planner, rows: list[dict], *, batch_size: int, border: int, seed: int) -> dict:
    """Does the model read its inputs? Image and command sensitivity, and the field's quality.

    Args:
        planner: a ``PlanningModel`` (or a ``read_vla.planner.Planner``) whose collator adds
            the field's targets (``with_targets``): ``model_rows.forward_rows``.
        rows: the scenes, with their counterfactual groups (``group_id``) where they have them.
        batch_size: scenes per forward pass.
        border: cells at the grid's border left out of the field's AUROCs.
        seed: the image shuffle's seed.

    Returns:
        ``{"sensitivity": {"model": ...}, "field": {"model": ..., "scene_blind_reference": ...}}``
        (no ``field`` for a model without one).
    """
    planner = as_planning_model(planner)
    experts = np.stack([np.asarray(row["trajectory"], dtype=np.float64) for row in rows])
    groups = [row.get("group_id") or "" for row in rows]
    size = batch_size
    own, values, states, non_drivable, agents = forward_rows(planner, rows, size, with_field=True)

    def plan_with_images(scene_indices, image_indices):
        if list(scene_indices) == list(image_indices):
            return own[list(scene_indices)]
        swapped = [dict(rows[i], image=rows[j]["image"]) for i, j in zip(scene_indices, image_indices)]
        return forward_rows(planner, swapped, size)

    def plan_with_commands(scene_indices, commands):
        changed = [dict(rows[i], command=c) for i, c in zip(scene_indices, commands)]
        return forward_rows(planner, changed, size)

    results = {
        "sensitivity": {
            "model": {
                **image_sensitivity(plan_with_images, experts, groups, seed=seed),
                **command_flip(plan_with_commands, experts),
                "risk_state_spread": state_spread(states),
            }
        },
    }
    if values is not None:  # beta_field = 0: the model has no field to judge
        results["field"] = {
            "model": field_quality(values, non_drivable, agents, border),
            "scene_blind_reference": scene_blind_reference(non_drivable, agents, border),
        }
    return results


def _figure(value, form: str, unit: str = "", missing: str = "n/a") -> str:
    """``value`` formatted, or ``missing`` where the rows hold nothing to measure (NaN)."""
    if value is None or not np.isfinite(value):
        return missing
    return f"{value:{form}}{unit}"


def format_input_checks(results: dict) -> str:
    """The input checks and the split errors as a few readable lines (n/a where the rows hold
    nothing to measure: no counterfactual groups, no turning scenes, no agents)."""
    sensitivity = results["sensitivity"]["model"]
    model, velocity = results["planners"]["model"], results["planners"].get("constant_velocity", {})
    lines = [
        f"image: ADE {sensitivity['ade_own_image']:.3f} m own, {sensitivity['ade_shuffled_image']:.3f} m "
        f"shuffled ({sensitivity['ade_ratio']:.2f}x); risk-state spread {sensitivity['risk_state_spread']:.3f}",
    ]
    command = f"command: left/right final-pose gap {sensitivity['final_gap']:.2f} m"
    if sensitivity["num_turning"]:
        command += (
            f", on {sensitivity['num_turning']} turning scenes {sensitivity['final_gap_turning']:.2f} m"
        )
    following = model.get("command_following", float("nan"))
    if np.isfinite(following):
        blind = _figure(velocity.get("command_following"), ".3f")
        command += f"; following {following:.3f} (a command-blind plan: {blind})"
    else:
        command += "; following n/a (no counterfactual groups in these rows)"
    lines.append(command)
    if sensitivity["num_turning"]:
        lines.append(
            f"turning scenes: ADE {_figure(model.get('ade_turning'), '.3f', ' m')}, constant velocity "
            f"{_figure(velocity.get('ade_turning'), '.3f', ' m')}; final lateral error "
            f"{_figure(model.get('fde_lateral_turning'), '.2f', ' m')}, constant velocity "
            f"{_figure(velocity.get('fde_lateral_turning'), '.2f', ' m')}"
        )
    else:
        lines.append("turning scenes: none in these rows")
    if "field" not in results:
        return "\n".join([*lines, "field: none (beta_field = 0)"])
    field, blind = results["field"]["model"], results["field"]["scene_blind_reference"]
    no_agents = "n/a (no agents on the road)"
    lines.append(
        f"field AUROC non-drivable {_figure(field['auroc_non_drivable'], '.3f')} (scene-blind "
        f"{_figure(blind['auroc_non_drivable'], '.3f')}), agents "
        f"{_figure(field.get('auroc_agent'), '.3f', missing=no_agents)} (scene-blind "
        f"{_figure(blind.get('auroc_agent'), '.3f', missing='n/a')}); across-scene spread "
        f"{_figure(field['relative_spread'], '.3f')}"
    )
    return "\n".join(lines)
