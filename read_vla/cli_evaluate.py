"""``read-vla evaluate`` and ``read-vla refine``: PDM scores of planners on a scene split.

``evaluate`` plans every scene with the baselines (and the model, with ``--model``), scores
them with NAVSIM's PDM score (``read_vla.eval.pdm``) and the open-loop metrics, and writes
into ``--out``::

    eval_results.json   means per planner (the score, every sub-score, ADE, FDE, rates, time)
    scores.csv          one row per scene and planner
    trajectories/<planner>.json         every planner's poses by scene token, the format
                                        ``read-vla refine --trajectories`` reads
    plots/subscores.png                 sub-score bars per planner
    plots/terminal_risk_survival.png    P(terminal risk > r) along each planner's trajectories
    plots/worst/NN_<token>.png          the worst-scored scenes: field, proposals, before/after

``--refine`` adds, for every planner, the same planner refined on the model's field (on the
rule-based field without a model): the paper's refinement of frozen planners.

``refine`` refines the trajectories of any planner in a file (JSON keyed by scene token, or
a NAVSIM submission pickle, read without executing it) and writes them in the same layout.

This module joins the model, the data and the scorer (``read_vla.eval`` never imports the
model); heavy imports happen inside the functions so ``read-vla --help`` stays fast.
"""

from __future__ import annotations

import argparse
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from read_vla.cli import CLIError

DEFAULT_BASELINES = "constant_velocity,constant_acceleration,expert"
# Columns the rule-based field reads: images are never decoded for it.
FIELD_COLUMNS = ("token", "agents", "non_drivable")


# ---------------------------------------------------------------------------- arguments
def add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="score the model and baselines with NAVSIM's PDM score; write eval_results.json, scores.csv, plots",
    )
    p.add_argument("--data", required=True, help="scene dataset folder a data_prep builder wrote")
    p.add_argument(
        "--split", default=None, help="split to score (default: test, or the dataset's only split)"
    )
    p.add_argument(
        "--model", default=None, help="planner checkpoint directory (omit to score baselines only)"
    )
    p.add_argument(
        "--baselines",
        default=DEFAULT_BASELINES,
        help=f"comma-separated planners scored beside the model (default {DEFAULT_BASELINES}; '' for none)",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="also score every planner refined on the model's field (rule-based field without --model)",
    )
    _add_threshold(p)
    p.add_argument(
        "--field-select",
        type=float,
        default=None,
        metavar="MARGIN",
        help="also score model+field_select: the lowest-risk proposal among those whose score "
        "probability is within MARGIN of the best's (read_vla.selection; needs --model)",
    )
    _add_pdm_version(p, "v1: PDMS (default); v2: EPDMS")
    p.add_argument(
        "--no-human-filter",
        action="store_true",
        help="do not forgive sub-scores the logged expert itself fails (NAVSIM's human-penalty filter)",
    )
    p.add_argument("--num-proc", type=int, default=1, help="processes of the PDM scorer (default 1)")
    p.add_argument("--limit", type=int, default=None, help="score only the first N scenes of the split")
    p.add_argument("--batch-size", type=int, default=8, help="scenes per model forward pass (default 8)")
    p.add_argument(
        "--num-worst", type=int, default=4, help="worst-scored scenes to draw (default 4; 0: none)"
    )
    p.add_argument("--device", default="cpu", help="torch device of the model (default cpu)")
    p.add_argument("--base", default=None, help="where the base model of an adapter checkpoint lives")
    p.add_argument("--out", required=True, help="folder to write (must not exist unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_refine(sub) -> None:
    p = sub.add_parser(
        "refine",
        help="refine any planner's trajectories (JSON by token or a NAVSIM submission) on a risk field",
    )
    p.add_argument("--trajectories", required=True, help=".json {token: 8 x [x, y, heading]} or NAVSIM .pkl")
    p.add_argument("--data", required=True, help="scene dataset folder holding the trajectories' scenes")
    p.add_argument(
        "--split", default=None, help="split holding the scenes (default: test, or the dataset's only split)"
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--field-model", default=None, help="planner checkpoint whose learned field is used")
    source.add_argument(
        "--rule-based-field",
        action="store_true",
        help="use the hand-designed field (read_vla.field.rule_based)",
    )
    _add_threshold(p)
    _add_pdm_version(p, "the PDM score reported before and after: v1 PDMS (default), v2 EPDMS")
    p.add_argument("--num-proc", type=int, default=1, help="processes of the PDM scorer (default 1)")
    p.add_argument("--batch-size", type=int, default=8, help="scenes per forward pass (default 8)")
    p.add_argument("--device", default="cpu", help="torch device of --field-model (default cpu)")
    p.add_argument("--base", default=None, help="where the base model of an adapter checkpoint lives")
    p.add_argument("--out", required=True, help="file to write (.json or .pkl, any of the two)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


class _RenamedVersion(argparse.Action):
    """``--version`` of a subcommand: renamed, because ``read-vla --version`` is the program's."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(
            "--version is now --pdm-version (v1 or v2, the PDM score); "
            "read-vla --version prints the program's version"
        )


def _add_pdm_version(p, help_text: str) -> None:
    p.add_argument("--pdm-version", dest="version", choices=("v1", "v2"), default="v1", help=help_text)
    p.add_argument("--version", nargs="?", action=_RenamedVersion, help=argparse.SUPPRESS)


def _add_threshold(p) -> None:
    threshold = p.add_mutually_exclusive_group()
    threshold.add_argument(
        "--rho", type=float, default=None, help="refine plans whose mean risk exceeds this (default 0.1)"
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
def _positive(value, name: str, allow_none: bool = False, minimum: int = 1) -> None:
    if value is None and allow_none:
        return
    if value is None or value < minimum:
        raise CLIError(f"{name} must be an integer >= {minimum}, got {value}")


def _refine_config(rho, rho_quantile=None):
    from read_vla.refine import RefineConfig

    flag = "--rho-quantile" if rho_quantile is not None else "--rho"
    settings = {"rho": rho} if rho is not None else {}
    if rho_quantile is not None:
        settings["rho_quantile"] = rho_quantile
    try:
        return RefineConfig(**settings)
    except ValueError as error:
        raise CLIError(f"{flag}: {error}") from None


def _threshold_text(refine) -> str:
    if refine.rho_quantile is not None:
        return f"mean risk > the {refine.rho_quantile:g}-quantile of the scene's field"
    return f"mean risk > rho = {refine.rho:g}"


def _check_model(path, flag: str = "--model") -> Path | None:
    if path is None:
        return None
    path = Path(path)
    if not (path / "config.json").is_file():
        raise CLIError(f"{flag} {path}: not a planner checkpoint (no config.json)")
    return path


def _load_split(data, split: str | None):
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


def _baseline_names(text: str) -> list[str]:
    from read_vla.eval import BASELINES

    names = [name.strip() for name in text.split(",") if name.strip()]
    allowed = [*sorted(BASELINES), "expert"]
    for name in names:
        if name not in allowed:
            raise CLIError(f"--baselines: unknown planner {name!r}; available: {', '.join(allowed)}")
    if len(set(names)) != len(names):
        raise CLIError(f"--baselines lists a planner twice: {text!r}")
    return names


def _check_out_folder(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise CLIError(f"--out {out} exists; pass --overwrite to replace it")
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} is a file; give a folder")


# ---------------------------------------------------------------------------- fields
@dataclass
class _Chunk:
    """What one pass over a chunk of scenes yields: a field and, for the model, its plans."""

    field: object  # GaussianRiskField of batch B
    seconds: float  # time to make the field (and plans)
    trajectories: object = None  # (B, K, 3) numpy, the model's choice
    proposals: object = None  # (B, M, K, 3) numpy
    selected: object = None  # (B, K, 3) numpy, the field-selected proposal (--field-select)


class _ModelSource:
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


class _RuleBasedSource:
    """The rule-based field of scene rows (agents and the non-drivable raster)."""

    name = "rule_based"
    needs_images = False

    def __call__(self, rows) -> _Chunk:
        from read_vla.data.rule_based import agent_inputs, stored_non_drivable
        from read_vla.field import FieldGrid
        from read_vla.field.rule_based import rule_based_field

        started = time.perf_counter()
        grid = FieldGrid()
        boxes, valid, velocities = agent_inputs(rows, grid.num_slices)
        field = rule_based_field(grid, boxes, valid, velocities, stored_non_drivable(rows))
        return _Chunk(field, time.perf_counter() - started)


def _rows(dataset, indices, needs_images: bool):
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
    import torch
    from tqdm.auto import tqdm

    from read_vla.eval.report import PlannerRun
    from read_vla.refine import refine_trajectories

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
            chunk = source(_rows(dataset, indices, source.needs_images))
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
                # Every planner's trajectory of a scene is one candidate of one batched
                # refinement (B, P, K, 3): each is optimised on its own, as one at a time would.
                # float64 in: trajectories left alone come back bit for bit.
                stacked = np.stack([chunk_plans[name] for name in runs], axis=1)
                started = time.perf_counter()
                result = refine_trajectories(
                    torch.as_tensor(stacked, dtype=torch.float64, device=chunk.field.weight.device),
                    chunk.field,
                    refine,
                )
                seconds = time.perf_counter() - started
                after_all = result.trajectories.detach().double().cpu().numpy()  # (B, P, K, 3)
                flags = result.refined.cpu().numpy()  # (B, P)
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
def _baseline_runs(names, scenes) -> dict:
    import numpy as np

    from read_vla.eval import baseline_trajectories
    from read_vla.eval.report import PlannerRun

    runs = {}
    for name in names:
        if name == "expert":
            runs[name] = PlannerRun(name, np.stack([s.trajectory for s in scenes]).astype(np.float64))
            continue
        started = time.perf_counter()
        plans = baseline_trajectories([name], scenes)[name]
        runs[name] = PlannerRun(name, plans, plan_seconds=time.perf_counter() - started)
    return runs


def _score_text(report, planner: str, index: int) -> str:
    from read_vla.eval.report import SUBSCORE_ABBREVIATIONS

    values = report.per_scene[planner]
    parts = [f"{report.score.upper()} {values[report.score][index]:.2f}"]
    for name in report.subscores:
        value = values[name][index]
        if value == value:  # not NaN
            parts.append(f"{SUBSCORE_ABBREVIATIONS.get(name, name)} {value:.2f}")
    return " ".join(parts)


def _draw_worst(report, dataset, source, primary: str, refine, count: int, folder: Path) -> list[Path]:
    """BEV pictures of the ``count`` worst-scored scenes of ``primary``."""
    import numpy as np
    import torch

    from read_vla.eval.metrics import ego_boxes
    from read_vla.refine import refine_trajectories
    from read_vla.viz.scores import plot_scene_review

    indices = report.worst_scenes(primary, count)
    if not indices:
        return []
    rows = _rows(dataset, indices, source.needs_images)
    chunk = source(rows)
    written = []
    before = report.runs[primary].trajectories[indices]
    after_run = report.runs.get(f"{primary}+refine")
    if after_run is not None:
        after = after_run.trajectories[indices]
    else:  # refine for the picture alone
        result = refine_trajectories(
            torch.as_tensor(before, dtype=torch.float64, device=chunk.field.weight.device),
            chunk.field,
            refine,
        )
        after = result.trajectories.double().cpu().numpy()
    expert = report.runs["expert"].trajectories[indices] if "expert" in report.runs else None
    for place, (n, row) in enumerate(zip(indices, rows)):
        agents = row["agents"]
        T = chunk.field.grid.num_slices
        boxes = np.asarray(agents["boxes"], dtype=np.float32).reshape(-1, T + 1, 5)[:, 1:].transpose(1, 0, 2)
        valid = np.asarray(agents["valid"], dtype=bool).reshape(-1, T + 1)[:, 1:].T
        velocities = np.asarray(agents["velocity"], dtype=np.float32).reshape(-1, 2)
        raster = np.asarray(row["non_drivable"], dtype=bool)
        grid = chunk.field.grid
        trajectories = {f"{primary} (before)": before[place]}
        if not np.allclose(after[place], before[place]):
            trajectories[f"{primary} refined (after)"] = after[place]
        if expert is not None:
            trajectories["expert"] = expert[place]
        token = report.tokens[n]
        field_name = "learned field" if source.name == "model" else "rule-based field"
        title = f"{token} ({field_name}): {primary} {_score_text(report, primary, n)}"
        if after_run is not None:
            title += f"\nrefined: {_score_text(report, after_run.name, n)}"
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in token)[:60]
        path = folder / f"{place + 1:02d}_{safe}.png"
        footprints = {
            label: ego_boxes(torch.as_tensor(trajectory, dtype=torch.float64)).numpy()
            for label, trajectory in trajectories.items()
        }
        plot_scene_review(
            chunk.field[place],
            trajectories,
            proposals=None if chunk.proposals is None else chunk.proposals[place],
            ego_boxes=footprints,
            agents=boxes if boxes.shape[1] else None,
            agent_valid=valid if boxes.shape[1] else None,
            agent_velocities=velocities if boxes.shape[1] else None,
            non_drivable=raster if raster.shape == (grid.height, grid.width) else None,
            title=title,
            out=path,
        )
        written.append(path)
    return written


def _write_plots(report, folder: Path, refine) -> list[Path]:
    from read_vla.eval.report import SUBSCORE_ABBREVIATIONS
    from read_vla.viz.scores import plot_risk_survival, plot_subscores

    folder.mkdir(parents=True, exist_ok=True)
    columns = [*report.subscores, report.score]
    labels = {**SUBSCORE_ABBREVIATIONS, report.score: report.score.upper()}
    means = {name: report.means(name) for name in report.per_scene}
    written = [
        plot_subscores(
            means,
            columns,
            labels,
            title=f"{report.score.upper()} and its sub-scores ({len(report.tokens)} scenes)",
            out=folder / "subscores.png",
        )
    ]
    risks = {name: run.terminal_risk for name, run in report.runs.items() if run.terminal_risk is not None}
    if risks:
        field = "learned field" if "model" in report.runs else "rule-based field"
        written.append(
            plot_risk_survival(
                risks,
                rho=refine.rho if refine is not None and refine.rho_quantile is None else None,
                highlight="model" if "model" in risks else None,
                title=f"Terminal risk on the {field} ({len(report.tokens)} scenes)",
                out=folder / "terminal_risk_survival.png",
            )
        )
    return written


def _commit_folder(work: Path, out: Path) -> None:
    """Move the finished ``work`` folder to ``out``, replacing an old ``out`` only at the end."""
    from read_vla.files import honour_umask

    honour_umask(work)
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{int(time.time())}")
        out.rename(old)
    work.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def run_evaluate(args) -> None:
    import numpy as np

    from read_vla.eval import scenes_from_dataset
    from read_vla.eval.report import PlannerRun, score_planners
    from read_vla.eval.trajectory_files import write_trajectory_file
    from read_vla.files import temporary_dir

    out = Path(args.out)
    _check_out_folder(out, args.overwrite)
    _positive(args.num_proc, "--num-proc")
    _positive(args.limit, "--limit", allow_none=True)
    _positive(args.batch_size, "--batch-size")
    _positive(args.num_worst, "--num-worst", minimum=0)
    names = _baseline_names(args.baselines)
    model = _check_model(args.model)
    if args.field_select is not None:
        if model is None:
            raise CLIError("--field-select needs --model (it chooses among the model's proposals)")
        if not 0.0 <= args.field_select <= 1.0:
            raise CLIError(f"--field-select: the margin must lie in [0, 1], got {args.field_select}")
    if model is None and not names:
        raise CLIError("nothing to score: give --model or at least one planner in --baselines")
    refine = _refine_config(args.rho, args.rho_quantile) if (args.refine or args.num_worst) else None
    progress = not args.quiet

    dataset, args.split = _load_split(args.data, args.split)
    if args.limit is not None and args.limit < len(dataset):
        dataset = dataset.select(range(args.limit))
    scenes = scenes_from_dataset(dataset)
    runs = _baseline_runs(names, scenes)
    source = None
    if model is not None:
        source = _ModelSource(model, args.device, args.base, args.field_select)
        if not source.has_field:
            needs = [
                flag
                for flag, on in (("--refine", args.refine), ("--field-select", args.field_select is not None))
                if on
            ]
            if needs:
                raise CLIError(
                    f"{' and '.join(needs)}: {model} was trained with beta_field = 0 and has no risk field; "
                    "score it without them (or refine on the rule-based field with read-vla refine)"
                )
        runs = {"model": PlannerRun("model", None), **runs}
        if args.field_select is not None:
            runs = {"model": runs.pop("model"), SELECTED: PlannerRun(SELECTED, None), **runs}
    elif args.refine or args.num_worst:
        source = _RuleBasedSource()
    refined = {}
    if source is not None and (model is not None or args.refine):
        refined, _ = field_pass(
            dataset,
            source,
            runs,
            refine if args.refine else None,
            args.batch_size,
            progress,
            desc="model" if model is not None else "rule-based field",
        )
    ordered = []
    for name, run in runs.items():
        ordered.append(run)
        if name in refined:
            ordered.append(refined[name])
    try:
        report = score_planners(
            ordered,
            scenes,
            dataset,
            version=args.version,
            num_proc=args.num_proc,
            human_penalty_filter=not args.no_human_filter,
            progress=progress,
        )
    except ValueError as error:
        raise CLIError(str(error).splitlines()[0]) from None

    out.parent.mkdir(parents=True, exist_ok=True)
    work = temporary_dir(f".{out.name}.", out.parent)
    try:
        metadata = {
            "data": str(args.data),
            "split": args.split,
            "model": None if model is None else str(model),
            "human_penalty_filter": not args.no_human_filter,
        }
        if args.refine:
            metadata["refinement_field"] = source.name
            metadata["rho"] = refine.rho if refine.rho_quantile is None else None
            metadata["rho_quantile"] = refine.rho_quantile
        report.write_json(work / "eval_results.json", **metadata)
        report.write_csv(work / "scores.csv")
        for run in ordered:
            poses = dict(zip(report.tokens, run.trajectories))
            write_trajectory_file(work / "trajectories" / f"{run.name}.json", poses)
        _write_plots(report, work / "plots", refine if args.refine else None)
        primary = "model" if model is not None else names[0]
        if args.num_worst and source is not None and not getattr(source, "has_field", True):
            print(f"note: {model} has no risk field (beta_field = 0); no worst-scene pictures drawn")
        elif args.num_worst and source is not None:
            _draw_worst(report, dataset, source, primary, refine, args.num_worst, work / "plots" / "worst")
        _commit_folder(work, out)
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
    print(
        f"{report.score.upper()} ({args.version}) on {len(scenes)} scenes of split {args.split!r} of {args.data}"
    )
    print(report.table())
    results = report.results()
    for base, pair in results.get("refinement", {}).items():
        score = report.score
        print(
            f"refined {base}: {score.upper()} {pair[f'{score}_before']:.3f} -> {pair[f'{score}_after']:.3f} "
            f"({pair['refined_scenes']} of {len(scenes)} trajectories with {_threshold_text(refine)})"
        )
    if "expert" in report.per_scene:
        expert = float(np.nanmean(report.per_scene["expert"][report.score]))
        print(f"expert {report.score.upper()} {expert:.3f} (sanity row: the logged drive)")
    print(f"wrote {out}/eval_results.json, scores.csv and plots/")


# ---------------------------------------------------------------------------- refine
def run_refine(args) -> None:
    import numpy as np

    from read_vla.eval import scenes_from_dataset
    from read_vla.eval.report import PlannerRun, score_planners, trajectories_by_token
    from read_vla.eval.trajectory_files import (
        TrajectoryFileError,
        file_format,
        read_trajectory_file,
        write_trajectory_file,
    )

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise CLIError(f"--out {out} exists; pass --overwrite to replace it")
    try:
        file_format(out)
        source_file = read_trajectory_file(args.trajectories)
    except TrajectoryFileError as error:
        raise CLIError(str(error)) from None
    _positive(args.num_proc, "--num-proc")
    _positive(args.batch_size, "--batch-size")
    refine = _refine_config(args.rho, args.rho_quantile)
    model = _check_model(args.field_model, "--field-model")
    progress = not args.quiet

    dataset, args.split = _load_split(args.data, args.split)
    index = {str(token): i for i, token in enumerate(dataset.select_columns(["token"])["token"])}
    tokens = list(source_file.trajectories)
    unknown = [t for t in tokens if t not in index]
    if unknown:
        raise CLIError(
            f"{args.trajectories}: token {unknown[0]!r} is not in split {args.split!r} of {args.data} "
            f"({len(unknown)} of {len(tokens)} tokens unknown); pass the --data/--split the scenes come from"
        )
    subset = dataset.select([index[t] for t in tokens])
    scenes = scenes_from_dataset(subset)
    plans = trajectories_by_token(source_file.trajectories, tokens)
    source = _ModelSource(model, args.device, args.base) if model is not None else _RuleBasedSource()
    if not getattr(source, "has_field", True):
        raise CLIError(
            f"--field-model: {model} was trained with beta_field = 0 and has no risk field; "
            "pass --rule-based-field or a planner trained with a field"
        )
    runs = {"input": PlannerRun("input", plans)}
    refined, _ = field_pass(subset, source, runs, refine, args.batch_size, progress, desc="refine")
    after = refined["input"]
    try:
        report = score_planners(
            [runs["input"], after],
            scenes,
            subset,
            version=args.version,
            num_proc=args.num_proc,
            progress=progress,
        )
    except ValueError as error:
        raise CLIError(str(error).splitlines()[0]) from None
    write_trajectory_file(
        out, dict(zip(tokens, after.trajectories)), like=source_file, overwrite=args.overwrite
    )
    score = report.score
    before_score = float(np.nanmean(report.per_scene["input"][score]))
    after_score = float(np.nanmean(report.per_scene[after.name][score]))
    field_name = f"the learned field of {model}" if model is not None else "the rule-based field"
    print(report.table())
    moved = int(sum(not np.array_equal(a, b) for a, b in zip(after.trajectories, plans)))
    print(
        f"refined {int(after.refined.sum())} of {len(tokens)} trajectories ({_threshold_text(refine)}; "
        f"{moved} moved) on {field_name}: {score.upper()} {before_score:.3f} -> {after_score:.3f}"
    )
    warning = report.means("input").get("risk_failure_auroc", float("nan"))
    if not np.isnan(warning):
        print(
            f"the field's mean risk ranks the input plans that collide or leave the road with AUROC "
            f"{warning:.3f} (0.5: it says nothing of which plans fail)"
        )
    print(f"wrote {out}")
