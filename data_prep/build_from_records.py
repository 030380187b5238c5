"""Build a scene dataset from your own records: one JSON object per line plus a folder of images.

    python data_prep/build_from_records.py --records logs.jsonl --image-root images/ --out data/mine

Each record holds the schema's fields (see ``read_vla.data.records`` for the required and
optional ones) with ``image`` a path under ``--image-root``. Every record is validated; the
first bad one stops the build with its line, field and reason, unless ``--skip-invalid``
(then rejected records go to ``OUT/rejects.jsonl``). The output folder appears only when the
build succeeds, and an existing one is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", required=True, help="JSONL file, one record per line")
    parser.add_argument(
        "--image-root", required=True, help="folder that every record's image path is relative to"
    )
    parser.add_argument("--out", required=True, help="output dataset folder")
    parser.add_argument(
        "--skip-invalid", action="store_true", help="skip bad records (listed in OUT/rejects.jsonl)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--num-proc", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument(
        "--val-fraction",
        type=float,
        default=0.0,
        help="share of logs for validation when records name no split",
    )
    parser.add_argument(
        "--test-fraction", type=float, default=0.0, help="share of logs for test when records name no split"
    )
    parser.add_argument("--max-speed", type=float, default=70.0, help="m/s; bounds ego speed and 0.5 s steps")
    parser.add_argument("--max-acceleration", type=float, default=20.0, help="m/s^2; bounds ego acceleration")
    parser.add_argument("--format", choices=("arrow", "parquet"), default="arrow", help="storage format")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from read_vla.data.builders import build_from_records
    from read_vla.data.records import RecordLimits

    try:
        report = build_from_records(
            args.records,
            args.image_root,
            args.out,
            skip_invalid=args.skip_invalid,
            overwrite=args.overwrite,
            num_proc=args.num_proc,
            val_fraction=args.val_fraction,
            test_fraction=args.test_fraction,
            limits=RecordLimits(max_speed=args.max_speed, max_acceleration=args.max_acceleration),
            format=args.format,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as error:  # RecordError is a ValueError
        print(f"build_from_records: error: {error}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
