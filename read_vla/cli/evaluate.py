"""``read-vla evaluate``: PDM scores of planners on a scene split.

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
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from read_vla.errors import CLIError

from .common import (
    add_pdm_version,
    add_threshold,
    check_model,
    check_positive,
    load_planner,
    load_split,
    refine_config,
    threshold_text,
)
from .outputs import check_output_folder

DEFAULT_BASELINES = "constant_velocity,constant_acceleration,expert"


def add(sub) -> None:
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
        help=f"comma-separated planners scored beside the model (default: {DEFAULT_BASELINES}; '' for none)",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="also score every planner refined on the model's field (rule-based field without --model)",
    )
    add_threshold(p)
    p.add_argument(
        "--field-select",
        type=float,
        default=None,
        metavar="MARGIN",
        help="also score model+field_select: the lowest-risk proposal among those whose score "
        "probability is within MARGIN of the best's (read_vla.selection; needs --model)",
    )
    add_pdm_version(p, "v1: PDMS (default); v2: EPDMS")
    p.add_argument(
        "--no-human-filter",
        action="store_true",
        help="do not forgive sub-scores the logged expert itself fails (NAVSIM's human-penalty filter)",
    )
    p.add_argument("--num-proc", type=int, default=1, help="processes of the PDM scorer (default: 1)")
    p.add_argument("--limit", type=int, default=None, help="score only the first N scenes of the split")
    p.add_argument("--batch-size", type=int, default=8, help="scenes per model forward pass (default: 8)")
    p.add_argument(
        "--num-worst", type=int, default=4, help="worst-scored scenes to draw (default: 4; 0: none)"
    )
    p.add_argument("--device", default="cpu", help="torch device of the model (default: cpu)")
    p.add_argument("--base", default=None, help="where the base model of an adapter checkpoint lives")
    p.add_argument("--out", required=True, help="folder to write (must not exist unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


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


def _score_text(report, planner: str, index: int) -> str:
    from read_vla.eval.report import SUBSCORE_ABBREVIATIONS

    values = report.per_scene[planner]
    parts = [f"{report.score.upper()} {values[report.score][index]:.2f}"]
    for name in report.subscores:
        value = values[name][index]
        if value == value:  # not NaN
            parts.append(f"{SUBSCORE_ABBREVIATIONS.get(name, name)} {value:.2f}")
    return " ".join(parts)


def review_trajectories(primary: str, before, after, expert=None) -> dict:
    """The labelled trajectories of one worst-scene picture.

    ``primary``'s plan is called "(before)" only beside a refined copy that differs from it;
    the expert is drawn once (not again when it is the primary).
    """
    import numpy as np

    if np.allclose(after, before):
        trajectories = {primary: before}
    else:
        trajectories = {f"{primary} (before)": before, f"{primary} refined (after)": after}
    if expert is not None and primary != "expert":
        trajectories["expert"] = expert
    return trajectories


def _draw_worst(report, dataset, source, primary: str, refine, count: int, folder: Path) -> list[Path]:
    """BEV pictures of the ``count`` worst-scored scenes of ``primary``."""
    import numpy as np
    import torch

    from read_vla.eval.metrics import ego_boxes
    from read_vla.eval.model_rows import dataset_rows
    from read_vla.refine import refine_trajectories
    from read_vla.viz.scores import plot_scene_review

    indices = report.worst_scenes(primary, count)
    if not indices:
        return []
    rows = dataset_rows(dataset, indices, source.needs_images)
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
        trajectories = review_trajectories(
            primary, before[place], after[place], None if expert is None else expert[place]
        )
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


def _check_evaluate_args(args):
    """``(out, baseline names, model folder or None, RefineConfig or None)``, each flag checked."""
    out = Path(args.out)
    check_output_folder(out, "--out", args.overwrite)
    check_positive(args.num_proc, "--num-proc")
    check_positive(args.limit, "--limit", allow_none=True)
    check_positive(args.batch_size, "--batch-size")
    check_positive(args.num_worst, "--num-worst", minimum=0)
    names = _baseline_names(args.baselines)
    model = check_model(args.model)
    if args.field_select is not None:
        if model is None:
            raise CLIError("--field-select needs --model (it chooses among the model's proposals)")
        if not 0.0 <= args.field_select <= 1.0:
            raise CLIError(f"--field-select: the margin must lie in [0, 1], got {args.field_select}")
    if model is None and not names:
        raise CLIError("nothing to score: give --model or at least one planner in --baselines")
    refine = refine_config(args.rho, args.rho_quantile) if (args.refine or args.num_worst) else None
    return out, names, model, refine


def _field_planner(args, model):
    """The planner of ``--model`` (None without one); a model without a field refuses what needs one."""
    if model is None:
        return None
    planner = load_planner(model, args.device, args.base)
    if not planner.model.config.uses_field:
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
    return planner


def _print_summary(report, args, num_scenes: int, refine, out: Path) -> None:
    import numpy as np

    print(
        f"{report.score.upper()} ({args.version}) on {num_scenes} scenes of split {args.split!r} of {args.data}"
    )
    print(report.table())
    results = report.results()
    for base, pair in results.get("refinement", {}).items():
        score = report.score
        print(
            f"refined {base}: {score.upper()} {pair[f'{score}_before']:.3f} -> {pair[f'{score}_after']:.3f} "
            f"({pair['refined_scenes']} of {num_scenes} trajectories with {threshold_text(refine)})"
        )
    if "expert" in report.per_scene:
        expert = float(np.nanmean(report.per_scene["expert"][report.score]))
        print(f"expert {report.score.upper()} {expert:.3f} (sanity row: the logged drive)")
    print(f"wrote {out}/eval_results.json, scores.csv and plots/")


def run(args) -> None:
    from read_vla.eval import evaluate_checkpoint
    from read_vla.eval.model_rows import ModelSource, RuleBasedSource
    from read_vla.eval.trajectory_files import write_trajectory_file
    from read_vla.files import temporary_dir

    out, names, model, refine = _check_evaluate_args(args)
    progress = not args.quiet

    dataset, args.split = load_split(args.data, args.split)
    if args.limit is not None and args.limit < len(dataset):
        dataset = dataset.select(range(args.limit))
    planner = _field_planner(args, model)
    try:
        report = evaluate_checkpoint(
            planner,
            dataset,
            baselines=names,
            refine=refine if args.refine else None,
            select_margin=args.field_select,
            version=args.version,
            human_penalty_filter=not args.no_human_filter,
            num_proc=args.num_proc,
            batch_size=args.batch_size,
            progress=progress,
        )
    except ValueError as error:
        raise CLIError(str(error).splitlines()[0]) from None

    work = temporary_dir(f".{out.name}.", out.parent)
    try:
        report.write_json(
            work / "eval_results.json",
            data=str(args.data),
            split=args.split,
            model=None if model is None else str(model),
        )
        report.write_csv(work / "scores.csv")
        for name, run in report.runs.items():
            poses = dict(zip(report.tokens, run.trajectories))
            write_trajectory_file(work / "trajectories" / f"{name}.json", poses)
        _write_plots(report, work / "plots", refine if args.refine else None)
        primary = "model" if model is not None else names[0]
        if args.num_worst and planner is not None and not planner.model.config.uses_field:
            print(f"note: {model} has no risk field (beta_field = 0); no worst-scene pictures drawn")
        elif args.num_worst:
            source = ModelSource(planner) if planner is not None else RuleBasedSource()
            _draw_worst(report, dataset, source, primary, refine, args.num_worst, work / "plots" / "worst")
        _commit_folder(work, out)
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
    _print_summary(report, args, len(report.tokens), refine, out)
