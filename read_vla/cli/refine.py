"""``read-vla refine``: refine the trajectories of any planner in a file on a risk field.

The file is JSON keyed by scene token, or a NAVSIM submission pickle (read without executing
it); the refined trajectories are written in the same layout, scored before and after.
"""

from __future__ import annotations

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
from .outputs import check_output_file


def add(sub) -> None:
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
    add_threshold(p)
    add_pdm_version(p, "the PDM score reported before and after: v1 PDMS (default), v2 EPDMS")
    p.add_argument("--num-proc", type=int, default=1, help="processes of the PDM scorer (default: 1)")
    p.add_argument("--batch-size", type=int, default=8, help="scenes per forward pass (default: 8)")
    p.add_argument("--device", default="cpu", help="torch device of --field-model (default: cpu)")
    p.add_argument("--base", default=None, help="where the base model of an adapter checkpoint lives")
    p.add_argument("--out", required=True, help="file to write (.json or .pkl, any of the two)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> None:
    import numpy as np

    from read_vla.eval import evaluate_checkpoint
    from read_vla.eval.report import trajectories_by_token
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
    check_output_file(out, "--out", args.overwrite, suffixes=(out.suffix.lower(),))
    check_positive(args.num_proc, "--num-proc")
    check_positive(args.batch_size, "--batch-size")
    refine = refine_config(args.rho, args.rho_quantile)
    model = check_model(args.field_model, "--field-model")
    progress = not args.quiet

    dataset, args.split = load_split(args.data, args.split)
    index = {str(token): i for i, token in enumerate(dataset.select_columns(["token"])["token"])}
    tokens = list(source_file.trajectories)
    unknown = [t for t in tokens if t not in index]
    if unknown:
        raise CLIError(
            f"{args.trajectories}: token {unknown[0]!r} is not in split {args.split!r} of {args.data} "
            f"({len(unknown)} of {len(tokens)} tokens unknown); pass the --data/--split the scenes come from"
        )
    subset = dataset.select([index[t] for t in tokens])
    plans = trajectories_by_token(source_file.trajectories, tokens)
    planner = load_planner(model, args.device, args.base) if model is not None else None
    if planner is not None and not planner.model.config.uses_field:
        raise CLIError(
            f"--field-model: {model} was trained with beta_field = 0 and has no risk field; "
            "pass --rule-based-field or a planner trained with a field"
        )
    try:
        report = evaluate_checkpoint(
            planner,
            subset,
            baselines=(),
            trajectories={"input": plans},
            include_model=False,
            refine=refine,
            version=args.version,
            num_proc=args.num_proc,
            batch_size=args.batch_size,
            progress=progress,
        )
    except ValueError as error:
        raise CLIError(str(error).splitlines()[0]) from None
    after = report.runs["input+refine"]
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
        f"refined {int(after.refined.sum())} of {len(tokens)} trajectories ({threshold_text(refine)}; "
        f"{moved} moved) on {field_name}: {score.upper()} {before_score:.3f} -> {after_score:.3f}"
    )
    warning = report.means("input").get("risk_failure_auroc", float("nan"))
    if not np.isnan(warning):
        print(
            f"the field's mean risk ranks the input plans that collide or leave the road with AUROC "
            f"{warning:.3f} (0.5: it says nothing of which plans fail)"
        )
    print(f"wrote {out}")
