"""The one evaluation entry point: plan a split with a model and the baselines, then score it.

``evaluate_checkpoint`` is what ``read-vla evaluate``, ``read-vla refine``, the stage-2 and
RL recipes' evaluations and ``recipes/ablate.py`` call::

    from read_vla.eval import evaluate_checkpoint
    from read_vla.planner import Planner

    report = evaluate_checkpoint(Planner.from_pretrained("outputs/tiny/model"), dataset)
    report.results()            # the eval_results.json content
    report.write_csv("scores.csv")

It runs the model over the rows (``model_rows``: one forward pass per chunk, its field kept
for that chunk only), queries every planner's plans on the field, refines them there when
asked, and scores every planner alike (``report.score_planners``). The model is only called
(a ``read_vla.planner.Planner``, or a model being trained as a ``PlanningModel``): this
module imports nothing of the model, the planner or ``integrations``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .evaluate import EvalScene, Scorer, baseline_trajectories, scenes_from_dataset
from .model_rows import SELECTED, ModelSource, RuleBasedSource, field_pass, forward_rows, has_field
from .report import PlannerRun, ScoreReport, score_planners


@dataclass
class RowShard:
    """This process's share of a split that several processes plan together.

    Attributes:
        indices: the rows this process plans (e.g. ``read_vla.training.runtime.shard_rows``;
            a short shard may repeat a row so every process runs as many forward passes).
        gather: ``(local plans (len(indices), K, 3), total) -> (total, K, 3)``, every process's
            plans in row order (e.g. ``read_vla.training.runtime.gather_rows``).
    """

    indices: Sequence[int]
    gather: Callable[[np.ndarray, int], np.ndarray]


def baseline_runs(names: Sequence[str], scenes: Sequence[EvalScene]) -> dict[str, PlannerRun]:
    """A ``PlannerRun`` per name: a baseline of ``BASELINES`` (timed) or ``expert``, the
    logged drive (ADE 0 by definition; its collision and off-road rates show what the
    geometry allows)."""
    runs = {}
    for name in names:
        if name == "expert":
            runs[name] = PlannerRun(name, np.stack([s.trajectory for s in scenes]).astype(np.float64))
            continue
        started = time.perf_counter()
        plans = baseline_trajectories([name], scenes)[name]
        runs[name] = PlannerRun(name, plans, plan_seconds=time.perf_counter() - started)
    return runs


def _check(planner, names: list[str], refine, select_margin, shard) -> None:
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"planner names must be unique; repeated: {', '.join(repeated)}")
    if shard is not None and ("model" not in names or refine is not None or select_margin is not None):
        raise ValueError("a sharded evaluation plans the model's rows only: no refinement or field selection")
    if select_margin is not None and planner is None:
        raise ValueError("field selection chooses among a model's proposals: give a planner")
    if planner is not None and not has_field(planner) and (refine is not None or select_margin is not None):
        raise ValueError(
            "refinement and field selection need a risk field; the model was trained with beta_field = 0 "
            "(refine on the rule-based field: planner=None)"
        )


def evaluate_checkpoint(
    planner,
    dataset,
    *,
    limit: int | None = None,
    baselines: Sequence[str] = ("constant_velocity",),
    trajectories: Mapping[str, np.ndarray] | None = None,
    include_model: bool = True,
    refine=None,
    select_margin: float | None = None,
    version: str | None = "v1",
    scorers: Sequence[Scorer] | None = None,
    human_penalty_filter: bool = True,
    num_proc: int = 1,
    batch_size: int = 8,
    shard: RowShard | None = None,
    progress: bool = False,
) -> ScoreReport:
    """Plan the scenes of ``dataset`` with a model and the baselines, and score every planner.

    Planners, in the report's order: ``model``, ``model+field_select``, ``trajectories``'
    planners, then ``baselines``; with ``refine`` each is followed by ``<name>+refine``.
    Where there is a field (the model's, or the rule-based one when refining without a model)
    every planner's plans are queried on it (``terminal_risk``, ``mean_risk``).

    Args:
        planner: the model: a ``read_vla.planner.Planner`` (a loaded checkpoint), a
            ``PlanningModel`` (a model being trained, its collator and device), or ``None``
            to score the baselines and ``trajectories`` alone.
        dataset: scene rows (a ``datasets.Dataset``); the first ``limit`` are scored.
        limit: score only the first ``limit`` rows.
        baselines: names of ``BASELINES`` and ``expert`` (the logged drive), in order.
        trajectories: other planners' ``(N, K, 3)`` plans of the rows, by name (e.g. a file's,
            as ``read-vla refine`` scores them).
        include_model: score the model's own plans (``False``: the model gives its field only).
        refine: a ``read_vla.refine.RefineConfig``: also score every planner refined on the
            field (``<name>+refine``, the paper's refinement of frozen planners): the model's,
            or the rule-based one without a model.
        select_margin: also score ``model+field_select``, the lowest-risk proposal among those
            whose score probability is within this margin of the best's (``read_vla.selection``).
        version: the headline score, NAVSIM's PDM score ``v1`` (PDMS) or ``v2`` (EPDMS);
            ``None``: none, the means are ``scorers``' alone (the training recipes' layout).
        scorers: scored after the headline (default ``[OpenLoopScorer()]``).
        human_penalty_filter, num_proc: the headline PDM scorer's options.
        batch_size: rows per forward pass.
        shard: this process's rows when several plan the split together (plans only: no
            risks, refinement or field selection).
        progress: show progress bars.

    Returns:
        The ``ScoreReport``; its ``metadata`` holds ``human_penalty_filter`` (with a headline
        score) and, with ``refine``, the refinement's field (``model`` or ``rule_based``) and
        threshold (``rho`` or ``rho_quantile``).

    Raises:
        ValueError: a planner name twice, an unknown baseline, trajectories that do not fit
            the rows, refinement or field selection with a model without a field, a row the
            collator cannot read, or no rows.
    """
    model_names = ["model", *([SELECTED] if select_margin is not None else [])]
    model_names = model_names if planner is not None and include_model else []
    _check(planner, [*model_names, *(trajectories or {}), *baselines], refine, select_margin, shard)
    if limit is not None and limit < len(dataset):
        dataset = dataset.select(range(limit))
    if len(dataset) == 0:
        raise ValueError("evaluate_checkpoint needs at least one row")
    scenes = scenes_from_dataset(dataset)
    runs = {name: PlannerRun(name, None) for name in model_names}
    for name, plans in (trajectories or {}).items():
        runs[name] = PlannerRun(name, np.asarray(plans, dtype=np.float64))
    runs.update(baseline_runs(baselines, scenes))
    refined: dict[str, PlannerRun] = {}
    if shard is not None:  # every process plans its rows; each gets all the plans
        rows = [dataset[i] for i in shard.indices]
        runs["model"].trajectories = shard.gather(forward_rows(planner, rows, batch_size), len(dataset))
    elif planner is not None or refine is not None:
        source = ModelSource(planner, select_margin) if planner is not None else RuleBasedSource()
        desc = "model" if planner is not None else "rule-based field"
        refined, _ = field_pass(dataset, source, runs, refine, batch_size, progress, desc)
    ordered = []
    for name, run in runs.items():
        ordered.append(run)
        if name in refined:
            ordered.append(refined[name])
    report = score_planners(
        ordered,
        scenes,
        version=version,
        scorers=scorers,
        num_proc=num_proc,
        human_penalty_filter=human_penalty_filter,
        progress=progress,
    )
    if version is not None:
        report.metadata["human_penalty_filter"] = human_penalty_filter
    if refine is not None:
        report.metadata["refinement_field"] = "model" if planner is not None else "rule_based"
        report.metadata["rho"] = refine.rho if refine.rho_quantile is None else None
        report.metadata["rho_quantile"] = refine.rho_quantile
    return report
