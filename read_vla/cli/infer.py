"""``read-vla infer``: plan a trajectory (and its risk field) from a camera image and a command."""

from __future__ import annotations

import sys

from read_vla.errors import CLIError

from .outputs import PICTURE_SUFFIXES, check_output_file

PLOT_SUFFIXES = PICTURE_SUFFIXES


def add(sub) -> None:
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
    p.add_argument("--accel", default="0", help="ego forward acceleration in m/s^2 (default: 0)")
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
        "--device", default="cpu", help="torch device to run on: cpu, cuda or cuda:N (default: cpu)"
    )
    p.add_argument("--base", default=None, help="where the base model of an adapter checkpoint lives")


def _number(text: str, name: str, unit: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise CLIError(f"{name} must be a number in {unit}, got {text!r}") from None
    if not math.isfinite(value):
        raise CLIError(f"{name} must be a finite number in {unit}, got {text!r}")
    return value


def _ego_state(speed_text: str, accel_text: str) -> tuple[float, float]:
    """``--speed`` and ``--accel``, checked by ``Planner.plan``'s own check (one set of limits)."""
    from read_vla.conventions import check_ego_state

    speed = _number(speed_text, "--speed", "m/s")
    accel = _number(accel_text, "--accel", "m/s^2")
    for where, velocity, acceleration in (
        ("--speed", (speed, 0.0), (0.0, 0.0)),
        ("--accel", (0.0, 0.0), (accel, 0.0)),
    ):
        try:
            check_ego_state(velocity, acceleration, where)
        except ValueError as error:
            raise CLIError(str(error)) from None
    return speed, accel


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
    speed, accel = _ego_state(args.speed, args.accel)
    plot = (
        None if args.plot is None else check_output_file(args.plot, "--plot", args.overwrite, PLOT_SUFFIXES)
    )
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


def run(args) -> None:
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
