"""The ``read-vla`` command line.

One module per subcommand, each with ``add(subparsers)``, which declares its arguments, and
``run(args)``, which does the work; heavy imports happen inside ``run`` so ``read-vla
--help`` stays fast. Errors meant for the user are raised as ``read_vla.errors.CLIError``
and printed as one line with a non-zero exit.
"""

from __future__ import annotations

import argparse
import sys

from read_vla.errors import CLIError

from . import evaluate, field_demo, infer, refine, visualize_data

__all__ = ["CLIError", "COMMANDS", "build_parser", "main"]

COMMANDS = {
    "field-demo": field_demo,
    "evaluate": evaluate,
    "infer": infer,
    "refine": refine,
    "visualize-data": visualize_data,
}


def build_parser() -> argparse.ArgumentParser:
    from read_vla import __version__

    parser = argparse.ArgumentParser(
        prog="read-vla",
        description="read_vla: plan with a learned risk field; draw fields, plans and datasets.",
    )
    parser.add_argument("--version", action="version", version=f"read-vla {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS.values():
        command.add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        COMMANDS[args.command].run(args)
    except CLIError as error:
        print(f"read-vla {args.command}: error: {error}", file=sys.stderr)
        return 2
    except PermissionError as error:
        where = error.filename or "a file"
        print(f"read-vla {args.command}: error: cannot write {where}: permission denied", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Every subcommand writes its outputs whole at the end (temporary files, then a rename).
        print(f"read-vla {args.command}: interrupted; nothing was written", file=sys.stderr)
        return 130
    return 0
