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


# ---------------------------------------------------------------------------- main
COMMANDS = {
    "field-demo": (_add_field_demo, _run_field_demo),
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
