"""Build a driving-QA dataset (stage 1) from a scene dataset: questions from each row's ground truth.

    python data_prep/build_driving_qa.py --scenes data/synthetic --out data/driving_qa
    python data_prep/build_driving_qa.py --scenes data/navsim_scenes --out data/navsim_qa --max-answer-ratio 3

Works on any scene builder's output (synthetic, records, NAVSIM) and keeps its splits. The
answers of each kind are balanced per split (``--max-answer-ratio``; ``0`` keeps every
question). The output folder appears only when the build succeeds, and an existing one is
replaced only with ``--overwrite``. ``recipes/train_qa.py`` trains on it.
"""

from __future__ import annotations

import argparse
import sys


def parse_args(argv=None) -> argparse.Namespace:
    from read_vla.data.driving_qa import QUESTION_KINDS
    from read_vla.data.qa_builder import DEFAULT_MAX_ANSWER_RATIO

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--scenes", required=True, help="scene dataset folder (any data_prep builder's output)"
    )
    parser.add_argument("--out", required=True, help="output driving-QA dataset folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the balancing draw (default: 0)")
    parser.add_argument(
        "--max-answer-ratio",
        type=float,
        default=DEFAULT_MAX_ANSWER_RATIO,
        help=f"largest count of an answer over its kind's rarest answer (default: {DEFAULT_MAX_ANSWER_RATIO:g}; "
        "0: no balancing)",
    )
    parser.add_argument(
        "--kinds",
        nargs="+",
        choices=QUESTION_KINDS,
        metavar="KIND",
        help="question kinds to ask (default: all)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from read_vla.data.qa_builder import build_driving_qa

    try:
        report = build_driving_qa(
            args.scenes,
            args.out,
            seed=args.seed,
            max_answer_ratio=args.max_answer_ratio or None,
            kinds=args.kinds,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as error:
        print(f"build_driving_qa: error: {error}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
