"""``read-vla visualize-data``: a contact sheet of a dataset's scenes."""

from __future__ import annotations

from read_vla.errors import CLIError

from .outputs import check_output_file


def add(sub) -> None:
    p = sub.add_parser(
        "visualize-data",
        help="draw scenes as front image beside BEV geometry (a contact sheet), from a dataset or synthetic",
    )
    p.add_argument("--out", required=True, help="picture to write (.png, .pdf or .svg)")
    p.add_argument("--data", help="dataset folder a builder wrote (default: fresh synthetic scenes)")
    p.add_argument("--split", help="split of --data to draw (default: train, else validation, else test)")
    p.add_argument("--num", type=int, default=6, help="number of scenes to draw (default 6)")
    p.add_argument("--seed", type=int, default=0, help="first synthetic seed or seed picking --data rows")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run(args) -> None:

    out = check_output_file(args.out, "--out", args.overwrite)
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
