"""Running a planning model over scene rows: the one owner of the forward pass in evaluation.

``plan_rows`` collates a chunk of rows, calls the model once and reads what evaluation
needs from its output (the plans, the proposals, the risk field, the field-selected
proposal); ``forward_rows`` runs it over a list of rows (the input checks' plans with
swapped images and commands), and ``field_pass`` over a dataset in chunks, querying every
planner's plans on each chunk's field (the model's, or the rule-based one) and refining them
there. ``read_vla.eval.run.evaluate_checkpoint`` joins them with the scorers.

The model is only called: this module imports nothing of ``read_vla.model`` or
``read_vla.planner``. A model is anything shaped like ``PlanningModel``: a
``read_vla.planner.Planner`` (a loaded checkpoint) is one, and a model being trained is
wrapped as ``PlanningModel(model, collator, device, module)``. The refinement and the field
selection are the pure functions of ``read_vla.refine`` and ``read_vla.selection``, and the
rule-based field is made from the rows' own agents and raster (``read_vla.data.field_inputs``).
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

# Collator outputs that are training targets, never model inputs here.
_TARGETS = frozenset({"non_drivable", "agent_occupancy", "trajectory", "rule_based_target"})
# Columns the rule-based field reads: images are never decoded for it.
FIELD_COLUMNS = ("token", "agents", "non_drivable")
SELECTED = "model+field_select"  # the planner row of the field-selected proposals


@dataclass
class PlanningModel:
    """A planning model and how to feed it scene rows.

    Attributes:
        model: called on the collator's batches (a wrapped model, e.g. by DDP or FSDP, is fine).
        collator: scene rows -> the model's batch (``read_vla.data.collator.ReadVLACollator``).
        device: where the batch goes.
        module: the plain ``ReadVLAForPlanning`` inside ``model``, whose config, ``forward``
            signature and ``risk_field`` are read (default: ``model`` itself).
    """

    model: object
    collator: object
    device: object
    module: object = None

    def __post_init__(self) -> None:
        if self.module is None:
            self.module = self.model


def as_planning_model(planner) -> PlanningModel:
    """``planner`` as a ``PlanningModel``: one already, or anything with ``model``,
    ``collator`` and ``device`` (a ``read_vla.planner.Planner``)."""
    if isinstance(planner, PlanningModel):
        return planner
    missing = [name for name in ("model", "collator", "device") if not hasattr(planner, name)]
    if missing:
        raise TypeError(
            f"a planner needs model, collator and device (a read_vla.planner.Planner or a PlanningModel); "
            f"{type(planner).__name__} has no {', '.join(missing)}"
        )
    return PlanningModel(planner.model, planner.collator, planner.device)


def has_field(planner) -> bool:
    """Whether the planner's model decodes a risk field (``False`` when trained with ``beta_field = 0``)."""
    return bool(as_planning_model(planner).module.config.uses_field)


@dataclass
class PlannedRows:
    """What one forward pass over a chunk of ``B`` rows yields (or one rule-based field).

    Attributes:
        field: ``GaussianRiskField`` of batch ``B``; ``None`` for a model without a field or
            when none was asked for.
        seconds: time to collate, run the model and read its field (and the selection).
        trajectories: ``(B, K, 3)`` float32, the model's choice (``None`` for a rule-based field).
        proposals: ``(B, M, K, 3)`` float32.
        selected: ``(B, K, 3)`` float32, the field-selected proposal (``select_margin``).
        output: the model's output (its risk states, ...).
        batch: the collator's batch (its masks, on the CPU).
    """

    field: object
    seconds: float
    trajectories: np.ndarray | None = None
    proposals: np.ndarray | None = None
    selected: np.ndarray | None = None
    output: object = None
    batch: dict | None = None


@torch.no_grad()
def plan_rows(
    planner, rows: Sequence, with_field: bool = True, select_margin: float | None = None
) -> PlannedRows:
    """One forward pass of ``planner`` over ``rows`` (the model in eval mode, restored after).

    Args:
        planner: a ``PlanningModel`` or a ``read_vla.planner.Planner``.
        rows: scene rows the collator reads (with images).
        with_field: also make the risk field of the chunk (``None`` without one).
        select_margin: also choose the lowest-risk proposal among those whose score
            probability is within this margin of the best's (``read_vla.selection``).

    Raises:
        ValueError: from the collator, for a row it cannot read; or field selection asked of
            a model without a field.
    """
    planner = as_planning_model(planner)
    module = planner.module
    uses_field = bool(module.config.uses_field)
    if select_margin is not None and not uses_field:
        raise ValueError("field selection needs a risk field; the model was trained with beta_field = 0")
    started = time.perf_counter()
    batch = planner.collator(rows)
    keep = set(inspect.signature(module.forward).parameters) - _TARGETS
    inputs = {k: v.to(planner.device) if torch.is_tensor(v) else v for k, v in batch.items() if k in keep}
    was_training = planner.model.training
    planner.model.eval()
    try:
        output = planner.model(**inputs)
    finally:
        planner.model.train(was_training)
    field = module.risk_field(output) if uses_field and (with_field or select_margin is not None) else None
    trajectories = output.trajectory.float().cpu().numpy()
    proposals = output.proposals.float().cpu().numpy()
    selected = None
    if select_margin is not None:
        from read_vla.selection import field_select

        choice = field_select(output.proposals, output.scores, field, select_margin)
        selected = choice.trajectories.float().cpu().numpy()
    return PlannedRows(
        field if with_field else None,
        time.perf_counter() - started,
        trajectories,
        proposals,
        selected,
        output,
        batch,
    )


def forward_rows(planner, rows: list[dict], batch_size: int, with_field: bool = False):
    """Plans ``(N, K, 3)`` of ``rows`` and, ``with_field``, the field's grid samples
    ``(N, T, H, W)`` (None for a model without a field, ``beta_field = 0``), the risk states
    ``(N, Nr, d)`` and the collator's masks (``non_drivable``, ``agent_occupancy``).

    ``planner`` as for ``plan_rows``; with ``with_field`` its collator must add the field's
    targets (``with_targets``).
    """
    planner = as_planning_model(planner)
    if not rows:  # e.g. a process whose shard of the rows is empty
        empty = np.zeros((0, planner.module.config.num_poses, 3), dtype=np.float32)
        return empty if not with_field else (empty, None, None, None, None)
    sample_field = with_field and planner.module.config.uses_field
    plans, values, states, non_drivable, agents = [], [], [], [], []
    for begin in range(0, len(rows), batch_size):
        chunk = plan_rows(planner, rows[begin : begin + batch_size], with_field=sample_field)
        plans.append(chunk.trajectories)
        if sample_field:
            values.append(chunk.field.sample_grid().float().cpu().numpy())
        if with_field:
            states.append(chunk.output.risk_hidden_states.float().cpu().numpy())
            non_drivable.append(chunk.batch["non_drivable"].numpy())
            agents.append(chunk.batch["agent_occupancy"].numpy())
    if not with_field:
        return np.concatenate(plans)
    values = np.concatenate(values) if sample_field else None
    return (np.concatenate(plans), values, *(np.concatenate(x) for x in (states, non_drivable, agents)))


# ---------------------------------------------------------------------------- field sources
class ModelSource:
    """The model's plans (and its learned field) of scene rows, one forward pass per chunk."""

    name = "model"
    needs_images = True

    def __init__(self, planner, select_margin: float | None = None):
        self.planner = as_planning_model(planner)
        self.select_margin = select_margin
        self.has_field = has_field(self.planner)  # False for a model trained with beta_field = 0

    def __call__(self, rows) -> PlannedRows:
        return plan_rows(self.planner, rows, with_field=self.has_field, select_margin=self.select_margin)


class RuleBasedSource:
    """The rule-based field of scene rows (agents and the non-drivable raster)."""

    name = "rule_based"
    needs_images = False
    has_field = True

    def __call__(self, rows) -> PlannedRows:
        from read_vla.data.field_inputs import agent_inputs, stored_non_drivable
        from read_vla.field import FieldGrid
        from read_vla.field.rule_based import rule_based_field

        started = time.perf_counter()
        grid = FieldGrid()
        boxes, valid, velocities = agent_inputs(rows, grid.num_slices)
        field = rule_based_field(grid, boxes, valid, velocities, stored_non_drivable(rows))
        return PlannedRows(field, time.perf_counter() - started)


def dataset_rows(dataset, indices, needs_images: bool) -> list[dict]:
    """Rows ``indices`` of ``dataset``; without ``needs_images`` only the rule-based field's columns."""
    columns = None if needs_images else [c for c in FIELD_COLUMNS if c in dataset.column_names]
    subset = dataset.select(indices)
    if columns is not None:
        subset = subset.select_columns(columns)
    return [subset[i] for i in range(len(subset))]


# ---------------------------------------------------------------------------- the field pass
def _risk(field, trajectories):
    """``(B, K)`` risk at every pose of numpy ``(B, K, 3)`` on ``field``."""
    from read_vla.refine import trajectory_risk

    device = field.weight.device
    positions = torch.as_tensor(trajectories[..., :2], dtype=torch.float32, device=device)[:, None]
    with torch.no_grad():
        return trajectory_risk(field, positions)[:, 0].cpu().numpy()


def _refine_chunk(chunk, chunk_plans: dict, names: list[str], refine):
    """Every planner's trajectory of each scene refined on the chunk's field, in one batch.

    Each trajectory is one candidate of a batched refinement ``(B, P, K, 3)``, optimised on its
    own as one at a time would be; float64 in, so trajectories left alone come back bit for bit.
    Returns ``(after (B, P, K, 3), refined flags (B, P), seconds)``.
    """
    from read_vla.refine import refine_trajectories

    stacked = np.stack([chunk_plans[name] for name in names], axis=1)
    started = time.perf_counter()
    result = refine_trajectories(
        torch.as_tensor(stacked, dtype=torch.float64, device=chunk.field.weight.device), chunk.field, refine
    )
    seconds = time.perf_counter() - started
    return result.trajectories.detach().double().cpu().numpy(), result.refined.cpu().numpy(), seconds


def field_pass(dataset, source, runs: dict, refine, batch_size: int, progress: bool, desc: str):
    """One pass over ``dataset`` in chunks: the field of every chunk, the model's plans (for a
    model source), terminal and mean risk of every planner, and (``refine``: a RefineConfig)
    every planner refined on that field.

    Args:
        source: ``ModelSource`` or ``RuleBasedSource``.
        runs: planner name -> ``PlannerRun`` with trajectories, completed in place with risks;
            a ``model`` entry with ``trajectories=None`` is filled with the model's plans, and a
            ``model+field_select`` one with the field-selected proposals (``read_vla.selection``).

    Returns:
        ``(refined, proposals)``: planner name -> ``PlannerRun`` of the refined planner (empty
        without ``refine``), and the model's ``(N, M, K, 3)`` proposals (or ``None``).
    """
    from tqdm.auto import tqdm

    from .report import PlannerRun

    N = len(dataset)
    model_plans, proposals, selected, model_seconds = [], [], [], 0.0
    terminal = {name: np.zeros(N) for name in runs}
    mean = {name: np.zeros(N) for name in runs}
    refined_traj = {name: None for name in runs}
    refined_flags = {name: np.zeros(N, dtype=bool) for name in runs}
    refined_terminal = {name: np.zeros(N) for name in runs}
    refined_mean = {name: np.zeros(N) for name in runs}
    refine_seconds = {name: 0.0 for name in runs}
    field_seconds = 0.0
    with tqdm(total=N, desc=desc, unit="scene", disable=not progress) as bar:
        for start in range(0, N, batch_size):
            indices = list(range(start, min(N, start + batch_size)))
            chunk = source(dataset_rows(dataset, indices, source.needs_images))
            field_seconds += chunk.seconds
            if chunk.trajectories is not None:
                model_plans.append(chunk.trajectories)
                proposals.append(chunk.proposals)
                model_seconds += chunk.seconds
            if chunk.selected is not None:
                selected.append(chunk.selected)
            chunk_plans = {}
            for name, run in runs.items():
                if run.trajectories is not None:
                    plans = run.trajectories[indices]
                else:
                    plans = chunk.selected if name == SELECTED else chunk.trajectories
                chunk_plans[name] = plans
                if chunk.field is None:  # a model without a field: no risks to report
                    terminal[name][indices] = mean[name][indices] = np.nan
                    continue
                risk = _risk(chunk.field, plans)
                terminal[name][indices], mean[name][indices] = risk[:, -1], risk.mean(axis=1)
            if refine is not None:
                after_all, flags, seconds = _refine_chunk(chunk, chunk_plans, list(runs), refine)
                for p, name in enumerate(runs):
                    refine_seconds[name] += seconds / len(runs)  # shared equally
                    after = after_all[:, p]
                    if refined_traj[name] is None:
                        refined_traj[name] = np.zeros((N, *after.shape[1:]))
                    refined_traj[name][indices] = after
                    refined_flags[name][indices] = flags[:, p]
                    risk = _risk(chunk.field, after)
                    refined_terminal[name][indices], refined_mean[name][indices] = (
                        risk[:, -1],
                        risk.mean(axis=1),
                    )
            bar.update(len(indices))
    if model_plans and "model" in runs:
        runs["model"].trajectories = np.concatenate(model_plans).astype(np.float64)
        runs["model"].plan_seconds = model_seconds
    if selected and SELECTED in runs:
        runs[SELECTED].trajectories = np.concatenate(selected).astype(np.float64)
        runs[SELECTED].plan_seconds = model_seconds
    refined = {}
    for name, run in runs.items():
        run.terminal_risk, run.mean_risk = (terminal[name], mean[name]) if source.has_field else (None, None)
        if refine is None:
            continue
        # A refined planner costs its own planning, the refinement, and a rule-based field
        # made for it (the model's field comes with its plans).
        seconds = (run.plan_seconds or 0.0) + refine_seconds[name]
        if source.name != "model":
            seconds += field_seconds
        refined[name] = PlannerRun(
            name=f"{name}+refine",
            trajectories=refined_traj[name],
            plan_seconds=seconds,
            base=name,
            terminal_risk=refined_terminal[name],
            mean_risk=refined_mean[name],
            refined=refined_flags[name],
        )
    return refined, (np.concatenate(proposals) if proposals else None)
