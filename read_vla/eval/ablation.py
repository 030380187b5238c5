"""The ablation report's arithmetic: a run's metrics, means and intervals, paired differences, tables.

``recipes/ablate.py`` trains and scores the variants; this module reads their folders and
turns them into the report (``ablation.json``, ``ablation.md``). A run folder holds the
recipe's ``eval_results.json`` (the input checks) and ``evaluate/`` (``read-vla evaluate``'s
``eval_results.json`` and per-scene ``scores.csv``).

Intervals: with two or more seeds, Student-t intervals over the seeds (for the paired
differences: over the per-seed differences, same seed, same scenes); with one seed, over the
scenes (the scene-to-scene spread only, which ignores training noise).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from read_vla.errors import ReadVLAError
from read_vla.eval.report import risk_failure_auroc

# Metric name -> (where it comes from, label in the tables). "evaluate": read-vla evaluate's
# row of the planner; "scores": from its per-scene rows in scores.csv; "recipe": the
# recipe's eval_results.json (input checks).
METRICS = {
    "pdms": ("evaluate", "PDMS"),
    "no_at_fault_collisions": ("evaluate", "NC"),
    "drivable_area_compliance": ("evaluate", "DAC"),
    "ego_progress": ("evaluate", "EP"),
    "time_to_collision_within_bound": ("evaluate", "TTC"),
    "comfort": ("evaluate", "C"),
    "ade": ("evaluate", "ADE"),
    "fde": ("evaluate", "FDE"),
    "collision_rate": ("evaluate", "coll."),
    "offroad_rate": ("evaluate", "off-road"),
    "image_ade_ratio": ("recipe", "img ratio"),
    "command_following": ("recipe", "cmd"),
    "auroc_non_drivable": ("recipe", "AUROC ndr"),
    "auroc_agent": ("recipe", "AUROC agent"),
    "risk_failure_auroc": ("scores", "risk AUROC fail"),
}
# Per-scene columns of scores.csv for the paired differences.
PER_SCENE = {
    "pdms": "pdms",
    "no_at_fault_collisions": "no_at_fault_collisions",
    "drivable_area_compliance": "drivable_area_compliance",
    "ego_progress": "ego_progress",
    "time_to_collision_within_bound": "time_to_collision_within_bound",
    "comfort": "comfort",
    "ade": "ade",
    "fde": "fde",
    "collision_rate": "collision",
    "offroad_rate": "offroad",
}
PAPER_COLUMNS = ("pdms", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress")
PAPER_COLUMNS += ("time_to_collision_within_bound",)


class AblationReportError(ReadVLAError):
    """A run folder the report cannot use; the message names the folder and the fix."""


def read_json(path):
    """The JSON object in ``path``, or None when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------- statistics
def mean_interval(values) -> tuple[float, float]:
    """Mean and the half-width of its 95% Student-t interval (NaN half-width for one value)."""
    from scipy import stats

    values = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    if values.size == 0:
        return float("nan"), float("nan")
    mean = float(values.mean())
    if values.size < 2:
        return mean, float("nan")
    half = float(stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size))
    return mean, half


def paired_differences(seeds: dict, reference: dict, over_seeds: bool) -> dict:
    """Per metric: the mean of (variant - read) on the same seeds and scenes, and its interval.

    ``seeds`` and ``reference``: seed -> ``{"per_scene": ...}`` as ``run_metrics`` returns them.
    With ``over_seeds`` the interval is over the per-seed mean differences, else over the
    (seed, scene) pairs.
    """
    out = {}
    common = [s for s in seeds if s in reference]
    for metric in PER_SCENE:
        per_seed, per_scene = [], []
        for s in common:
            mine, theirs = seeds[s]["per_scene"], reference[s]["per_scene"]
            if mine["token"] != theirs["token"]:
                raise AblationReportError(f"seed {s}: the variant and read were scored on different scenes")
            diff = np.asarray(mine[metric]) - np.asarray(theirs[metric])
            diff = diff[~np.isnan(diff)]
            if diff.size:
                per_seed.append(float(diff.mean()))
                per_scene.extend(diff.tolist())
        if not per_seed:
            continue
        mean, half = mean_interval(per_seed) if over_seeds else mean_interval(per_scene)
        out[metric] = {
            "diff": mean,
            "ci95": half,  # over seeds (two or more), else over scenes
            "ci95_scenes": mean_interval(per_scene)[1],  # over every (seed, scene) pair
            "per_seed": per_seed,
            "num_seeds": len(per_seed),
        }
    return out


def summarize_variant(
    seeds: Mapping[int, dict], num_seeds: int, reference: Mapping[int, dict] | None
) -> dict:
    """Means and 95% half-widths of every metric over a variant's seeds, and its paired differences.

    ``seeds``: seed -> ``{"metrics": ..., "per_scene": ...}`` (``run_metrics``); ``num_seeds``:
    the seeds the suite asked for (one seed: intervals over the scenes); ``reference``: the
    same for ``read`` (None: no paired differences, as for ``read`` itself).
    """
    entry = {"runs": {str(s): v["metrics"] for s, v in seeds.items()}, "mean": {}, "ci95": {}, "paired": {}}
    for metric in METRICS:
        values = [v["metrics"].get(metric) for v in seeds.values()]
        if num_seeds > 1:
            mean, half = mean_interval(values)
        else:
            scene_values = [x for v in seeds.values() for x in v["per_scene"].get(metric, [])]
            mean = mean_interval(values)[0]
            half = mean_interval(scene_values)[1] if scene_values else float("nan")
        entry["mean"][metric], entry["ci95"][metric] = mean, half
    if reference:
        entry["paired"] = paired_differences(seeds, reference, num_seeds > 1)
    return entry


# ---------------------------------------------------------------------------- one run
def run_metrics(folder, planner: str) -> tuple[dict, dict]:
    """A run's metrics for one planner row, and its per-scene values (token order).

    ``folder`` is a run's output folder: the recipe's ``eval_results.json`` (the input checks)
    and ``evaluate/`` (``read-vla evaluate``'s ``eval_results.json`` and ``scores.csv``).
    """
    folder = Path(folder)
    evaluation_folder = folder / "evaluate"
    evaluation = read_json(evaluation_folder / "eval_results.json") or {}
    entry = evaluation.get("planners", {}).get(planner)
    if entry is None:
        raise AblationReportError(
            f"{evaluation_folder}/eval_results.json has no planner {planner!r}; rerun the suite with --resume "
            "after deleting that folder (it was scored without the row this variant needs)"
        )
    recipe = read_json(folder / "eval_results.json") or {}
    metrics = {}
    for metric, (source, _) in METRICS.items():
        if source == "evaluate":
            metrics[metric] = entry.get(metric)
    sensitivity = recipe.get("sensitivity", {}).get("model", {})
    quality = recipe.get("field", {}).get("model", {})
    metrics["image_ade_ratio"] = sensitivity.get("ade_ratio")
    metrics["command_following"] = recipe.get("planners", {}).get("model", {}).get("command_following")
    metrics["auroc_non_drivable"] = quality.get("auroc_non_drivable")
    metrics["auroc_agent"] = quality.get("auroc_agent")
    per_scene: dict[str, list[float]] = {m: [] for m in PER_SCENE}
    tokens, risk = [], []

    def number(cell) -> float:
        return float(cell) if cell not in ("", None) else float("nan")

    with open(evaluation_folder / "scores.csv", newline="") as file:
        for row in csv.DictReader(file):
            if row["planner"] != planner:
                continue
            tokens.append(row["token"])
            risk.append(number(row.get("mean_risk")))
            for metric, column in PER_SCENE.items():
                per_scene[metric].append(number(row.get(column)))
    per_scene["token"] = tokens
    # How well the field's risk along each plan ranks the plans that fail (None: no field).
    metrics["risk_failure_auroc"] = None
    if risk and not np.isnan(risk).all():
        value = risk_failure_auroc(risk, per_scene["collision_rate"], per_scene["offroad_rate"])
        metrics["risk_failure_auroc"] = None if math.isnan(value) else value
    return metrics, per_scene


def baseline_rows(folder) -> dict:
    """The baselines' rows of a run's ``read-vla evaluate`` (``evaluate/eval_results.json``)."""
    evaluation = read_json(Path(folder) / "evaluate" / "eval_results.json") or {}
    planners = evaluation.get("planners", {})
    return {
        name: {m: planners[name].get(m) for m, (source, _) in METRICS.items() if source == "evaluate"}
        for name in ("constant_velocity", "constant_acceleration", "expert")
        if name in planners
    }


# ---------------------------------------------------------------------------- tables
def _cell(mean, half, digits: int = 3) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "n/a"
    if half is None or (isinstance(half, float) and math.isnan(half)):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def format_markdown(report: dict) -> str:
    seeds = report["seeds"]
    lines = [
        f"# Ablation: suite {report['suite']}, {len(seeds)} seed(s) {seeds}",
        "",
        f"Preset `{report['config']}`, {report['steps']} steps of {report['batch']} scenes, extra settings "
        f"`{' '.join(report['settings']) or '-'}`. Mean and 95% interval ({report['interval']}). "
        f"Compute: {report['compute_seconds'] / 60:.1f} min of training and scoring.",
        "",
    ]
    if "+refine" in report["variants"] and report.get("refine_threshold"):
        lines += [f"`+refine` refines the plans with {report['refine_threshold']}.", ""]
    if report["missing"]:
        lines += [f"Not finished yet: {', '.join(report['missing'])}.", ""]
    world = report.get("world")
    if world:
        lines += [
            f"The test scenes ({world['num_scenes']}): within {world['distance']:g} m of the "
            f"constant-velocity path, {100 * world['agent']:.0f}% have an agent, {100 * world['edge']:.0f}% "
            f"a road edge, {100 * world['either']:.0f}% either (read_vla.eval.hazards).",
            "",
        ]
    names = list(METRICS)
    header = "| variant | " + " | ".join(METRICS[m][1] for m in names) + " |"
    lines += ["## Ours", "", header, "| --- |" + " ---: |" * len(names)]
    for name, entry in report["variants"].items():
        cells = [_cell(entry["mean"].get(m), entry["ci95"].get(m)) for m in names]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for name, values in report.get("baselines", {}).items():
        cells = [_cell(values.get(m), None) if m in values else "" for m in names]
        lines.append(f"| {name} (baseline) | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Paired against read (same seed, same scenes): variant - read",
        "",
        f"Mean difference and 95% interval ({report['interval']}); the last column lists the PDMS "
        "difference of each seed, and the interval over every (seed, scene) pair is in ablation.json "
        "(`ci95_scenes`).",
        "",
        "| variant | " + " | ".join(METRICS[m][1] for m in PER_SCENE) + " | PDMS by seed |",
        "| --- |" + " ---: |" * len(PER_SCENE) + " --- |",
    ]
    for name, entry in report["variants"].items():
        if not entry["paired"]:
            continue
        cells = []
        for m in PER_SCENE:
            pair = entry["paired"].get(m)
            cells.append("n/a" if pair is None else _cell(pair["diff"], pair["ci95"], 4))
        by_seed = entry["paired"].get("pdms", {}).get("per_seed", [])
        cells.append(", ".join(f"{d:+.4f}" for d in by_seed) or "n/a")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## The paper's rows (NAVSIM navtest; Tables 1, 3, 4, 5)",
        "",
        "| variant | paper row | " + " | ".join(METRICS[m][1] for m in PAPER_COLUMNS) + " |",
        "| --- | --- |" + " ---: |" * len(PAPER_COLUMNS),
    ]
    for name, entry in report["variants"].items():
        paper = entry["paper"]
        if paper:
            cells = [f"{paper[m]:.4f}" for m in PAPER_COLUMNS]
            lines.append(f"| {name} | {paper['table']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
