"""Score planners on a set of scenes and write ``eval_results.json``.

``evaluate`` takes each planner's trajectories for the same scenes and runs every scorer
over them. The default scorer is ``OpenLoopScorer`` (ADE, FDE, collision and off-road
rates, ``metrics.py``); any object with a ``name`` and the ``Scorer`` call signature can be
added (the PDM-style score plugs in the same way). Per-scene values are averaged over the
scenes where they are defined (NaN marks "not judged", e.g. off-road without a map).

``eval_results.json``::

    {"split": "test", "num_scenes": 200, "step": 1200,
     "planners": {"model": {"num_scenes": 200, "ade": 0.61, "fde": 1.52,
                            "collision_rate": 0.01, "offroad_rate": 0.0, ...},
                  "constant_velocity": {...}, ...}}
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from read_vla.files import write_text_atomic

from .baselines import BASELINES
from .metrics import (
    NAVSIM_EGO,
    EgoShape,
    average_displacement_error,
    collides,
    final_displacement_error,
    offroad_polygons,
    offroad_raster,
)
from .pdm import PDM_COLUMNS, score_dataset


@dataclass
class EvalScene:
    """What scoring needs from one scene (ego frame), taken from a schema row."""

    token: str
    trajectory: np.ndarray  # (K, 3) expert poses
    velocity: np.ndarray  # (2,) m/s
    acceleration: np.ndarray  # (2,) m/s^2
    command: str
    agent_boxes: np.ndarray  # (A, K, 5) agents' boxes at the K future slices
    agent_valid: np.ndarray  # (A, K) bool
    drivable_area: list[np.ndarray] = field(default_factory=list)  # polygons (V, 2)
    non_drivable: np.ndarray | None = None  # (H, W) bool raster, used when there are no polygons
    row: Mapping | None = None  # the row's scoring columns (map, agents, history) for ``PDMScorer``
    group_id: str = ""  # counterfactual group (same scene, another command); "" = none


# Columns ``scene_from_row`` reads: select them so images are never decoded for scoring.
_OPEN_LOOP_COLUMNS = (
    "token",
    "trajectory",
    "ego_velocity",
    "ego_acceleration",
    "command",
    "agents",
    "drivable_area",
    "non_drivable",
    "group_id",
)
SCENE_COLUMNS = _OPEN_LOOP_COLUMNS + tuple(c for c in PDM_COLUMNS if c not in _OPEN_LOOP_COLUMNS)


def scene_from_row(row: Mapping) -> EvalScene:
    """An ``EvalScene`` from a scene row (``read_vla.data.schema``; lists or numpy arrays).

    The agents' boxes at t = 0 (slice 0 of ``agents.boxes``) are dropped: plans are checked
    at the future slices only.
    """
    agents = row["agents"]
    boxes = np.asarray(agents["boxes"], dtype=np.float64)
    valid = np.asarray(agents["valid"], dtype=bool)
    if boxes.size == 0:
        boxes = np.zeros((0, 9, 5))
        valid = np.zeros((0, 9), dtype=bool)
    trajectory = np.asarray(row["trajectory"], dtype=np.float64)
    return EvalScene(
        token=str(row["token"]),
        trajectory=trajectory,
        velocity=np.asarray(row["ego_velocity"], dtype=np.float64),
        acceleration=np.asarray(row["ego_acceleration"], dtype=np.float64),
        command=str(row["command"]),
        agent_boxes=boxes[:, 1:],
        agent_valid=valid[:, 1:],
        drivable_area=[np.asarray(p, dtype=np.float64) for p in row["drivable_area"]],
        non_drivable=np.asarray(row["non_drivable"], dtype=bool) if "non_drivable" in row else None,
        group_id=str(row.get("group_id") or ""),
        row={key: row[key] for key in PDM_COLUMNS if key in row},
    )


def scenes_from_dataset(dataset, limit: int | None = None) -> list[EvalScene]:
    """``EvalScene`` for the first ``limit`` rows of a scene dataset, without decoding images."""
    if limit is not None:
        dataset = dataset.select(range(min(limit, len(dataset))))
    columns = [c for c in SCENE_COLUMNS if c in dataset.column_names]
    return [scene_from_row(row) for row in dataset.select_columns(columns)]


# ---------------------------------------------------------------------------- scorers
class Scorer(Protocol):
    """Scores plans scene by scene; returns per-scene arrays ``(N,)`` (NaN: not judged)."""

    name: str

    def __call__(self, trajectories: np.ndarray, scenes: Sequence[EvalScene]) -> dict[str, np.ndarray]: ...


def _pad_agents(scenes: Sequence[EvalScene]) -> tuple[torch.Tensor, torch.Tensor]:
    K = scenes[0].trajectory.shape[0]
    A = max((len(s.agent_boxes) for s in scenes), default=0)
    boxes = torch.zeros(len(scenes), A, K, 5, dtype=torch.float64)
    valid = torch.zeros(len(scenes), A, K, dtype=torch.bool)
    for n, scene in enumerate(scenes):
        a = len(scene.agent_boxes)
        if a:
            boxes[n, :a] = torch.from_numpy(scene.agent_boxes)
            valid[n, :a] = torch.from_numpy(scene.agent_valid)
    return boxes, valid


@dataclass
class OpenLoopScorer:
    """ADE, FDE, collision and off-road per scene (see ``read_vla.eval.metrics``)."""

    ego: EgoShape = NAVSIM_EGO
    name: str = "open_loop"

    def __call__(self, trajectories: np.ndarray, scenes: Sequence[EvalScene]) -> dict[str, np.ndarray]:
        plans = torch.as_tensor(np.asarray(trajectories), dtype=torch.float64)
        expert = torch.as_tensor(np.stack([s.trajectory for s in scenes]), dtype=torch.float64)
        boxes, valid = _pad_agents(scenes)
        offroad = np.full(len(scenes), np.nan)
        for n, scene in enumerate(scenes):
            if scene.drivable_area:
                polygons = [torch.from_numpy(p) for p in scene.drivable_area]
                offroad[n] = float(offroad_polygons(plans[n], polygons, self.ego).any())
            elif scene.non_drivable is not None and scene.non_drivable.any():
                raster = torch.from_numpy(scene.non_drivable)[None]
                offroad[n] = float(offroad_raster(plans[n : n + 1], raster, shape=self.ego).any())
        return {
            "ade": average_displacement_error(plans, expert).numpy(),
            "fde": final_displacement_error(plans, expert).numpy(),
            "collision": collides(plans, boxes, valid, self.ego).double().numpy(),
            "offroad": offroad,
        }


@dataclass
class PDMScorer:
    """NAVSIM's PDM score per scene (``read_vla.eval.pdm``): ``pdms`` (v1) or ``epdms`` (v2)
    and every sub-score under NAVSIM's names. NaN where a scene has no map (not judged)."""

    version: str = "v1"
    human_penalty_filter: bool = True
    num_proc: int = 1
    progress: bool = False
    name: str = "pdm"

    def __post_init__(self) -> None:
        if self.version not in ("v1", "v2"):
            raise ValueError(f"PDMScorer version must be 'v1' or 'v2', got {self.version!r}")

    def __call__(self, trajectories: np.ndarray, scenes: Sequence[EvalScene]) -> dict[str, np.ndarray]:
        missing = [s.token for s in scenes if s.row is None]
        if missing:
            raise ValueError(
                f"scene {missing[0]!r} carries no map row; build scenes with scene_from_row / scenes_from_dataset"
            )
        table = score_dataset(
            np.asarray(trajectories, dtype=np.float64),
            [{"token": s.token, **s.row} for s in scenes],
            version=self.version,
            num_proc=self.num_proc,
            human_penalty_filter=self.human_penalty_filter,
            progress=self.progress,
        )
        headline = "pdms" if self.version == "v1" else "epdms"
        out = {headline: table.columns["score"]}
        for key, values in table.columns.items():
            if key not in ("score", "multiplicative_metrics_prod", "weighted_metrics"):
                out[key] = values
        return out


# Per-scene key -> name of its mean in the results (rates read better as rates).
_MEAN_NAMES = {"collision": "collision_rate", "offroad": "offroad_rate"}


def _summarise(per_scene: dict[str, np.ndarray]) -> dict[str, float | int]:
    out: dict[str, float | int] = {}
    for key, values in per_scene.items():
        values = np.asarray(values, dtype=np.float64)
        judged = ~np.isnan(values)
        name = _MEAN_NAMES.get(key, key)
        out[name] = float(values[judged].mean()) if judged.any() else float("nan")
        if not judged.all():
            out[f"{name}_num_scenes"] = int(judged.sum())
    return out


# ---------------------------------------------------------------------------- evaluate
def baseline_trajectories(names: Sequence[str], scenes: Sequence[EvalScene]) -> dict[str, np.ndarray]:
    """Each named baseline's ``(N, K, 3)`` plans for ``scenes`` (names from ``BASELINES``)."""
    velocity = torch.from_numpy(np.stack([s.velocity for s in scenes]))
    acceleration = torch.from_numpy(np.stack([s.acceleration for s in scenes]))
    out = {}
    for name in names:
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r}; available: {', '.join(sorted(BASELINES))}")
        out[name] = BASELINES[name](velocity, acceleration).numpy()
    return out


def evaluate(
    predictions: Mapping[str, np.ndarray],
    scenes: Sequence[EvalScene],
    scorers: Sequence[Scorer] | None = None,
    baselines: Sequence[str] = ("constant_velocity",),
    include_expert: bool = True,
) -> dict:
    """Score every planner on the same scenes.

    Args:
        predictions: planner name -> ``(N, K, 3)`` trajectories for ``scenes`` in order.
        scenes: the scenes.
        scorers: default ``[OpenLoopScorer()]``; each adds its per-scene means to every entry.
        baselines: names from ``BASELINES`` to plan and score alongside.
        include_expert: also score the logged expert (``expert``): ADE 0 by definition, and
            its collision and off-road rates show what the geometry allows.

    Returns:
        ``{"num_scenes": N, "planners": {name: {"num_scenes": N, "ade": ..., ...}}}``.
    """
    if not scenes:
        raise ValueError("evaluate needs at least one scene")
    scorers = list(scorers) if scorers is not None else [OpenLoopScorer()]
    planners = dict(predictions)
    for name, plans in baseline_trajectories(baselines, scenes).items():
        planners.setdefault(name, plans)
    if include_expert:
        planners.setdefault("expert", np.stack([s.trajectory for s in scenes]))
    entries = {}
    for name, plans in planners.items():
        plans = np.asarray(plans, dtype=np.float64)
        expected = (len(scenes), *scenes[0].trajectory.shape)
        if plans.shape != expected:
            raise ValueError(
                f"planner {name!r}: expected trajectories of shape {expected}, got {plans.shape}"
            )
        if not np.isfinite(plans).all():
            raise ValueError(f"planner {name!r} produced NaN or Inf poses")
        entry: dict[str, float | int] = {"num_scenes": len(scenes)}
        for scorer in scorers:
            entry.update(_summarise(scorer(plans, scenes)))
        entries[name] = entry
    return {"num_scenes": len(scenes), "planners": entries}


def write_eval_results(results: Mapping, path: str | Path, **metadata) -> Path:
    """Write ``results`` (plus ``metadata`` such as ``split`` and ``step``) as JSON, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {**metadata, **results}
    return write_text_atomic(path, json.dumps(_finite_or_null(data), indent=2) + "\n")


def _finite_or_null(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    return value


def format_table(
    results: Mapping, columns: Sequence[str] = ("ade", "fde", "collision_rate", "offroad_rate")
) -> str:
    """A Markdown table of ``evaluate``'s results, one row per planner."""
    header = "| planner | scenes | " + " | ".join(columns) + " |"
    rule = "| --- | ---: | " + " | ".join("---:" for _ in columns) + " |"
    rows = [header, rule]
    for name, entry in results["planners"].items():
        cells = []
        for column in columns:
            value = entry.get(column)
            cells.append(
                "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.3f}"
            )
        rows.append(f"| {name} | {entry['num_scenes']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
