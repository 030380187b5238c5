"""The ``read-vla`` command line.

Each subcommand has an ``_add_<name>`` function that declares its arguments and a
``_run_<name>`` function that does the work; heavy imports happen inside ``_run_*`` so
``read-vla --help`` stays fast. Errors meant for the user are raised as ``CLIError`` and
printed as one line with a non-zero exit.
"""

from __future__ import annotations

import argparse
import sys


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


# ---------------------------------------------------------------------------- field
def _add_field_demo(sub) -> None:
    p = sub.add_parser(
        "field-demo",
        help="draw the rule-based risk field of a hand-made scene, with a refined trajectory",
    )
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def _run_field_demo(args) -> None:
    from pathlib import Path

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise CLIError(f"{out} exists; pass --overwrite to replace it")
    from read_vla.viz.field import field_demo

    field_demo(out, overwrite=args.overwrite)
    print(f"wrote {out}")


# ---------------------------------------------------------------------------- infer
MAX_SPEED = 70.0  # m/s (252 km/h): beyond this a speed is a unit mistake, not a scene
MAX_ACCELERATION = 15.0  # m/s^2 (about 1.5 g)
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def _add_infer(sub) -> None:
    p = sub.add_parser(
        "infer",
        help="plan a trajectory (and its risk field) from a camera image and a navigation command",
    )
    p.add_argument("--model", required=True, help="planner checkpoint directory (save_pretrained or merged)")
    p.add_argument("--image", required=True, help="front camera image (PNG, JPEG, ...)")
    # dest differs from "command", which holds the subcommand's name.
    p.add_argument(
        "--command",
        dest="navigation_command",
        action="append",
        required=True,
        help="turn left, go straight, turn right or unknown; repeat it to plan the same scene for several "
        "commands (one batch) and draw their plans over one picture",
    )
    p.add_argument("--speed", required=True, help="ego forward speed in m/s")
    p.add_argument("--accel", default="0", help="ego forward acceleration in m/s^2 (default 0)")
    p.add_argument("--instruction", default=None, help="extra free-text instruction for the prompt")
    p.add_argument("--refine", action="store_true", help="refine the plan on the learned field if risky")
    p.add_argument(
        "--plot",
        default=None,
        help="also draw the plans on the risk field (PNG/PDF/SVG): time-averaged and per-slice field on a "
        "fixed 0..1 scale with contours, framed on the plans, the whole grid as an inset",
    )
    p.add_argument(
        "--plot-view",
        choices=("auto", "grid"),
        default="auto",
        help="auto (default): frame the plot on the plans and the field around them; grid: the whole field grid",
    )
    p.add_argument("--overwrite", action="store_true", help="replace --plot if it exists")
    p.add_argument("--json", action="store_true", help="print the plan as JSON instead of a table")
    p.add_argument(
        "--device", default="cpu", help="torch device to run on: cpu, cuda or cuda:N (default cpu)"
    )
    p.add_argument("--base", default=None, help="where the base model of an adapter checkpoint lives")


def _number(text: str, name: str, low: float, high: float, unit: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise CLIError(f"{name} must be a number in {unit}, got {text!r}") from None
    if not math.isfinite(value):
        raise CLIError(f"{name} must be a finite number in {unit}, got {text!r}")
    if not low <= value <= high:
        raise CLIError(f"{name} must lie in [{low:g}, {high:g}] {unit}, got {value:g}")
    return value


def _check_infer_args(args):
    from pathlib import Path

    from read_vla.conventions import normalize_command

    model = Path(args.model)
    if not (model / "config.json").is_file():
        raise CLIError(f"--model {model}: not a planner checkpoint (no config.json)")
    image = Path(args.image)
    if not image.is_file():
        raise CLIError(f"--image {image}: file not found")
    try:
        from PIL import Image

        with Image.open(image) as handle:
            handle.verify()
    except Exception as error:  # PIL raises many types for unreadable files
        raise CLIError(f"--image {image}: not a readable image ({type(error).__name__})") from None
    commands = []
    for given in args.navigation_command:
        try:
            command = normalize_command(given)
        except ValueError as error:
            raise CLIError(f"--command: {error}") from None
        if command in commands:
            raise CLIError(f"--command {given!r}: {command!r} is given twice")
        commands.append(command)
    speed = _number(args.speed, "--speed", 0.0, MAX_SPEED, "m/s")
    accel = _number(args.accel, "--accel", -MAX_ACCELERATION, MAX_ACCELERATION, "m/s^2")
    plot = None
    if args.plot is not None:
        plot = Path(args.plot)
        if plot.suffix.lower() not in PLOT_SUFFIXES:
            raise CLIError(f"--plot {plot}: use a {', '.join(PLOT_SUFFIXES)} file name")
        if plot.exists() and not args.overwrite:
            raise CLIError(f"--plot {plot} exists; pass --overwrite to replace it")
    return model, image, commands, speed, accel, plot


def _plan_table(plan) -> str:
    best = plan.best_index
    lines = [
        f"{plan.command} at {plan.velocity[0]:.1f} m/s (accel {plan.acceleration[0]:.1f} m/s^2): "
        f"proposal {best} of {len(plan.scores)} (p = {float(plan.scores[best]):.2f}), "
        f"mean risk {plan.mean_risk:.4f}" + (", refined" if plan.refined else ""),
        f"{'k':>2} {'t (s)':>6} {'x (m)':>8} {'y (m)':>8} {'heading (rad)':>14} {'risk':>8}",
    ]
    rows = zip(plan.times.tolist(), plan.trajectory.tolist(), plan.risk.tolist())
    for k, (t, pose, risk) in enumerate(rows):
        lines.append(f"{k:>2} {t:>6.1f} {pose[0]:>8.2f} {pose[1]:>8.2f} {pose[2]:>14.4f} {risk:>8.4f}")
    return "\n".join(lines)


def _run_infer(args) -> None:
    import json

    model, image, commands, speed, accel, plot = _check_infer_args(args)
    from read_vla.planner import Planner

    try:
        planner = Planner.from_pretrained(model, device=args.device, base_model_name_or_path=args.base)
        n = len(commands)
        plans = planner.plan_batch(
            [image] * n, commands, [speed] * n, [accel] * n, [args.instruction] * n, refine=args.refine
        )
    except (FileNotFoundError, ValueError) as error:
        raise CLIError(str(error).splitlines()[0]) from None
    if args.json:  # one command: the plan itself; several: {"plans": [...]} in the order given
        print(json.dumps(plans[0].to_dict() if n == 1 else {"plans": [p.to_dict() for p in plans]}))
    else:
        print("\n\n".join(_plan_table(p) for p in plans))
    if plot is not None:
        from read_vla.viz.plan import plot_plan

        plot_plan(plans if n > 1 else plans[0], plot, view=args.plot_view, overwrite=args.overwrite)
        print(f"wrote {plot}", file=sys.stderr if args.json else sys.stdout)


# ---------------------------------------------------------------------------- data
def _add_visualize_data(sub) -> None:
    p = sub.add_parser(
        "visualize-data",
        help="draw scenes as front image beside BEV geometry (a contact sheet), from a dataset or synthetic",
    )
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--data", help="dataset folder a builder wrote (default: fresh synthetic scenes)")
    p.add_argument("--split", help="split of --data to draw (default: train, else validation, else test)")
    p.add_argument("--num", type=int, default=6, help="number of scenes to draw (default 6)")
    p.add_argument("--seed", type=int, default=0, help="first synthetic seed or seed picking --data rows")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def _run_visualize_data(args) -> None:
    from pathlib import Path

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise CLIError(f"{out} exists; pass --overwrite to replace it")
    if not 1 <= args.num <= 50:
        raise CLIError(f"--num must lie in [1, 50], got {args.num}")
    if args.seed < 0:
        raise CLIError(f"--seed must be non-negative, got {args.seed}")
    if args.data is None:
        from read_vla.data.synthetic import iter_scenes

        rows = list(iter_scenes(range(args.seed, args.seed + args.num)))
    else:
        import numpy as np

        from read_vla.data.io import load_scenes

        try:
            splits, _ = load_scenes(args.data)
        except (FileNotFoundError, NotADirectoryError, ValueError) as error:
            raise CLIError(str(error)) from None
        split = args.split or next((name for name in ("train", "validation", "test") if name in splits), None)
        if split not in splits:
            raise CLIError(f"{args.data} has no split {split!r}; it has {', '.join(splits)}")
        dataset = splits[split]
        if len(dataset) == 0:
            raise CLIError(f"split {split!r} of {args.data} is empty")
        count = min(args.num, len(dataset))
        picked = np.random.default_rng(args.seed).choice(len(dataset), size=count, replace=False)
        rows = [dataset[int(i)] for i in sorted(picked)]
    from read_vla.viz.data import contact_sheet

    contact_sheet(rows, out, overwrite=args.overwrite)
    print(f"wrote {out} ({len(rows)} scenes)")


# ---------------------------------------------------------------------------- evaluation
def _add_evaluate(sub) -> None:
    from read_vla.cli_evaluate import add_evaluate

    add_evaluate(sub)


def _run_evaluate(args) -> None:
    from read_vla.cli_evaluate import run_evaluate

    run_evaluate(args)


def _add_refine(sub) -> None:
    from read_vla.cli_evaluate import add_refine

    add_refine(sub)


def _run_refine(args) -> None:
    from read_vla.cli_evaluate import run_refine

    run_refine(args)


# ---------------------------------------------------------------------------- main
COMMANDS = {
    "field-demo": (_add_field_demo, _run_field_demo),
    "evaluate": (_add_evaluate, _run_evaluate),
    "infer": (_add_infer, _run_infer),
    "refine": (_add_refine, _run_refine),
    "visualize-data": (_add_visualize_data, _run_visualize_data),
}


def build_parser() -> argparse.ArgumentParser:
    from read_vla import __version__

    parser = argparse.ArgumentParser(
        prog="read-vla",
        description="read_vla: plan with a learned risk field; draw fields, plans and datasets.",
    )
    parser.add_argument("--version", action="version", version=f"read-vla {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add, _ in COMMANDS.values():
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _, run = COMMANDS[args.command]
    try:
        run(args)
    except CLIError as error:
        print(f"read-vla {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
