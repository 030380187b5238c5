"""``read-vla visualize-data``: a contact sheet of a dataset's scenes."""

from __future__ import annotations

from read_vla.errors import CLIError

from .outputs import check_output_file, check_output_folder


def add(sub) -> None:
    p = sub.add_parser(
        "visualize-data",
        help="draw scenes as front image beside BEV geometry (a contact sheet), from a dataset or synthetic",
    )
    p.add_argument("--out", required=True, help="picture to write (.png, .pdf or .svg)")
    p.add_argument("--data", help="dataset folder a builder wrote (default: fresh synthetic scenes)")
    p.add_argument("--split", help="split of --data to draw (default: train, else validation, else test)")
    p.add_argument("--num", type=int, default=6, help="number of scenes to draw (default: 6)")
    p.add_argument("--seed", type=int, default=0, help="first synthetic seed or seed picking --data rows")
    p.add_argument(
        "--export-images",
        metavar="FOLDER",
        help="also write each drawn scene's front image to FOLDER/<token>.png, with scenes.json holding "
        "its command and ego state: inputs to try read-vla infer on (a new folder)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace --out (and --export-images) if it exists"
    )


def run(args) -> None:

    out = check_output_file(args.out, "--out", args.overwrite)
    export = None
    if args.export_images is not None:
        export = check_output_folder(args.export_images, "--export-images", args.overwrite)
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
    if export is not None:
        first = export_images(rows, export)
        print(f"wrote {len(rows)} front images and scenes.json to {export}; try:")
        print(
            f"  read-vla infer --model MODEL --image {export / (first['token'] + '.png')} "
            f"--command {first['command'].split()[-1]} --speed {first['speed']:.1f}"
        )


def export_images(rows, folder) -> dict:
    """Write each row's front image as ``<token>.png`` and ``scenes.json`` (command, ego state), whole.

    Returns the first scene's entry.
    """
    import json
    import shutil
    from pathlib import Path

    import numpy as np

    from read_vla.data.collator import load_image, row_inputs
    from read_vla.files import temporary_dir

    folder = Path(folder)
    work = temporary_dir(f".{folder.name}.", folder.parent)
    try:
        scenes = []
        for index, row in enumerate(rows):
            token = str(row.get("token") or f"scene-{index}")
            name = "".join(c if c.isalnum() or c in "-_." else "_" for c in token)
            load_image(row["image"], f"scene {token}").save(work / f"{name}.png")
            inputs = row_inputs(row, f"scene {token}")
            scenes.append(
                {
                    "token": name,
                    "image": f"{name}.png",
                    "command": inputs.command,
                    "velocity": list(inputs.velocity),
                    "acceleration": list(inputs.acceleration),
                    "speed": float(np.hypot(*inputs.velocity)),
                }
            )
        (work / "scenes.json").write_text(json.dumps(scenes, indent=2) + "\n")
        if folder.exists():
            shutil.rmtree(folder)
        work.rename(folder)
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
    return scenes[0]
