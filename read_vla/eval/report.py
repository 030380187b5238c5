"""Score several planners on one scene split: ``score_planners`` -> ``ScoreReport``.

``score_planners`` takes every planner's trajectories for the same scenes (a ``PlannerRun``
each: the model, the baselines, the expert, any of them refined) and runs the scorers over
them: by default NAVSIM's PDM score as the headline (the PDMS of v1 or the EPDMS of v2, with
every sub-score) and the open-loop metrics (ADE, FDE, open-loop collision and off-road), and
any other ``Scorer`` asked for. With the per-scene values it keeps the terminal and mean risk
on a field when one was queried (with how well that risk ranks the plans that fail,
``risk_failure_auroc``) and the planning time. The ``ScoreReport`` gives the
``eval_results.json`` content (``results``: means per planner), ``scores.csv`` (one row per
scene and planner) and one table. ``read_vla.eval.run.evaluate_checkpoint`` makes the
trajectories (a model's, the baselines') and calls it.

The benchmark figure is NAVSIM's: the mean over scenes of the per-scene score, never a
product of mean sub-scores. Per-scene NaN (a sub-score that does not apply, e.g. v2's
extended comfort without a previous frame) is left out of that sub-score's mean only.

This module scores trajectories, whoever made them; it never imports the model.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from read_vla.files import atomic_file

from .evaluate import EvalScene, OpenLoopScorer, PDMScorer, Scorer, write_eval_results
from .field_quality import auroc

SCORE_NAMES = {"v1": "pdms", "v2": "epdms"}
# NAVSIM's sub-scores in the order of its tables, with the abbreviations papers use.
SUBSCORE_ABBREVIATIONS = {
    "no_at_fault_collisions": "NC",
    "drivable_area_compliance": "DAC",
    "driving_direction_compliance": "DDC",
    "traffic_light_compliance": "TLC",
    "ego_progress": "EP",
    "time_to_collision_within_bound": "TTC",
    "lane_keeping": "LK",
    "comfort": "C",
    "history_comfort": "HC",
    "two_frame_extended_comfort": "EC",
}
OPEN_LOOP_COLUMNS = ("ade", "fde", "collision", "offroad")
_MEAN_NAMES = {"collision": "collision_rate", "offroad": "offroad_rate"}


def score_name(version: str) -> str:
    """``pdms`` for NAVSIM v1, ``epdms`` for v2."""
    if version not in SCORE_NAMES:
        raise ValueError(f"version must be one of {', '.join(SCORE_NAMES)}, got {version!r}")
    return SCORE_NAMES[version]


def risk_failure_auroc(mean_risk: np.ndarray, collision: np.ndarray, offroad: np.ndarray) -> float:
    """How well a field's mean risk along each trajectory ranks the trajectories that fail.

    The AUROC (``read_vla.eval.field_quality.auroc``) of ``mean_risk`` for an open-loop
    failure, a collision or leaving the drivable area, over the scenes where all three are
    defined: 0.5 when the field's risk says nothing of which plans fail, 1 when every failing
    plan is riskier than every other. A field that refinement can improve plans on must
    score well above 0.5 here. NaN when no plan fails or every plan does.
    """
    risk, collision, offroad = (np.asarray(a, dtype=np.float64) for a in (mean_risk, collision, offroad))
    judged = ~(np.isnan(risk) | np.isnan(collision) | np.isnan(offroad))
    failed = (collision[judged] > 0) | (offroad[judged] > 0)
    return auroc(risk[judged], failed)


@dataclass
class PlannerRun:
    """One planner's trajectories for the scenes, in scene order.

    Attributes:
        name: the planner's name in tables and files (e.g. ``model``, ``constant_velocity+refine``).
        trajectories: ``(N, K, 3)`` poses in the ego frame.
        plan_seconds: wall time spent planning all ``N`` scenes (``None``: not timed, e.g. the expert).
        base: for a refined planner, the name of the planner it refines.
        terminal_risk: ``(N,)`` field value at the final pose (slice ``K - 1``), when a field was queried.
        mean_risk: ``(N,)`` mean field value along the trajectory (pose ``k`` at slice ``k``).
        refined: ``(N,)`` bool, for a refined planner: where refinement moved the trajectory.
    """

    name: str
    trajectories: np.ndarray
    plan_seconds: float | None = None
    base: str | None = None
    terminal_risk: np.ndarray | None = None
    mean_risk: np.ndarray | None = None
    refined: np.ndarray | None = None


@dataclass
class ScoreReport:
    """Per-scene values of every planner on the same scenes, and their means.

    Attributes:
        tokens: the ``N`` scene tokens, in scene order.
        version: the headline score's, ``v1`` (PDMS) or ``v2`` (EPDMS); ``None`` for a report
            without one (the training recipes' evaluations: the means are their scorers'
            alone, NAVSIM's PDM score among them when asked for, and no planning times).
        per_scene: planner -> column -> ``(N,)`` float array (NaN: not judged).
        runs: planner -> its ``PlannerRun``.
        subscores: the headline's PDM sub-score columns, in NAVSIM's order.
        metadata: what the run was (``human_penalty_filter``, the refinement's field and
            threshold); written under the caller's own keys by ``write_json``.
    """

    tokens: list[str]
    version: str | None
    per_scene: dict[str, dict[str, np.ndarray]]
    runs: dict[str, PlannerRun]
    subscores: list[str]
    metadata: dict = field(default_factory=dict)

    @property
    def score(self) -> str:
        """The name of the headline score column (``pdms`` or ``epdms``)."""
        if self.version is None:
            raise ValueError("this report has no headline score (it was scored with version=None)")
        return score_name(self.version)

    def means(self, planner: str) -> dict[str, float | int]:
        """Means over the scenes where each value is defined (plus ``*_num_scenes`` where some are
        not), ``risk_failure_auroc`` where a field was queried, the planning time per scene
        (``plan_time_ms``, with a headline score) and, for a refined planner, ``refined_of``."""
        out: dict[str, float | int] = {"num_scenes": len(self.tokens)}
        for column, values in self.per_scene[planner].items():
            judged = ~np.isnan(values)
            name = _MEAN_NAMES.get(column, column)
            out[name] = float(values[judged].mean()) if judged.any() else float("nan")
            if not judged.all():
                out[f"{name}_num_scenes"] = int(judged.sum())
        columns = self.per_scene[planner]
        if "mean_risk" in columns and "collision" in columns and "offroad" in columns:
            out["risk_failure_auroc"] = risk_failure_auroc(
                columns["mean_risk"], columns["collision"], columns["offroad"]
            )
        run = self.runs[planner]
        if self.version is not None:
            out["plan_time_ms"] = (
                float("nan") if run.plan_seconds is None else 1000.0 * run.plan_seconds / len(self.tokens)
            )
        if run.base is not None:
            out["refined_of"] = run.base
        return out

    def results(self) -> dict:
        """The ``eval_results.json`` content: ``{"version", "score", "num_scenes", "planners":
        {name: means}, "refinement": {base: before and after}}``; without a headline score only
        ``{"num_scenes", "planners"}`` (the training recipes' layout)."""
        planners = {name: self.means(name) for name in self.per_scene}
        if self.version is None:
            return {"num_scenes": len(self.tokens), "planners": planners}
        data = {
            "version": self.version,
            "score": self.score,
            "num_scenes": len(self.tokens),
            "planners": planners,
        }
        pairs = {}
        for name, run in self.runs.items():
            if run.base is not None and run.base in planners:
                refined = run.refined if run.refined is not None else np.zeros(len(self.tokens), bool)
                pairs[run.base] = {
                    "refined_planner": name,
                    f"{self.score}_before": planners[run.base][self.score],
                    f"{self.score}_after": planners[name][self.score],
                    "refined_scenes": int(np.count_nonzero(refined)),
                }
        if pairs:
            data["refinement"] = pairs
        return data

    def worst_scenes(self, planner: str, count: int) -> list[int]:
        """Indices of the ``count`` lowest-scored scenes of ``planner`` (ties: scene order)."""
        scores = np.nan_to_num(self.per_scene[planner][self.score], nan=-1.0)
        order = np.argsort(scores, kind="stable")
        return [int(i) for i in order[: max(0, count)]]

    # ------------------------------------------------------------------ files
    def write_json(self, path, **metadata) -> Path:
        """``eval_results.json`` (atomic): ``metadata`` (data, split, model, ...) on top, then the
        report's own ``metadata``, then ``results()``."""
        own = {key: value for key, value in self.metadata.items() if key not in metadata}
        return write_eval_results(self.results(), path, **metadata, **own)

    def csv_columns(self) -> list[str]:
        seen: list[str] = []
        for columns in self.per_scene.values():
            for column in columns:
                if column not in seen:
                    seen.append(column)
        return ["planner", "token", *seen]

    def write_csv(self, path) -> Path:
        """``scores.csv``: one row per scene and planner (atomic; empty cells for NaN)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        columns = self.csv_columns()
        with atomic_file(path) as tmp, open(tmp, "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(columns)
            for planner, values in self.per_scene.items():
                for n, token in enumerate(self.tokens):
                    row = [planner, token]
                    for column in columns[2:]:
                        value = values.get(column)
                        cell = float("nan") if value is None else float(value[n])
                        row.append("" if math.isnan(cell) else f"{cell:.6g}")
                    writer.writerow(row)
        return path

    # ------------------------------------------------------------------ table
    def table(self) -> str:
        """A Markdown table: the score and every sub-score, open-loop metrics, time per scene."""
        header = [self.score.upper(), *[SUBSCORE_ABBREVIATIONS.get(s, s) for s in self.subscores]]
        header += ["ADE", "FDE", "coll.", "off-road", "ms/scene"]
        keys = [self.score, *self.subscores, "ade", "fde", "collision_rate", "offroad_rate", "plan_time_ms"]
        if any(run.terminal_risk is not None for run in self.runs.values()):
            header.append("end risk")
            keys.append("terminal_risk")
        lines = [
            "| planner | scenes | " + " | ".join(header) + " |",
            "| --- | ---: | " + " | ".join("---:" for _ in header) + " |",
        ]
        for name in self.per_scene:
            means = self.means(name)
            cells = []
            for key in keys:
                value = means.get(key)
                if value is None or (isinstance(value, float) and math.isnan(value)):
                    cells.append("n/a")
                elif key == "plan_time_ms":
                    cells.append(f"{value:.2f}" if value < 10 else f"{value:.0f}")
                else:
                    cells.append(f"{value:.3f}")
            lines.append(f"| {name} | {len(self.tokens)} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def score_planners(
    runs: Sequence[PlannerRun],
    scenes: Sequence[EvalScene],
    version: str | None = "v1",
    scorers: Sequence[Scorer] | None = None,
    num_proc: int = 1,
    human_penalty_filter: bool = True,
    progress: bool = True,
) -> ScoreReport:
    """Score every planner on the same scenes: the headline PDM score, then the scorers.

    Args:
        runs: the planners; each ``trajectories`` is ``(N, K, 3)`` in the order of ``scenes``.
        scenes: the ``N`` scenes as ``EvalScene`` (``scenes_from_dataset``: they carry the
            PDM scorer's columns).
        version: the headline score, NAVSIM's PDM score: ``v1`` (PDMS) or ``v2`` (EPDMS), each
            planner's first column; ``None``: no headline (``ScoreReport.version``).
        scorers: scored after the headline, in order (``Scorer``); default ``[OpenLoopScorer()]``.
        num_proc: processes of the headline PDM scorer.
        human_penalty_filter: NAVSIM's option: a sub-score the logged expert fails is set to 1.
        progress: show the headline scorer's progress bars.

    Returns:
        The ``ScoreReport``.

    Raises:
        ValueError: no scenes, a planner name twice, trajectories of another shape than the
            scenes' or with NaN or Inf poses, or an unknown version.
    """
    headline = None
    if version is not None:
        score_name(version)  # the version's check
        headline = PDMScorer(version, human_penalty_filter, num_proc, progress)
    if not scenes:
        raise ValueError("score_planners needs at least one scene")
    names = [run.name for run in runs]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"planner names must be unique; repeated: {', '.join(duplicates)}")
    chain = [headline] if headline is not None else []
    chain += list(scorers) if scorers is not None else [OpenLoopScorer()]
    expected = (len(scenes), *scenes[0].trajectory.shape)
    per_scene: dict[str, dict[str, np.ndarray]] = {}
    for run in runs:
        plans = np.asarray(run.trajectories, dtype=np.float64)
        if plans.shape != expected:
            raise ValueError(
                f"planner {run.name!r}: expected trajectories of shape {expected}, got {plans.shape}"
            )
        if not np.isfinite(plans).all():
            raise ValueError(f"planner {run.name!r} produced NaN or Inf poses")
        values: dict[str, np.ndarray] = {}
        for scorer in chain:
            for name, column in scorer(plans, scenes).items():
                values[name] = np.asarray(column, dtype=np.float64)
        for name in ("terminal_risk", "mean_risk"):
            column = getattr(run, name)
            if column is not None:
                values[name] = np.asarray(column, dtype=np.float64).reshape(len(scenes))
        if run.refined is not None:
            values["refined"] = np.asarray(run.refined, dtype=np.float64).reshape(len(scenes))
        per_scene[run.name] = values
    return ScoreReport(
        tokens=[s.token for s in scenes],
        version=version,
        per_scene=per_scene,
        runs={run.name: run for run in runs},
        subscores=list(headline.subscores) if headline is not None else [],
    )


def trajectories_by_token(trajectories: Mapping[str, np.ndarray], tokens: Sequence[str]) -> np.ndarray:
    """``(N, K, 3)`` in the order of ``tokens`` from ``{token: (K, 3)}`` (every token must be present)."""
    missing = [t for t in tokens if t not in trajectories]
    if missing:
        raise KeyError(f"no trajectory for {len(missing)} scene(s), e.g. token {missing[0]!r}")
    return np.stack([np.asarray(trajectories[t], dtype=np.float64) for t in tokens])
