"""Build a scene dataset from your own records: one JSON object per line plus a folder of images.

    python data_prep/build_from_records.py --records logs.jsonl --image-root images/ --out data/mine

Each record holds the schema's fields (docs/record_format.md, ``read_vla.data.records``)
with ``image`` a path under ``--image-root``. Every record is validated; the first bad one
stops the build with its line, field and reason, unless ``--skip-invalid`` (then rejected
records go to ``OUT/rejects.jsonl``). Records that name no split are grouped by ``log_name``
and whole logs go to validation and test with the fractions below; a split that comes out
empty or far from its fraction (too few logs) is reported. The output folder appears only
when the build succeeds, and an existing one is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys

from read_vla.data.builders import RECORD_TEST_FRACTION, RECORD_VAL_FRACTION, SPLIT_METHODS
from read_vla.data.records import FIELD_GUIDE, RecordLimits, example_record_json


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every default shown (flags and required options have none), description and example as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default not in (None, False, argparse.SUPPRESS) and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


def parse_args(argv=None) -> argparse.Namespace:
    limits = RecordLimits()
    parser = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=_HelpFormatter,
        epilog=(
            "Record format (one line of the JSONL file per scene):\n\n"
            + FIELD_GUIDE
            + "\nA complete record (in the file it is written on one line):\n\n"
            + example_record_json()
        ),
    )
    parser.add_argument("--records", required=True, help="JSONL file, one record per line")
    parser.add_argument(
        "--image-root", required=True, help="folder that every record's image path is relative to"
    )
    parser.add_argument("--out", required=True, help="output dataset folder")
    parser.add_argument(
        "--skip-invalid", action="store_true", help="skip bad records (listed in OUT/rejects.jsonl)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--num-proc", type=int, default=1, help="worker processes")
    parser.add_argument(
        "--val-fraction",
        type=float,
        default=RECORD_VAL_FRACTION,
        help="share of the logs for validation (records that name no split)",
    )
    parser.add_argument(
        "--test-fraction",
        type=float,
        default=RECORD_TEST_FRACTION,
        help="share of the logs for test (records that name no split)",
    )
    parser.add_argument(
        "--split-method",
        choices=SPLIT_METHODS,
        default="quota",
        help="quota: each split gets its share of the logs (at least one log from 3 logs on); "
        "hash: each log decided by its name alone (stable as the data grows, may leave a split empty)",
    )
    parser.add_argument(
        "--max-speed",
        type=float,
        default=limits.max_speed,
        help="m/s; bounds the ego speed and the speed implied by each 0.5 s trajectory step",
    )
    parser.add_argument(
        "--max-acceleration",
        type=float,
        default=limits.max_acceleration,
        help="m/s^2; bounds the ego acceleration and the acceleration implied by consecutive steps",
    )
    parser.add_argument(
        "--max-velocity-gap",
        type=float,
        default=limits.max_velocity_gap,
        help="m/s; largest difference between ego_velocity and the mean velocity up to the first pose",
    )
    parser.add_argument(
        "--max-heading-offset",
        type=float,
        default=limits.max_heading_offset,
        help="rad; largest angle between a moving pose's heading and its direction of travel (or its reverse)",
    )
    parser.add_argument("--format", choices=("arrow", "parquet"), default="arrow", help="storage format")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from read_vla.data.builders import build_from_records

    try:
        limits = RecordLimits(
            max_speed=args.max_speed,
            max_acceleration=args.max_acceleration,
            max_velocity_gap=args.max_velocity_gap,
            max_heading_offset=args.max_heading_offset,
        )
        report = build_from_records(
            args.records,
            args.image_root,
            args.out,
            skip_invalid=args.skip_invalid,
            overwrite=args.overwrite,
            num_proc=args.num_proc,
            val_fraction=args.val_fraction,
            test_fraction=args.test_fraction,
            split_method=args.split_method,
            limits=limits,
            format=args.format,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as error:  # RecordError is a ValueError
        print(f"build_from_records: error: {error}", file=sys.stderr)
        return 2
    for note in report.warnings:
        print(f"build_from_records: warning: {note}", file=sys.stderr)
    print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
