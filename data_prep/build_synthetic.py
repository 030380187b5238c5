"""Build a dataset of procedural driving scenes (``read_vla.data.synthetic``), nothing downloaded.

    python data_prep/build_synthetic.py --num-scenes 2000 --seed 0 --out data/synthetic
    python data_prep/build_synthetic.py --num-scenes 2000 --camera bev --out data/synthetic_bev

``--camera bev`` replaces the front camera by a top-down raster of the field grid that draws
the drivable area, the agents' current boxes and the ego (``read_vla.data.synthetic.topdown``):
the same rows with the field's targets in the image, to check that a model can learn them.

Train, validation and test use disjoint scene seeds (``read_vla.data.builders.scene_seed``).
The output folder appears only when the build succeeds, and an existing one is replaced
only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys

from read_vla.conventions import TEST_FRACTION, VAL_FRACTION


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-scenes", type=int, required=True, help="scenes in all splits together")
    parser.add_argument("--seed", type=int, default=0, help="base seed (default: 0)")
    parser.add_argument("--out", required=True, help="output dataset folder")
    parser.add_argument(
        "--val-fraction",
        type=float,
        default=VAL_FRACTION,
        help=f"share of scenes for validation (default: {VAL_FRACTION})",
    )
    parser.add_argument(
        "--test-fraction",
        type=float,
        default=TEST_FRACTION,
        help=f"share of scenes for test (default: {TEST_FRACTION})",
    )
    parser.add_argument(
        "--camera",
        choices=("camera", "bev"),
        default="camera",
        help="front camera (default) or top-down raster",
    )
    parser.add_argument("--num-proc", type=int, default=1, help="worker processes (default: 1)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--format", choices=("arrow", "parquet"), default="arrow", help="storage format")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from read_vla.data.builders import build_synthetic
    from read_vla.data.synthetic import SyntheticConfig

    try:
        report = build_synthetic(
            args.out,
            args.num_scenes,
            seed=args.seed,
            val_fraction=args.val_fraction,
            test_fraction=args.test_fraction,
            config=SyntheticConfig(image=args.camera),
            num_proc=args.num_proc,
            overwrite=args.overwrite,
            format=args.format,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as error:
        print(f"build_synthetic: error: {error}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
