"""What ``read-vla evaluate`` and ``read-vla refine`` share: their options' checks, and one
pass of a field (the model's or the rule-based one) over a split's scenes.

This joins the model, the data and the scorer (``read_vla.eval`` never imports the model);
heavy imports happen inside the functions so ``read-vla --help`` stays fast.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

from read_vla.errors import CLIError

# Columns the rule-based field reads: images are never decoded for it.
FIELD_COLUMNS = ("token", "agents", "non_drivable")


class _RenamedVersion(argparse.Action):
    """``--version`` of a subcommand: renamed, because ``read-vla --version`` is the program's."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(
            "--version is now --pdm-version (v1 or v2, the PDM score); "
            "read-vla --version prints the program's version"
        )


def add_pdm_version(p, help_text: str) -> None:
    p.add_argument("--pdm-version", dest="version", choices=("v1", "v2"), default="v1", help=help_text)
    p.add_argument("--version", nargs="?", action=_RenamedVersion, help=argparse.SUPPRESS)


def add_threshold(p) -> None:
    threshold = p.add_mutually_exclusive_group()
    threshold.add_argument(
        "--rho", type=float, default=None, help="refine plans whose mean risk exceeds this (default: 0.1)"
    )
    threshold.add_argument(
        "--rho-quantile",
        type=float,
        default=None,
        metavar="Q",
        help="refine plans whose mean risk exceeds the Q-quantile of their scene's own field "
        "(a threshold relative to the field's scale, for learned fields whose floor is not 0)",
    )


# ---------------------------------------------------------------------------- checks
def check_positive(value, name: str, allow_none: bool = False, minimum: int = 1) -> None:
    if value is None and allow_none:
        return
    if value is None or value < minimum:
        raise CLIError(f"{name} must be an integer >= {minimum}, got {value}")


def refine_config(rho, rho_quantile=None):
    from read_vla.refine import RefineConfig

    flag = "--rho-quantile" if rho_quantile is not None else "--rho"
    settings = {"rho": rho} if rho is not None else {}
    if rho_quantile is not None:
        settings["rho_quantile"] = rho_quantile
    try:
        return RefineConfig(**settings)
    except ValueError as error:
        raise CLIError(f"{flag}: {error}") from None


def threshold_text(refine) -> str:
    if refine.rho_quantile is not None:
        return f"mean risk > the {refine.rho_quantile:g}-quantile of the scene's field"
    return f"mean risk > rho = {refine.rho:g}"


def check_model(path, flag: str = "--model") -> Path | None:
    if path is None:
        return None
    path = Path(path)
    if not (path / "config.json").is_file():
        raise CLIError(f"{flag} {path}: not a planner checkpoint (no config.json)")
    return path


def load_split(data, split: str | None):
    """``(dataset, split name)``; without ``split``: ``test``, or the dataset's only split."""
    from read_vla.data.io import load_scenes

    try:
        if split is None:
            splits, _ = load_scenes(data)
            if "test" in splits:
                split = "test"
            elif len(splits) == 1:
                split = next(iter(splits))
            else:
                raise CLIError(f"{data} has no split 'test'; it has {', '.join(splits)}: pass --split NAME")
            dataset = splits[split]
        else:
            dataset, _ = load_scenes(data, split)
    except KeyError as error:  # the message names the splits there are
        raise CLIError(str(error.args[0]) if error.args else str(error)) from None
    except (FileNotFoundError, NotADirectoryError, ValueError) as error:
        raise CLIError(str(error).splitlines()[0]) from None
    if len(dataset) == 0:
        raise CLIError(f"split {split!r} of {data} is empty")
    return dataset, split


@dataclass
class _Chunk:
    """What one pass over a chunk of scenes yields: a field and, for the model, its plans."""

    field: object  # GaussianRiskField of batch B
    seconds: float  # time to make the field (and plans)
    trajectories: object = None  # (B, K, 3) numpy, the model's choice
    proposals: object = None  # (B, M, K, 3) numpy
    selected: object = None  # (B, K, 3) numpy, the field-selected proposal (--field-select)


class ModelSource:
    """The learned field (and the model's plans) of scene rows, one forward pass per chunk."""

    name = "model"
    needs_images = True

    def __init__(self, checkpoint: Path, device: str, base, select_margin: float | None = None):
        from read_vla.planner import Planner

        self.select_margin = select_margin
        self.has_field = None  # known once loaded: False for a model trained with beta_field = 0
        try:
            self.planner = Planner.from_pretrained(checkpoint, device=device, base_model_name_or_path=base)
        except (FileNotFoundError, ValueError, OSError) as error:
            raise CLIError(f"{checkpoint}: {str(error).splitlines()[0]}") from None
        self.has_field = self.planner.model.config.uses_field

    def __call__(self, rows) -> _Chunk:
        import torch

        planner = self.planner
        started = time.perf_counter()
        try:
            batch = planner.collator(rows)
        except ValueError as error:
            raise CLIError(str(error).splitlines()[0]) from None
        batch = {key: value.to(planner.device) for key, value in batch.items()}
        with torch.no_grad():
            output = planner.model(**batch)
        # beta_field = 0: plans without a field (no risks, no refinement, no field selection)
        field = planner.model.risk_field(output) if self.has_field else None
        trajectories = output.trajectory.float().cpu().numpy()
        proposals = output.proposals.float().cpu().numpy()
        selected = None
        if self.select_margin is not None:
            from read_vla.selection import field_select

            choice = field_select(output.proposals, output.scores, field, self.select_margin)
            selected = choice.trajectories.float().cpu().numpy()
        return _Chunk(field, time.perf_counter() - started, trajectories, proposals, selected)


class RuleBasedSource:
    """The rule-based field of scene rows (agents and the non-drivable raster)."""

    name = "rule_based"
    needs_images = False

    def __call__(self, rows) -> _Chunk:
        from read_vla.data.field_inputs import agent_inputs, stored_non_drivable
        from read_vla.field import FieldGrid
        from read_vla.field.rule_based import rule_based_field

        started = time.perf_counter()
        grid = FieldGrid()
        boxes, valid, velocities = agent_inputs(rows, grid.num_slices)
        field = rule_based_field(grid, boxes, valid, velocities, stored_non_drivable(rows))
        return _Chunk(field, time.perf_counter() - started)


def dataset_rows(dataset, indices, needs_images: bool):
    columns = None if needs_images else [c for c in FIELD_COLUMNS if c in dataset.column_names]
    subset = dataset.select(indices)
    if columns is not None:
        subset = subset.select_columns(columns)
    return [subset[i] for i in range(len(subset))]


def _risk(field, trajectories):
    """``(B, K)`` risk at every pose of numpy ``(B, K, 3)`` on ``field``."""
    import torch

    from read_vla.refine import trajectory_risk

    device = field.weight.device
    positions = torch.as_tensor(trajectories[..., :2], dtype=torch.float32, device=device)[:, None]
    with torch.no_grad():
        return trajectory_risk(field, positions)[:, 0].cpu().numpy()


SELECTED = "model+field_select"


def _refine_chunk(chunk, chunk_plans: dict, names: list[str], refine):
    """Every planner's trajectory of each scene refined on the chunk's field, in one batch.

    Each trajectory is one candidate of a batched refinement ``(B, P, K, 3)``, optimised on its
    own as one at a time would be; float64 in, so trajectories left alone come back bit for bit.
    Returns ``(after (B, P, K, 3), refined flags (B, P), seconds)``.
    """
    import numpy as np
    import torch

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
        runs: planner name -> ``PlannerRun`` with trajectories, completed in place with risks;
            a ``model`` entry with ``trajectories=None`` is filled with the model's plans, and a
            ``model+field_select`` one with the field-selected proposals (``read_vla.selection``).

    Returns:
        ``(refined, proposals)``: planner name -> ``PlannerRun`` of the refined planner (empty
        without ``refine``), and the model's ``(N, M, K, 3)`` proposals (or ``None``).
    """
    import numpy as np
    from tqdm.auto import tqdm

    from read_vla.eval.report import PlannerRun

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
    has_field = getattr(source, "has_field", True)
    for name, run in runs.items():
        run.terminal_risk, run.mean_risk = (terminal[name], mean[name]) if has_field else (None, None)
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


# ---------------------------------------------------------------------------- evaluate
