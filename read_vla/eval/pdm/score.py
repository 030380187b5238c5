"""Scoring plans: one scene (``score_scene``), a dataset (``score_dataset``), aggregation rules.

Aggregation (navsim .../scoring/pdm_scorer.py ``_aggregate_pdm_scores``, navsim/evaluate/
pdm_score.py, navsim/planning/script/run_pdm_score_one_stage.py ``compute_final_scores``; v1
from the v1.1 tag's ``_aggregate_scores``):

- v1 PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12; EP = progress * NC * DAC over the largest
  such value among the plan and PDM-Closed (below 5 m: 1, or 0 for a failing plan).
- v2 EPDMS = NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16, EC and its
  weight dropped without a previous frame; EP = clip(progress / max(progress * multiplicative
  metrics), 0, 1), or 1 for everyone when that maximum is below 5 m.
- human-penalty filter: a sub-score (EC excepted) that the logged human trajectory, scored
  alone, gets 0 on is set to 1 for the plan.
"""

from __future__ import annotations

import csv
import math
import multiprocessing
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from read_vla.conventions import PDM_V1_SUBSCORES, PDM_V2_SUBSCORES
from read_vla.files import atomic_file
from read_vla.workers import start_pool

from . import config, metrics
from .planner import idm_proposals
from .scene import Observation, PDMMap, build_map, forecast_observation, logged_observation
from .simulation import initial_state, interpolate_poses, plan_to_reference, simulate

VERSIONS = ("v1", "v2")
V1_KEYS = PDM_V1_SUBSCORES
V2_KEYS = PDM_V2_SUBSCORES
MULTIPLICATIVE = {
    "v1": ("no_at_fault_collisions", "drivable_area_compliance"),
    "v2": (
        "no_at_fault_collisions",
        "drivable_area_compliance",
        "driving_direction_compliance",
        "traffic_light_compliance",
    ),
}

# Columns the scorer reads: select them so images are never decoded.
PDM_COLUMNS = (
    "token",
    "trajectory",
    "ego_velocity",
    "ego_acceleration",
    "agents",
    "route",
    "drivable_area",
    "lanes",
    "intersections",
    "red_lights",
    "red_light_states",
    "ego_history",
    "has_history",
    "log_name",
    "timestamp",
)


def score_keys(version: str) -> tuple[str, ...]:
    """The sub-score names of ``version`` followed by ``multiplicative_metrics_prod``,
    ``weighted_metrics`` and ``score``."""
    _check_version(version)
    return (V1_KEYS if version == "v1" else V2_KEYS) + (
        "multiplicative_metrics_prod",
        "weighted_metrics",
        "score",
    )


def _check_version(version: str) -> None:
    if version not in VERSIONS:
        raise ValueError(f"version must be one of {', '.join(VERSIONS)}, got {version!r}")


def _weights(version: str, cfg: config.ScorerConfig) -> dict[str, float]:
    if version == "v1":
        return {
            "ego_progress": cfg.progress_weight,
            "time_to_collision_within_bound": cfg.ttc_weight,
            "comfort": cfg.comfort_weight,
        }
    return {
        "ego_progress": cfg.progress_weight,
        "time_to_collision_within_bound": cfg.ttc_weight,
        "lane_keeping": cfg.lane_keeping_weight,
        "history_comfort": cfg.history_comfort_weight,
        "two_frame_extended_comfort": cfg.two_frame_extended_comfort_weight,
    }


# ---------------------------------------------------------------------------- scoring a batch
def evaluate_states(
    states: np.ndarray,
    pdm_map: PDMMap,
    observation: Observation,
    version: str,
    history: np.ndarray | None = None,
    cfg: config.ScorerConfig = config.SCORER,
) -> dict[str, np.ndarray]:
    """Every sub-score ``(N,)`` of simulated states ``(N, 41, 11)`` scored together.

    EP is normalised over this batch (NAVSIM scores the plan with PDM-Closed's trajectory);
    ``score`` here leaves out EC (``finalise`` adds it). Also returns ``raw_progress``.
    """
    geometry = metrics.ego_geometry(states, pdm_map)
    out = {
        "no_at_fault_collisions": metrics.no_at_fault_collisions(states, geometry, observation, cfg),
        "drivable_area_compliance": metrics.drivable_area_compliance(geometry),
        "time_to_collision_within_bound": metrics.time_to_collision_within_bound(
            states, geometry, observation, version, cfg
        ),
    }
    raw = metrics.raw_progress(geometry, pdm_map)
    if version == "v1":
        out["comfort"] = metrics.is_comfortable(states, rule="v1")
    else:
        out["driving_direction_compliance"] = metrics.driving_direction_compliance(geometry, cfg)
        out["traffic_light_compliance"] = metrics.traffic_light_compliance(geometry, observation)
        out["lane_keeping"] = metrics.lane_keeping(geometry, pdm_map, cfg)
        out["history_comfort"] = metrics.history_comfort(states, history)
    multiplicative = np.prod([out[k] for k in MULTIPLICATIVE[version]], axis=0)
    out["ego_progress"] = _ego_progress(raw, multiplicative, version, cfg)
    out["raw_progress"] = raw
    weights = {k: w for k, w in _weights(version, cfg).items() if k != "two_frame_extended_comfort"}
    weighted = sum(w * out[k] for k, w in weights.items()) / sum(weights.values())
    out["multiplicative_metrics_prod"] = multiplicative
    out["weighted_metrics"] = weighted
    out["score"] = multiplicative * weighted
    return out


def _ego_progress(
    raw: np.ndarray, multiplicative: np.ndarray, version: str, cfg: config.ScorerConfig
) -> np.ndarray:
    """EP of every trajectory of a batch, normalised by the batch's best progress among those
    that pass the multiplicative metrics (NAVSIM's ``EgoProgress`` normalisation)."""
    masked = raw * multiplicative
    norm = masked.max()
    if version == "v1":
        if norm > cfg.progress_distance_threshold:
            return masked / norm
        return np.where(multiplicative == 0.0, 0.0, 1.0)
    if norm > cfg.progress_distance_threshold:
        return np.clip(raw / norm, 0.0, 1.0)
    return np.ones(len(raw))


def finalise(
    values: dict[str, float], version: str, cfg: config.ScorerConfig = config.SCORER
) -> dict[str, float]:
    """Recompute the product, the weighted mean and ``score`` of one plan's sub-scores
    (EC's weight dropped when EC is NaN), as ``compute_final_scores`` does."""
    values = dict(values)
    values["multiplicative_metrics_prod"] = float(np.prod([values[k] for k in MULTIPLICATIVE[version]]))
    weights = _weights(version, cfg)
    if version == "v2" and math.isnan(values.get("two_frame_extended_comfort", math.nan)):
        weights.pop("two_frame_extended_comfort")
    values["weighted_metrics"] = sum(w * values[k] for k, w in weights.items()) / sum(weights.values())
    values["score"] = values["multiplicative_metrics_prod"] * values["weighted_metrics"]
    return values


# ---------------------------------------------------------------------------- one scene
def _history_states(row: Mapping) -> np.ndarray | None:
    """14 logged states at 0.1 s from -1.5 s (NAVSIM drops the last one before t = 0)."""
    if not bool(row.get("has_history", False)):
        return None
    history = np.asarray(row["ego_history"], dtype=np.float64).reshape(-1, 3)
    poses = np.concatenate([history, np.zeros((1, 3))])[None]
    times = np.array([-1.5, -1.0, -0.5, 0.0])
    count = int(round(config.HISTORY_SECONDS / config.INTERVAL)) - 1
    query = -config.HISTORY_SECONDS + config.INTERVAL * np.arange(count)
    states = np.zeros((count, config.STATE_SIZE))
    states[:, :3] = interpolate_poses(poses, times, query)[0]
    # The schema keeps no history velocity or acceleration: the current ones stand in.
    states[:, [config.VX, config.VY]] = np.asarray(row["ego_velocity"], dtype=np.float64)[:2]
    states[:, [config.AX, config.AY]] = np.asarray(row["ego_acceleration"], dtype=np.float64)[:2]
    return states


@dataclass
class PreparedScene:
    """A scene row turned into what the scorer needs, with PDM-Closed and the human cached."""

    row: Mapping
    version: str
    cfg: config.ScorerConfig = field(default_factory=lambda: config.SCORER)

    def __post_init__(self) -> None:
        _check_version(self.version)
        self.map = build_map(self.row)
        self.start = initial_state(self.row["ego_velocity"], self.row["ego_acceleration"])
        steps = config.NUM_STEPS + (10 if self.version == "v1" else 0)
        self.observation = (
            logged_observation(self.row, steps, remove_colliding=self.version == "v2")
            if self.map is not None
            else None
        )
        self.history = _history_states(self.row) if self.version == "v2" else None
        self._reference: np.ndarray | None = None
        self._human: dict[str, float] | None = None

    @property
    def judged(self) -> bool:
        return self.map is not None

    def simulate(self, references: np.ndarray) -> np.ndarray:
        return simulate(references, self.start)

    def _plan_reference(self, plan: np.ndarray | None = None) -> np.ndarray | None:
        """PDM-Closed's proposals and the logged trajectory (and ``plan``), simulated in one batch.

        Each row of the batch is simulated on its own, so adding ``plan`` changes nothing but
        the number of tracker calls; returns its ``(41, 11)`` states when given.
        """
        forecast = forecast_observation(self.row)
        proposals = idm_proposals(self.start, self.map, forecast)
        P = len(proposals)
        references = [
            proposals,
            plan_to_reference(np.asarray(self.row["trajectory"], dtype=np.float64)[None]),
        ]
        if plan is not None:
            references.append(plan_to_reference(np.asarray(plan, dtype=np.float64)[None]))
        states = self.simulate(np.concatenate(references))
        # PDM-Closed keeps its best proposal, scored against the constant-velocity forecast.
        internal = evaluate_states(states[:P], self.map, forecast, self.version, None, self.cfg)["score"]
        best = int(np.argmax(internal))
        self._reference = proposals[best]
        self._reference_states = states[best]
        self._human_states = states[P]
        return states[P + 1] if plan is not None else None

    @property
    def pdm_closed_reference(self) -> np.ndarray:
        """PDM-Closed's ``(41, 3)`` reference poses (planned against the constant-velocity forecast)."""
        if self._reference is None:
            self._plan_reference()
        return self._reference

    @property
    def pdm_closed_states(self) -> np.ndarray:
        """``(41, 11)`` simulated states of PDM-Closed's trajectory (the scorer simulates it again)."""
        if self._reference is None:
            self._plan_reference()
        return self._reference_states

    @property
    def human_scores(self) -> dict[str, float]:
        """The logged trajectory scored alone, without history (NAVSIM's human-penalty filter)."""
        if self._human is None:
            if self._reference is None:
                self._plan_reference()
            result = evaluate_states(
                self._human_states[None], self.map, self.observation, self.version, None, self.cfg
            )
            self._human = {k: float(v[0]) for k, v in result.items()}
        return self._human

    def plan_states(self, trajectory: np.ndarray) -> np.ndarray:
        return self.simulate(plan_to_reference(np.asarray(trajectory, dtype=np.float64)[None]))[0]

    def score(
        self,
        trajectory: np.ndarray,
        human_penalty_filter: bool = True,
        previous: tuple[np.ndarray, PreparedScene] | None = None,
    ) -> dict[str, float]:
        keys = score_keys(self.version)
        if not self.judged:
            return dict.fromkeys(keys, math.nan)
        if self._reference is None:  # first use: the plan joins PDM-Closed's batch
            plan_states = self._plan_reference(trajectory)
        else:
            plan_states = self.plan_states(trajectory)
        states = np.stack([self._reference_states, plan_states])
        result = evaluate_states(states, self.map, self.observation, self.version, self.history, self.cfg)
        values = {k: float(result[k][1]) for k in keys if k in result}
        if human_penalty_filter:
            human = self.human_scores
            for key in keys:
                if key in MULTIPLICATIVE[self.version] or key in _weights(self.version, self.cfg):
                    if key != "two_frame_extended_comfort" and human.get(key, 1.0) == 0.0:
                        values[key] = 1.0
        if self.version == "v2":
            values["two_frame_extended_comfort"] = math.nan
            if previous is not None:
                previous_plan, previous_scene = previous
                values["two_frame_extended_comfort"] = metrics.two_frame_extended_comfort(
                    states[1], previous_scene.plan_states(previous_plan)
                )
        values = finalise(values, self.version, self.cfg)
        return {k: values[k] for k in keys}

    def score_group(self, trajectories, human_penalty_filter: bool = True) -> list[dict[str, float]]:
        """Score ``G`` plans of this scene, each as ``score`` scores it alone (no previous frame).

        The map, the agents' observation, PDM-Closed's reference and the human's sub-scores
        are prepared once for the group; the ``G`` plans are simulated and their geometry and
        sub-scores computed in one batch beside the reference. Every sub-score but EP is a
        trajectory's own; EP is normalised for each plan against the reference alone, as
        NAVSIM scores a plan, so each result equals ``score(plan)``.
        """
        plans = np.asarray(trajectories, dtype=np.float64)
        if plans.ndim != 3 or plans.shape[1:] != (8, 3):
            raise ValueError(f"trajectories must have shape (G, 8, 3), got {plans.shape}")
        if not np.isfinite(plans).all():
            raise ValueError("trajectories contain NaN or Inf poses")
        keys = score_keys(self.version)
        if not self.judged:
            return [dict.fromkeys(keys, math.nan) for _ in plans]
        if self._reference is None:
            self._plan_reference()
        plan_states = self.simulate(plan_to_reference(plans))
        states = np.concatenate([self._reference_states[None], plan_states])
        result = evaluate_states(states, self.map, self.observation, self.version, self.history, self.cfg)
        multiplicative = np.prod([result[k] for k in MULTIPLICATIVE[self.version]], axis=0)
        human = self.human_scores if human_penalty_filter else {}
        out = []
        for g in range(len(plans)):
            pair = [0, g + 1]
            values = {k: float(result[k][g + 1]) for k in keys if k in result}
            values["ego_progress"] = float(
                _ego_progress(result["raw_progress"][pair], multiplicative[pair], self.version, self.cfg)[1]
            )
            for key in keys:
                if human and (key in MULTIPLICATIVE[self.version] or key in _weights(self.version, self.cfg)):
                    if key != "two_frame_extended_comfort" and human.get(key, 1.0) == 0.0:
                        values[key] = 1.0
            if self.version == "v2":
                values["two_frame_extended_comfort"] = math.nan
            values = finalise(values, self.version, self.cfg)
            out.append({k: values[k] for k in keys})
        return out


def _as_plan(trajectory) -> np.ndarray:
    plan = np.asarray(trajectory, dtype=np.float64)
    if plan.shape != (8, 3):
        raise ValueError(
            f"trajectory must have shape (8, 3) of ego-frame (x, y, heading) poses, got {plan.shape}"
        )
    if not np.isfinite(plan).all():
        raise ValueError("trajectory contains NaN or Inf poses")
    return plan


def _decoded(scene: Mapping) -> dict:
    from read_vla.data.schema import decode_row

    missing = [c for c in ("trajectory", "ego_velocity", "ego_acceleration", "agents") if c not in scene]
    if missing:
        raise ValueError(
            f"scene {scene.get('token', '?')!r} lacks field(s) {', '.join(missing)} the PDM score needs"
        )
    return decode_row({k: scene[k] for k in PDM_COLUMNS if k in scene})


def score_scene(
    trajectory,
    scene: Mapping,
    version: str = "v1",
    human_penalty_filter: bool = True,
    previous: tuple[np.ndarray, Mapping] | None = None,
) -> dict[str, float]:
    """Score one plan on one scene with NAVSIM's PDM score.

    Args:
        trajectory: ``(8, 3)`` ego-frame poses at 0.5 .. 4 s.
        scene: one dataset row (``read_vla.data.schema``; lists or numpy arrays).
        version: ``"v1"`` (PDMS) or ``"v2"`` (EPDMS).
        human_penalty_filter: NAVSIM's filter (sub-scores the logged human fails are set to 1).
        previous: ``(previous_plan, previous_row)`` of the frame 0.5 s earlier, for v2's EC.

    Returns:
        Every sub-score of the version, ``multiplicative_metrics_prod``, ``weighted_metrics``
        and ``score``; all NaN when the scene has no drivable-area polygons (not judged).
    """
    plan = _as_plan(trajectory)
    prepared = PreparedScene(_decoded(scene), version)
    before = None
    if previous is not None:
        before = (_as_plan(previous[0]), PreparedScene(_decoded(previous[1]), version))
    return prepared.score(plan, human_penalty_filter, before)


def score_group(
    trajectories, scene: Mapping, version: str = "v1", human_penalty_filter: bool = True
) -> list[dict[str, float]]:
    """Score ``G`` plans of one scene (e.g. a policy's samples) with NAVSIM's PDM score.

    Each result equals ``score_scene(trajectories[g], scene, ...)``; the scene's map, agents
    and PDM-Closed reference are prepared once for the group (``PreparedScene.score_group``).

    Args:
        trajectories: ``(G, 8, 3)`` ego-frame poses at 0.5 .. 4 s.
        scene: one dataset row.
        version: ``"v1"`` (PDMS) or ``"v2"`` (EPDMS, without the two-frame comfort term).
        human_penalty_filter: NAVSIM's filter.
    """
    return PreparedScene(_decoded(scene), version).score_group(trajectories, human_penalty_filter)


# ---------------------------------------------------------------------------- datasets
@dataclass
class ScoreTable:
    """Per-scene PDM scores: ``tokens`` and one ``(N,)`` array per key."""

    version: str
    tokens: list[str]
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.tokens)

    def means(self) -> dict[str, float]:
        """Mean of every column over the scenes where it is defined (``score``: mean of per-scene scores)."""
        out = {}
        for key, values in self.columns.items():
            judged = ~np.isnan(values)
            out[key] = float(values[judged].mean()) if judged.any() else math.nan
        out["num_scenes"] = len(self.tokens)
        out["num_judged"] = int((~np.isnan(self.columns["score"])).sum()) if self.tokens else 0
        return out

    def rows(self) -> list[dict]:
        return [
            {"token": token, **{k: float(v[i]) for k, v in self.columns.items()}}
            for i, token in enumerate(self.tokens)
        ]

    def to_csv(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write one row per scene (atomically); refuses to replace an existing file unless asked."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as tmp, tmp.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=["token", *self.columns])
            writer.writeheader()
            writer.writerows(self.rows())
        return path


def _previous_index(rows: Sequence[Mapping]) -> list[int | None]:
    """For each row, the row of the same log 0.5 s earlier (adjacent within 0.55 s), else ``None``."""
    by_log: dict[str, list[tuple[int, int]]] = {}
    for i, row in enumerate(rows):
        by_log.setdefault(str(row.get("log_name", "")), []).append((int(row.get("timestamp", 0)), i))
    previous: list[int | None] = [None] * len(rows)
    for entries in by_log.values():
        entries.sort()
        for (t0, i0), (t1, i1) in zip(entries, entries[1:]):
            if 0 < t1 - t0 <= config.ADJACENT_GAP_S * 1e6:
                previous[i1] = i0
    return previous


def _score_chunk(args) -> list[dict[str, float]]:
    items, version, human_penalty_filter = args
    out = []
    for row, plan, previous in items:
        scene = PreparedScene(row, version)
        before = None if previous is None else (previous[0], PreparedScene(previous[1], version))
        out.append(scene.score(plan, human_penalty_filter, before))
    return out


def score_dataset(
    plans,
    dataset,
    version: str = "v1",
    num_proc: int = 1,
    human_penalty_filter: bool = True,
    progress: bool = True,
) -> ScoreTable:
    """Score a planner's plans on every scene of a dataset.

    Args:
        plans: ``{token: (8, 3)}`` or an ``(N, 8, 3)`` array in dataset order.
        dataset: a scene ``datasets.Dataset`` (only the scoring columns are read, never images)
            or a sequence of rows.
        version: ``"v1"`` or ``"v2"``; for v2 each scene's previous frame (same ``log_name``,
            0.5 s earlier) gives EC when the dataset holds it and ``plans`` covers it.
        num_proc: worker processes (spawned, safe after torch).
        progress: show a tqdm bar.

    Returns:
        A ``ScoreTable``; its ``means()["score"]`` is the benchmark figure.
    """
    _check_version(version)
    if hasattr(dataset, "select_columns"):
        dataset = dataset.select_columns([c for c in PDM_COLUMNS if c in dataset.column_names])
    rows = [_decoded(row) for row in dataset]
    tokens = [str(row["token"]) for row in rows]
    if isinstance(plans, Mapping):
        missing = [t for t in tokens if t not in plans]
        if missing:
            raise ValueError(
                f"no plan for {len(missing)} scene(s), e.g. {missing[0]!r}; plans must cover every token"
            )
        plan_list = [_as_plan(plans[t]) for t in tokens]
    else:
        array = np.asarray(plans, dtype=np.float64)
        if array.shape != (len(rows), 8, 3):
            raise ValueError(f"plans must have shape ({len(rows)}, 8, 3) in dataset order, got {array.shape}")
        plan_list = [_as_plan(p) for p in array]
    previous = _previous_index(rows) if version == "v2" else [None] * len(rows)
    items = [
        (row, plan, None if j is None else (plan_list[j], rows[j]))
        for row, plan, j in zip(rows, plan_list, previous)
    ]
    chunk = max(1, min(64, len(items) // max(1, 4 * num_proc)))
    chunks = [(items[i : i + chunk], version, human_penalty_filter) for i in range(0, len(items), chunk)]
    from tqdm.auto import tqdm

    bar = tqdm(total=len(items), desc=f"PDM {version}", disable=not progress, unit="scene")
    results: list[dict[str, float]] = []
    if num_proc > 1 and len(chunks) > 1:
        with start_pool(multiprocessing.get_context("spawn"), num_proc) as pool:
            for part in pool.imap(_score_chunk, chunks):
                results.extend(part)
                bar.update(len(part))
    else:
        for args in chunks:
            part = _score_chunk(args)
            results.extend(part)
            bar.update(len(part))
    bar.close()
    keys = score_keys(version)
    columns = {k: np.array([r[k] for r in results], dtype=np.float64) for k in keys}
    return ScoreTable(version, tokens, columns)
