"""Build a scene dataset from NAVSIM / OpenScene logs, camera images and nuPlan maps (no devkit needed).

    python data_prep/build_navsim.py --data-root ROOT --split SPLIT --maps-root MAPS --out DIR \\
        [--num-history 4] [--num-future 8] [--frame-interval 1] [--tokens FILE] [--num-proc N] \\
        [--output-split test] [--val-fraction F] [--test-fraction F] [--shard I/N] [--skip-invalid] \\
        [--overwrite]
    python data_prep/build_navsim.py --merge DIR [DIR ...] --out DIR      # join shards or splits

ROOT holds navsim_logs/SPLIT/*.pkl and sensor_blobs/SPLIT/ (NAVSIM's OPENSCENE_DATA_ROOT),
MAPS the nuPlan maps (NUPLAN_MAPS_ROOT); both default to those environment variables.
Scenes are chosen as NAVSIM's SceneFilter chooses them; --tokens takes a token list (one
per line, or JSON) or NAVSIM's scene-filter YAML (navtrain.yaml, navtest.yaml), whose frame
counts, interval, route filter and log names apply unless given here. Scenes go to test when
SPLIT names test logs, else to train (--output-split picks another; --val-fraction and
--test-fraction send a hashed share of the logs to validation and test). Finished logs are
kept beside OUT, so an interrupted build resumes; OUT appears only when every log is done,
and a build that finishes no log leaves nothing behind.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # run from a checkout without installing

# Settings a scene-filter YAML may give; the flag wins when both do.
_FILTER_FLAGS = {
    "num_history": ("num_history_frames", 4),
    "num_future": ("num_future_frames", 8),
    "frame_interval": ("frame_interval", 1),
    "has_route": ("has_route", True),
}


def _frame_interval(text: str):
    if text.lower() == "none":
        return None
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be an integer >= 1, or none for non-overlapping scenes")
    return value


def _image_size(text: str):
    if text.lower() == "original":
        return None
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError("must be WIDTHxHEIGHT (e.g. 512x288) or original") from None
    return width, height


def _add_scene_options(group) -> None:
    """Which scenes: NAVSIM's scene-filter settings and a token list."""
    group.add_argument(
        "--num-history",
        type=int,
        metavar="N",
        help="history frames incl. the current one (default: 4, or the YAML's)",
    )
    group.add_argument(
        "--num-future", type=int, metavar="N", help="future frames, >= 8 (default: 8, or the YAML's)"
    )
    group.add_argument(
        "--frame-interval",
        type=_frame_interval,
        metavar="N",
        help="frames between scene starts; none = non-overlapping (default: 1, or the YAML's)",
    )
    group.add_argument(
        "--has-route",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep only scenes whose current frame has a route (default: on, or the YAML's)",
    )
    group.add_argument(
        "--tokens",
        metavar="FILE",
        help="token list (text, one per line, or JSON) or NAVSIM scene-filter YAML (default: none, all scenes)",
    )


def _add_row_options(group) -> None:
    """Where the scenes go and what a row stores."""
    group.add_argument(
        "--output-split",
        choices=("train", "validation", "test"),
        help="split the scenes go to (default: test when SPLIT names test logs, else train)",
    )
    group.add_argument(
        "--val-fraction",
        type=float,
        default=0.0,
        help="share of training logs (hashed by name) put in validation instead (default: 0.0)",
    )
    group.add_argument(
        "--test-fraction",
        type=float,
        default=0.0,
        help="share of training logs (hashed by name) put in test instead (default: 0.0)",
    )
    group.add_argument(
        "--image-size",
        type=_image_size,
        default=(512, 288),
        help="WIDTHxHEIGHT of the stored front image, or original to keep the file (default: 512x288)",
    )
    group.add_argument(
        "--image-quality", type=int, default=90, help="JPEG quality of resized images (default: 90)"
    )
    group.add_argument(
        "--map-radius", type=float, default=100.0, help="metres of map kept around the ego (default: 100)"
    )
    group.add_argument(
        "--format", choices=("arrow", "parquet"), default="arrow", help="storage format (default: arrow)"
    )


def parse_args(argv=None) -> argparse.Namespace:
    env_data, env_maps = os.environ.get("OPENSCENE_DATA_ROOT"), os.environ.get("NUPLAN_MAPS_ROOT")
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--data-root",
        default=env_data,
        metavar="ROOT",
        help=f"OPENSCENE_DATA_ROOT: holds navsim_logs/ and sensor_blobs/ (default: $OPENSCENE_DATA_ROOT = {env_data or 'unset'})",
    )
    parser.add_argument(
        "--split", metavar="SPLIT", help="log split, e.g. trainval, test, mini (required unless --merge)"
    )
    parser.add_argument(
        "--maps-root",
        default=env_maps,
        metavar="MAPS",
        help=f"NUPLAN_MAPS_ROOT: the nuPlan maps (default: $NUPLAN_MAPS_ROOT = {env_maps or 'unset'})",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output dataset folder")
    _add_scene_options(parser.add_argument_group("scenes (NAVSIM's scene filter)"))
    parser.add_argument(
        "--num-proc", type=int, default=1, metavar="N", help="worker processes, over logs (default: 1)"
    )
    parser.add_argument(
        "--shard", metavar="I/N", help="I/N: build logs I, I+N, ... into OUT/shard-I-of-N (default: all logs)"
    )
    parser.add_argument(
        "--skip-invalid",
        action="store_true",
        help="skip bad logs and scenes, listed in OUT/rejects.jsonl (default: stop)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace OUT and discard an unfinished build (default: off)"
    )
    _add_row_options(parser.add_argument_group("rows and splits"))
    parser.add_argument(
        "--merge",
        nargs="+",
        metavar="DIR",
        help="join these datasets (or folders of shards) into OUT instead of building",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar (default: shown)")
    args = parser.parse_args(argv)
    if not args.merge:
        missing = [
            flag
            for flag, value in (
                ("--split", args.split),
                ("--data-root", args.data_root),
                ("--maps-root", args.maps_root),
            )
            if not value
        ]
        if missing:
            parser.error(f"{', '.join(missing)} required (or set OPENSCENE_DATA_ROOT / NUPLAN_MAPS_ROOT)")
    return args


def scene_filter_from_args(args: argparse.Namespace):
    """The SceneFilter of the flags and the --tokens file (flags win over the YAML)."""
    from read_vla.data.navsim import SceneFilter, read_token_file

    settings = read_token_file(args.tokens) if args.tokens else {}
    values = {}
    for flag, (key, default) in _FILTER_FLAGS.items():
        given = getattr(args, flag)
        if given is not None and key in settings and settings[key] != given:
            print(
                f"build_navsim: --{flag.replace('_', '-')} {given} overrides {args.tokens}'s {key}: {settings[key]}",
                file=sys.stderr,
            )
        values[key] = given if given is not None else settings.get(key, default)
    for key in ("tokens", "log_names", "max_scenes"):
        if settings.get(key) is not None:
            values[key] = settings[key]
    return SceneFilter(**values)


def main(argv=None) -> int:
    args = parse_args(argv)
    from read_vla.data.navsim import NavsimDataError, RowOptions, build_navsim, merge_datasets
    from read_vla.data.navsim.build import parse_shard

    try:
        if args.merge:
            report = merge_datasets(
                args.merge,
                args.out,
                overwrite=args.overwrite,
                format=args.format,
                progress=not args.no_progress,
            )
        else:
            report = build_navsim(
                args.data_root,
                args.split,
                args.maps_root,
                args.out,
                scene_filter=scene_filter_from_args(args),
                row_options=RowOptions(
                    image_size=args.image_size, image_quality=args.image_quality, map_radius=args.map_radius
                ),
                output_split=args.output_split,
                val_fraction=args.val_fraction,
                test_fraction=args.test_fraction,
                num_proc=args.num_proc,
                shard=parse_shard(args.shard) if args.shard else None,
                skip_invalid=args.skip_invalid,
                overwrite=args.overwrite,
                format=args.format,
                progress=not args.no_progress,
            )
    except (NavsimDataError, ValueError, OSError) as error:
        print(f"build_navsim: error: {error}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
