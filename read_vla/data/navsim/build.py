"""Build scene datasets from NAVSIM / OpenScene: resumable per log, parallel over logs, sharded.

Input (NAVSIM's layout): ``DATA_ROOT/navsim_logs/SPLIT/*.pkl`` and
``DATA_ROOT/sensor_blobs/SPLIT/<log>/CAM_F0/<image token>.jpg``, maps under ``MAPS_ROOT``.

Output: the layout of ``read_vla.data.builders`` (``dataset_dict.json``, one folder per
split, ``statistics.json``, ``build.json``, ``rejects.jsonl`` when anything was skipped),
loadable with ``read_vla.data.load_scenes``. With ``shard=(i, n)`` the build covers every
``n``-th log (sorted by name) from the ``i``-th and writes ``OUT/shard-<i>-of-<n>/``;
``read_vla.data.navsim.merge.merge_datasets`` joins shards, or separately built splits (navtrain and navtest), into
one dataset.

Nothing half-written appears at ``OUT``: each finished log is kept as an Arrow part in
``.<OUT name>.partial/`` beside it (written under a temporary name and renamed), a rerun
with the same settings skips the finished logs, and ``OUT`` appears, through the staging
and rename of ``read_vla.data.builders``, only once every log is done. A build that stops
before finishing any log (a wrong ``--maps-root``, say) leaves no ``.partial`` folder.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
from collections import Counter
from dataclasses import asdict
from pathlib import Path

from read_vla.data.builders import (
    FORMATS,
    BuildReport,
    _check_out,
    _commit,
    _SplitWriters,
    _write_metadata,
    _write_rejects,
    hashed_split,
    worker_context,
)
from read_vla.data.dataset_statistics import StatisticsAccumulator
from read_vla.data.records import SPLITS
from read_vla.data.schema import SCHEMA_VERSION, encode_row, scene_features
from read_vla.files import write_text_atomic
from read_vla.workers import start_pool

from .pickles import NavsimDataError, load_log
from .scenes import SceneFilter, select_scenes

PARTS_DIR = "logs"
SETTINGS_FILE = "settings.json"
_STATISTICS_COLUMNS = ["trajectory", "ego_velocity", "ego_acceleration", "command"]


class _TableWriters(_SplitWriters):
    """The builders' per-split Arrow writers, also taking whole tables (finished log parts)."""

    def write_table(self, split: str, table) -> None:
        self._writers[split].write_table(table)
        self.sizes[split] += table.num_rows


def default_output_split(split: str) -> str:
    """Our split for NAVSIM's ``split``: ``test`` for test logs (navtest, ...), else ``train``."""
    return "test" if "test" in split.lower() else "train"


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)`` with ``0 <= I < N``."""
    try:
        index, count = (int(part) for part in str(text).split("/"))
    except ValueError:
        raise ValueError(f"--shard must be I/N with integers 0 <= I < N (e.g. 0/4), got {text!r}") from None
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"--shard must be I/N with 0 <= I < N, got {text!r}")
    return index, count


def shard_name(index: int, count: int) -> str:
    return f"shard-{index}-of-{count}"


# ---------------------------------------------------------------------------- one log (worker)
_WORKER: dict = {}


def _init_worker(settings: dict) -> None:
    from .rows import RowOptions

    _WORKER.clear()
    _WORKER.update(settings)
    _WORKER["row_options"] = RowOptions(**settings["row_options"])
    _WORKER["scene_filter"] = SceneFilter(**settings["scene_filter"])  # token list back to a frozenset


def _write_json(path: Path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def _build_log(log_path: str) -> dict:
    """Rows of one log into ``PARTS_DIR/<log>.arrow``; returns the log's summary (or its error)."""
    # Encoding a row makes thousands of small lists; with the map and the imports alive every
    # cyclic-GC pass walks them all (measured: encode_row 16 ms with it, 0.8 ms without).
    # Rows hold no reference cycles, so collection waits until the log is done.
    enabled = gc.isenabled()
    gc.disable()
    try:
        return _build_log_rows(Path(log_path))
    finally:
        if enabled:
            gc.enable()


def _build_log_rows(log_path: Path) -> dict:
    from datasets.arrow_writer import ArrowWriter

    from .maps import get_map
    from .rows import scene_row

    settings = _WORKER
    name = log_path.stem
    parts = Path(settings["work"]) / PARTS_DIR
    summary = {"log": name, "file": str(log_path), "scenes": 0, "tokens": [], "rejects": []}
    scene_filter: SceneFilter = settings["scene_filter"]
    try:
        frames = load_log(log_path)
        if len(frames) < scene_filter.num_frames:
            raise NavsimDataError(
                log_path,
                f"log has {len(frames)} frames, shorter than one scene ({scene_filter.num_history_frames} history "
                f"+ {scene_filter.num_future_frames} future frames)",
            )
        chosen = select_scenes(frames, scene_filter)
        map_ = None
        if chosen:
            location = frames[chosen[0]].get("map_location")
            if not isinstance(location, str) or not location:
                raise NavsimDataError(log_path, "frames name no map_location")
            map_ = get_map(settings["maps_root"], location)
    except NavsimDataError as error:
        return _log_failed(summary, error, settings, parts)
    temporary = parts / f"{name}.arrow.tmp"
    writer = None  # rows stream into the part as they are built: a long log never sits in memory
    try:
        for current in chosen:
            try:
                row = scene_row(
                    frames,
                    current,
                    log_file=log_path,
                    sensor_root=settings["sensor_root"],
                    map_=map_,
                    options=settings["row_options"],
                )
            except NavsimDataError as error:
                if not settings["skip_invalid"]:
                    if writer is not None:
                        writer.close()
                        writer = None
                    temporary.unlink(missing_ok=True)
                    return {**summary, "error": error.to_dict()}
                summary["rejects"].append(error.to_dict())
                continue
            if writer is None:
                writer = ArrowWriter(features=scene_features(), path=str(temporary))
            writer.write(encode_row(row))
            summary["tokens"].append(row["token"])
        if writer is not None:
            writer.finalize()
    finally:
        if writer is not None:
            writer.close()
    if summary["tokens"]:
        os.replace(temporary, parts / f"{name}.arrow")
    temporary.unlink(missing_ok=True)
    summary["scenes"] = len(summary["tokens"])
    _write_json(parts / f"{name}.json", summary)
    return summary


def _log_failed(summary: dict, error: NavsimDataError, settings: dict, parts: Path) -> dict:
    if not settings["skip_invalid"]:
        return {**summary, "error": error.to_dict()}
    summary["rejects"].append(error.to_dict())
    _write_json(parts / f"{summary['log']}.json", summary)
    return summary


def _pool(num_proc: int, settings: dict):
    """Worker processes started fresh (``worker_context``): no forked map caches or locks."""
    context = worker_context("read_vla.data.navsim.rows")  # imported once, not once per worker
    return start_pool(context, num_proc, _init_worker, (settings,))


# ---------------------------------------------------------------------------- the build
def _log_files(logs_dir: Path, scene_filter: SceneFilter) -> tuple[list[Path], list[str]]:
    files = sorted(logs_dir.glob("*.pkl"))
    missing: list[str] = []
    if scene_filter.log_names is not None:
        wanted = set(scene_filter.log_names)
        missing = sorted(wanted - {f.stem for f in files})
        files = [f for f in files if f.stem in wanted]
    return files, missing


def _prepare_work(work: Path, settings: dict, overwrite: bool) -> None:
    """Create the resumable work folder, or check that the one found was made with ``settings``."""
    file = work / SETTINGS_FILE
    settings = json.loads(json.dumps(settings))  # tuples as lists, as the file holds them
    if work.exists() and overwrite:
        shutil.rmtree(work)
    if work.exists():
        found = json.loads(file.read_text()) if file.is_file() else None
        if found != settings:
            changed = sorted(k for k in settings if found is None or found.get(k) != settings[k])
            raise FileExistsError(
                f"{work} holds an unfinished build with other settings ({', '.join(changed) or 'unreadable'}); "
                "rerun with the same settings to resume it, or pass --overwrite to start again"
            )
        return
    (work / PARTS_DIR).mkdir(parents=True)
    _write_json(file, settings)


def _check_build_settings(output_split, val_fraction, test_fraction, num_proc, format) -> None:
    """Refuse split fractions, worker counts and formats build_navsim cannot honour, one line each."""
    for name, value in (("val_fraction", val_fraction), ("test_fraction", test_fraction)):
        if not 0.0 <= value < 1.0:
            raise ValueError(f"{name} must lie in [0, 1), got {value}")
        if value and output_split != "train":
            raise ValueError(f"{name} splits training logs; it needs output_split='train'")
    if val_fraction + test_fraction >= 1.0:
        raise ValueError(
            f"val_fraction + test_fraction must leave logs to train on, got {val_fraction} + {test_fraction}"
        )
    if not isinstance(num_proc, int) or num_proc < 1:
        raise ValueError(f"num_proc must be a positive integer, got {num_proc!r}")
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")


def _navsim_inputs(data_root: Path, split: str, maps_root: Path, scene_filter, skip_invalid: bool):
    """The split's log folder, sensor folder, log files and the filter's missing logs (refused
    unless ``skip_invalid``), each missing folder with one line naming the setting to fix."""
    logs_dir = data_root / "navsim_logs" / split
    sensor_root = data_root / "sensor_blobs" / split
    if not logs_dir.is_dir():
        raise FileNotFoundError(
            f"{logs_dir} does not exist; --data-root (OPENSCENE_DATA_ROOT) must hold navsim_logs/{split}/"
        )
    if not sensor_root.is_dir():
        raise FileNotFoundError(f"{sensor_root} does not exist; download the sensor blobs of split {split!r}")
    if not maps_root.is_dir():
        raise FileNotFoundError(f"maps root {maps_root} does not exist; set --maps-root (NUPLAN_MAPS_ROOT)")
    files, missing_logs = _log_files(logs_dir, scene_filter)
    missing_rejects = [
        NavsimDataError(
            logs_dir / f"{name}.pkl",
            "log pickle named by the scene filter's log_names does not exist; "
            "download it or drop it from the filter",
        ).to_dict()
        for name in missing_logs
    ]
    if missing_rejects and not skip_invalid:
        first = missing_rejects[0]
        more = f" (and {len(missing_rejects) - 1} more)" if len(missing_rejects) > 1 else ""
        raise NavsimDataError(
            first["file"], first["reason"] + more + "; pass --skip-invalid to build without them"
        )
    return logs_dir, sensor_root, files, missing_logs, missing_rejects


def build_navsim(
    data_root,
    split: str,
    maps_root,
    out,
    *,
    scene_filter: SceneFilter | None = None,
    row_options=None,
    output_split: str | None = None,
    val_fraction: float = 0.0,
    test_fraction: float = 0.0,
    num_proc: int = 1,
    shard: tuple[int, int] | None = None,
    skip_invalid: bool = False,
    overwrite: bool = False,
    format: str = "arrow",
    progress: bool = True,
) -> BuildReport:
    """Build a scene dataset from NAVSIM logs (see the module docstring for the layout).

    Args:
        data_root: NAVSIM's ``OPENSCENE_DATA_ROOT`` (``navsim_logs/`` and ``sensor_blobs/``).
        split: the log split, e.g. ``trainval``, ``test`` or ``mini``.
        maps_root: NAVSIM's ``NUPLAN_MAPS_ROOT``.
        out: output folder (with ``shard``, the folder holding ``shard-<i>-of-<n>/``).
        scene_filter: which scenes (default: 4 history, 8 future frames, interval 1, has_route).
        row_options: ``RowOptions`` (image size, map radius).
        output_split: our split the scenes go to (default ``test`` for test logs, else ``train``).
        val_fraction: with ``output_split="train"``, the share of logs (hashed by name) that
            goes to ``validation`` instead.
        test_fraction: likewise, the share of logs that goes to ``test``.
        num_proc: worker processes, one log at a time each.
        shard: ``(i, n)``: build only logs ``i, i + n, ...`` of the sorted list.
        skip_invalid: skip bad logs and scenes (listed in ``rejects.jsonl``) instead of stopping.
        overwrite: replace an existing output (and discard an unfinished build).
        format: ``"arrow"`` or ``"parquet"``.
        progress: show a progress bar.

    Returns:
        The ``BuildReport``.

    Raises:
        NavsimDataError: at the first bad log or scene unless ``skip_invalid`` (one line
            naming the file); finished logs are kept for a rerun.
        FileExistsError: when the output exists and ``overwrite`` is False.
    """
    from .rows import RowOptions

    scene_filter = scene_filter or SceneFilter()
    row_options = row_options or RowOptions()
    data_root, maps_root, out = Path(data_root), Path(maps_root), Path(out)
    output_split = output_split or default_output_split(split)
    if output_split not in SPLITS:
        raise ValueError(f"output_split must be one of {', '.join(SPLITS)}, got {output_split!r}")
    _check_build_settings(output_split, val_fraction, test_fraction, num_proc, format)
    logs_dir, sensor_root, files, missing_logs, missing_rejects = _navsim_inputs(
        data_root, split, maps_root, scene_filter, skip_invalid
    )
    if shard is not None:
        index, count = shard
        files = files[index::count]
        out = out / shard_name(index, count)
    if not files:
        raise FileNotFoundError(
            f"{logs_dir} holds no log pickle to build" + (f" for shard {shard}" if shard else "")
        )
    _check_out(out, overwrite)
    settings = {
        "schema_version": SCHEMA_VERSION,
        "data_root": str(data_root.resolve()),
        "split": split,
        "maps_root": str(maps_root.resolve()),
        "sensor_root": str(sensor_root.resolve()),
        "scene_filter": _filter_settings(scene_filter),
        "row_options": asdict(row_options),
        "shard": list(shard) if shard else None,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / f".{out.name}.partial"
    _prepare_work(work, settings, overwrite=overwrite)
    settings.update(work=str(work), skip_invalid=bool(skip_invalid))  # a rerun may add --skip-invalid
    parts = work / PARTS_DIR
    todo = [f for f in files if not (parts / f"{f.stem}.json").is_file()]
    try:
        _run_logs(todo, settings, num_proc, len(files), progress, work)
    except BaseException:
        # Finished logs stay for a rerun to resume; a build that finished none leaves nothing.
        if not any(parts.glob("*.json")):
            shutil.rmtree(work, ignore_errors=True)
        raise
    summaries = [json.loads((parts / f"{f.stem}.json").read_text()) for f in files]
    if missing_rejects and (shard is None or shard[0] == 0):  # listed once, by the first shard
        summaries.append({"log": None, "file": None, "scenes": 0, "tokens": [], "rejects": missing_rejects})
    report = _assemble(
        work,
        out,
        summaries,
        scene_filter,
        output_split,
        (val_fraction, test_fraction),
        format,
        progress,
        info={
            "builder": "navsim",
            **{k: v for k, v in settings.items() if k != "work"},
            "output_split": output_split,
            "val_fraction": val_fraction,
            "test_fraction": test_fraction,
            "num_logs": len(files),
            "missing_log_names": missing_logs,
            "format": format,
        },
    )
    shutil.rmtree(work, ignore_errors=True)
    return report


def _filter_settings(scene_filter: SceneFilter) -> dict:
    values = asdict(scene_filter)
    values["tokens"] = None if scene_filter.tokens is None else sorted(scene_filter.tokens)
    values["log_names"] = None if scene_filter.log_names is None else list(scene_filter.log_names)
    return values


def _run_logs(
    todo: list[Path], settings: dict, num_proc: int, total: int, progress: bool, work: Path
) -> None:
    """Build every log of ``todo``; stop at the first error unless ``skip_invalid``."""
    from tqdm.auto import tqdm

    done = total - len(todo)
    with tqdm(
        total=total, initial=done, desc="NAVSIM logs", unit="log", disable=not progress, dynamic_ncols=True
    ) as bar:
        if num_proc <= 1:
            _init_worker(settings)
            results = map(_build_log, map(str, todo))
            pool = None
        else:
            pool = _pool(min(num_proc, max(1, len(todo))), settings)
            results = pool.imap_unordered(_build_log, map(str, todo), chunksize=1)
        scenes = 0
        try:
            for summary in results:
                if summary.get("error"):
                    error = summary["error"]
                    finished = any((work / PARTS_DIR).glob("*.json"))
                    kept = (
                        f"; the logs finished so far are kept in {work} and a rerun resumes after them"
                        if finished
                        else ""
                    )
                    raise NavsimDataError(
                        error["file"],
                        f"{error['reason']} (pass --skip-invalid to skip it{kept})",
                        token=error["token"],
                        kind=error["kind"],
                    )
                scenes += summary["scenes"]
                bar.set_postfix(scenes=scenes)
                bar.update()
        finally:
            if pool is not None:
                pool.terminate()


def _assemble(
    work: Path,
    out: Path,
    summaries: list[dict],
    scene_filter: SceneFilter,
    output_split: str,
    fractions: tuple[float, float],
    format: str,
    progress: bool,
    info: dict,
) -> BuildReport:
    """Join the finished log parts into the dataset at ``out`` (staged, then renamed into place)."""
    from datasets import Dataset

    staging = work / "staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    writers = _TableWriters(staging)
    accumulator = StatisticsAccumulator()
    fallback = StatisticsAccumulator()
    rejects = [entry for summary in summaries for entry in summary["rejects"]]
    remaining = scene_filter.max_scenes
    tokens: dict[str, str] = {}
    for summary in summaries:
        if not summary["scenes"] or remaining == 0:
            continue
        for token in summary["tokens"]:
            if token in tokens:
                raise NavsimDataError(
                    summary["file"], f"scene token {token} also appears in log {tokens[token]}"
                )
            tokens[token] = summary["log"]
        split = output_split
        if output_split == "train" and any(fractions):
            split = hashed_split(summary["log"], *fractions)
        table = Dataset.from_file(str(work / PARTS_DIR / f"{summary['log']}.arrow")).data.table
        if remaining is not None:
            table = table.slice(0, remaining)
            remaining -= table.num_rows
        writers.write_table(split, table)
        for row in table.select(_STATISTICS_COLUMNS).to_pylist():
            (accumulator if split == "train" else fallback).add(row)
    if not any(writers.sizes.values()):
        requested = info["scene_filter"]["tokens"]
        hint = (
            f"none of the {len(requested)} tokens of --tokens is in these logs"
            if requested
            else "check --split, --num-history/--num-future and the routes of the logs"
        )
        raise ValueError(f"no scene was built from {len(summaries)} log(s) ({len(rejects)} rejected): {hint}")
    sizes = {split: count for split, count in writers.sizes.items() if count}
    result = staging / "result"
    writers.finish(result, format, progress)
    # A test-only build (navtest) has no train split; its statistics then describe what it holds.
    statistics = (accumulator if len(accumulator) else fallback).compute(split_sizes=sizes)
    found = set(tokens)
    requested = info["scene_filter"]["tokens"]
    info = dict(info)
    info["scene_filter"] = dict(
        info["scene_filter"], tokens=None, num_tokens=None if requested is None else len(requested)
    )
    info.update(
        split_sizes=sizes,
        statistics_split="train" if len(accumulator) else "+".join(sizes),
        num_rejected=len(rejects),
        tokens_not_found=None if requested is None else len(set(requested) - found),
    )
    _write_metadata(result, statistics, info)
    rejects_path = _write_rejects(result, out, rejects)
    _commit(result, out)
    return BuildReport(
        out=out,
        split_sizes=sizes,
        statistics=statistics,
        num_rejected=len(rejects),
        reject_reasons=dict(Counter(entry["kind"] for entry in rejects)),
        rejects_path=rejects_path,
    )
