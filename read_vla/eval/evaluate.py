"""What scoring reads and who scores: scenes, the ``Scorer`` protocol, ``eval_results.json``.

``EvalScene`` is what a scorer needs from one scene row (``scenes_from_dataset``). A scorer
takes every planner's trajectories for the same scenes and returns per-scene arrays:
``OpenLoopScorer`` (ADE, FDE, collision and off-road rates, ``metrics.py``), ``PDMScorer``
(NAVSIM's PDM score, ``pdm/``), ``CommandScorer`` (``command_following.py``), or any object
with a ``name`` and the ``Scorer`` call signature. ``read_vla.eval.report.score_planners``
runs them and averages each value over the scenes where it is defined (NaN marks "not
judged", e.g. off-road without a map); ``read_vla.eval.run.evaluate_checkpoint`` is the entry
point that plans the scenes first.

``eval_results.json`` (``ScoreReport.results``, written by ``write_eval_results``)::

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

from read_vla.conventions import PDM_V1_SUBSCORES, PDM_V2_SUBSCORES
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
        out = {self.headline: table.columns["score"]}
        for key in self.subscores:
            out[key] = table.columns[key]
        return out

    @property
    def headline(self) -> str:
        """The score's column: ``pdms`` (v1) or ``epdms`` (v2)."""
        return "pdms" if self.version == "v1" else "epdms"

    @property
    def subscores(self) -> tuple[str, ...]:
        """NAVSIM's sub-scores of the version, in the order of its tables."""
        return PDM_V1_SUBSCORES if self.version == "v1" else PDM_V2_SUBSCORES


# ---------------------------------------------------------------------------- baselines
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
    """A Markdown table of ``eval_results.json``'s planners (``ScoreReport.results``), one row each."""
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
