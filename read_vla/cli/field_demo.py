"""``read-vla field-demo``: the rule-based field of a hand-made scene, with a refined trajectory."""

from __future__ import annotations

from .outputs import check_output_file


def add(sub) -> None:
    p = sub.add_parser(
        "field-demo",
        help="draw the rule-based risk field of a hand-made scene, with a refined trajectory",
    )
    p.add_argument("--out", required=True, help="picture to write (.png, .pdf or .svg)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run(args) -> None:
    out = check_output_file(args.out, "--out", args.overwrite)
    from read_vla.viz.field import field_demo

    field_demo(out, overwrite=args.overwrite)
    print(f"wrote {out}")
