"""NAVSIM builder speed: scenes per second on one core, including the front-image resize.

    python benchmarks/bench_navsim.py [--sample tests/data/navsim/sample] [--rounds 5] [--baseline-scenes 6] [--builder-logs 8]

Builds every scene of the sample log (4 history, 8 future frames, interval 1) in this
process on one thread and prints, side by side:

1. scenes/s with the sample's own 480 x 270 camera images;
2. scenes/s with the camera images re-encoded at nuPlan's 1920 x 1080 (what real logs
   hold; decoding them dominates), against the target of 20 scenes/s per core;
3. the named baseline, measured in the same run: the same rows when the GPKG map is read
   again for every scene (what a converter without a per-location map cache and spatial
   index pays), and the ratio;
4. the whole builder (``build_navsim``, one process) over ``--builder-logs`` copies of the
   full-resolution log, with writing the Arrow parts, the dataset and the statistics, after
   its one-off imports and map read;
5. where a scene's time goes (image, map and raster, agents, validation).

The log is read and the map loaded once before timing (per log and per location in a
build); both are printed.
"""

from __future__ import annotations

import argparse
import gc
import shutil
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
LOG_NAME = "2021.07.21.09.37.03_veh-49_00471_00652"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sample",
        default=str(REPO / "tests" / "data" / "navsim" / "sample"),
        help="the NAVSIM sample folder",
    )
    parser.add_argument("--rounds", type=int, default=5, help="passes over the log's scenes per measurement")
    parser.add_argument(
        "--builder-logs", type=int, default=8, help="logs (sample copies) in the whole-builder run"
    )
    parser.add_argument(
        "--baseline-scenes", type=int, default=6, help="scenes timed for the re-read baseline"
    )
    return parser.parse_args()


def full_resolution_copy(sample: Path, target: Path) -> Path:
    """The sample with every front image re-encoded at 1920 x 1080 (JPEG quality 90)."""
    from PIL import Image

    shutil.copytree(sample, target, ignore=shutil.ignore_patterns("*.pcd", "CAM_[BLR]*"))
    for path in [target, *target.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)
    for path in (target / "sensor_blobs").rglob("CAM_F0/*.jpg"):
        with Image.open(path) as image:
            image.convert("RGB").resize((1920, 1080), Image.Resampling.BICUBIC).save(path, quality=90)
    return target


def rows_per_second(root: Path, rounds: int, reread_map: bool = False, limit: int | None = None) -> float:
    from read_vla.data.navsim import NuPlanMap, SceneFilter, load_log, scene_row, select_scenes

    log = root / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl"
    frames = load_log(log)
    chosen = select_scenes(frames, SceneFilter())[:limit]
    location = frames[0]["map_location"]
    map_ = NuPlanMap(root / "maps", location)
    sensors = root / "sensor_blobs" / "mini"
    scene_row(frames, chosen[0], log_file=log, sensor_root=sensors, map_=map_)  # warm lazy imports
    gc.disable()  # as build_navsim does while it builds a log
    try:
        start = time.perf_counter()
        for _ in range(rounds):
            for current in chosen:
                if reread_map:
                    map_ = NuPlanMap(root / "maps", location)
                scene_row(frames, current, log_file=log, sensor_root=sensors, map_=map_)
        return rounds * len(chosen) / (time.perf_counter() - start)
    finally:
        gc.enable()


def stage_times(root: Path, rounds: int) -> dict[str, float]:
    """Milliseconds per scene of each stage (same calls as ``scene_row``)."""
    from read_vla.data.navsim import NuPlanMap, RowOptions, SceneFilter, load_log, select_scenes
    from read_vla.data.navsim.agents import scene_agents
    from read_vla.data.navsim.rows import load_camera_image, scene_map, scene_row
    from read_vla.data.schema import validate_row
    from read_vla.field.grid import FieldGrid

    log = root / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl"
    frames = load_log(log)
    chosen = select_scenes(frames, SceneFilter())
    map_ = NuPlanMap(root / "maps", frames[0]["map_location"])
    sensors, options, grid = root / "sensor_blobs" / "mini", RowOptions(), FieldGrid()
    row = scene_row(frames, chosen[0], log_file=log, sensor_root=sensors, map_=map_)
    stages = {
        "image (decode + resize + JPEG)": lambda c: load_camera_image(sensors, frames[c], options, log),
        "map objects + non_drivable + route": lambda c: scene_map(map_, frames[c], options, grid),
        "agents": lambda c: scene_agents(frames, c, log),
        "validate_row": lambda c: validate_row(row),
    }
    result = {}
    gc.disable()
    for name, stage in stages.items():
        start = time.perf_counter()
        for _ in range(rounds):
            for current in chosen:
                stage(current)
        result[name] = 1000 * (time.perf_counter() - start) / (rounds * len(chosen))
    gc.enable()
    return result


def add_log_copies(root: Path, copies: int) -> None:
    """``copies`` more logs: the sample log under other names and tokens (camera files shared)."""
    import hashlib
    import pickle

    from read_vla.data.navsim import load_log

    frames = load_log(root / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl")
    for copy in range(copies):
        name = f"{LOG_NAME}-copy{copy}"
        renamed = [
            dict(f, log_name=name, token=hashlib.sha1(f"{name}/{f['token']}".encode()).hexdigest()[:16])
            for f in frames
        ]
        (root / "navsim_logs" / "mini" / f"{name}.pkl").write_bytes(pickle.dumps(renamed, protocol=4))


def builder_per_second(root: Path, out: Path) -> tuple[float, int]:
    from read_vla.data.navsim import build_navsim
    from read_vla.data.navsim.maps import get_map

    get_map(root / "maps", "us-nv-las-vegas-strip")  # the one-off map read (cached per process)
    start = time.perf_counter()
    report = build_navsim(root, "mini", root / "maps", out, progress=False)
    scenes = sum(report.split_sizes.values())
    return scenes / (time.perf_counter() - start), scenes


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    sample = Path(args.sample)
    from read_vla.data.navsim import NuPlanMap, load_log

    start = time.perf_counter()
    frames = load_log(sample / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl")
    log_ms = 1000 * (time.perf_counter() - start)
    start = time.perf_counter()
    NuPlanMap(sample / "maps", frames[0]["map_location"])
    map_ms = 1000 * (time.perf_counter() - start)
    print(
        f"once per log: read the pickle ({len(frames)} frames) {log_ms:.0f} ms; once per location: map {map_ms:.0f} ms"
    )

    small = rows_per_second(sample, args.rounds)
    print(f"navsim scenes, 1 core, sample images 480x270:        {small:8.1f} scenes/s")
    with tempfile.TemporaryDirectory() as tmp:
        full = full_resolution_copy(sample, Path(tmp) / "full")
        large = rows_per_second(full, args.rounds)
        print(f"navsim scenes, 1 core, 1920x1080 images -> 512x288:  {large:8.1f} scenes/s "
              f"({large / 20:.2f}x the 20 scenes/s target)")  # fmt: skip
        baseline = rows_per_second(full, 1, reread_map=True, limit=args.baseline_scenes)
        print(f"baseline: the GPKG map read again for every scene:    {baseline:8.1f} scenes/s "
              f"(map read once + STRtree: {large / baseline:.1f}x)")  # fmt: skip
        times = stage_times(full, args.rounds)
        add_log_copies(full, args.builder_logs - 1)
        built, count = builder_per_second(full, Path(tmp) / "out")
        print(f"build_navsim, 1 process, {count} scenes incl. writing:   {built:8.1f} scenes/s")
    print("per scene: " + ", ".join(f"{name} {ms:.1f} ms" for name, ms in times.items()))


if __name__ == "__main__":
    main()
