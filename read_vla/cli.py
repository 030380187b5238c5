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

    field_demo(out)
    print(f"wrote {out}")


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


# ---------------------------------------------------------------------------- main
COMMANDS = {
    "field-demo": (_add_field_demo, _run_field_demo),
    "visualize-data": (_add_visualize_data, _run_visualize_data),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="read-vla", description=__doc__.splitlines()[0])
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
