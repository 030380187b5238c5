"""``read-vla field-demo``: the rule-based field of a hand-made scene, with a refined trajectory."""

from __future__ import annotations

from read_vla.errors import CLIError


def add(sub) -> None:
    p = sub.add_parser(
        "field-demo",
        help="draw the rule-based risk field of a hand-made scene, with a refined trajectory",
    )
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run(args) -> None:
    from pathlib import Path

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise CLIError(f"{out} exists; pass --overwrite to replace it")
    from read_vla.viz.field import field_demo

    field_demo(out, overwrite=args.overwrite)
    print(f"wrote {out}")
