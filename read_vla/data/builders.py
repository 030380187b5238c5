"""Builders that write scene datasets: the synthetic world and user records (JSONL + images).

Both stream rows from worker processes into Arrow files, compute the statistics of the
train split on the way (``read_vla.data.dataset_statistics``), and write the result to a temporary
folder beside ``out`` that is renamed into place only when the build succeeds: a failed or
interrupted build leaves nothing, and an existing ``out`` is replaced only with
``overwrite=True``.

Output layout (``format="arrow"``, loadable with ``datasets.load_from_disk`` or
``read_vla.data.load_scenes``)::

    out/dataset_dict.json, out/train/, out/validation/, out/test/   (non-empty splits only)
    out/statistics.json     dataset statistics of the train split
    out/build.json          what was built, from what, and the split sizes
    out/rejects.jsonl       records build_from_records skipped, with line, field and reason

With ``format="parquet"`` the splits are ``out/<split>/<split>-00000-of-0000N.parquet``.
"""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from read_vla.conventions import TEST_FRACTION, VAL_FRACTION
from read_vla.data.dataset_statistics import STATISTICS_FILE, DatasetStatistics, StatisticsAccumulator
from read_vla.data.records import (
    SPLITS,
    RecordError,
    RecordLimits,
    parse_record_line,
    record_to_row,
    reverses,
)
from read_vla.data.schema import SCHEMA_VERSION, encode_row, scene_features
from read_vla.geometry import points_in_any
from read_vla.workers import start_pool

FORMATS = ("arrow", "parquet")
# Share of kept records whose expert leaves its drivable_area above which the build warns.
OFFROAD_WARNING_SHARE = 0.05
REJECTS_FILE = "rejects.jsonl"
BUILD_FILE = "build.json"
PARQUET_SHARD_ROWS = 5000  # rows per Parquet shard


@dataclass
class BuildReport:
    """What a build wrote."""

    out: Path  # the dataset directory
    split_sizes: dict[str, int]  # scenes per split
    statistics: DatasetStatistics  # of the train split
    num_rejected: int = 0  # records skipped (build_from_records with skip_invalid)
    reject_reasons: dict[str, int] = field(default_factory=dict)  # skipped per field ("record": whole)
    rejects_path: Path | None = None  # rejects.jsonl, when anything was skipped
    num_reversing: int = 0  # kept records whose ego drives backwards (records.reverses)
    num_expert_offroad: int = 0  # kept records whose expert leaves its drivable_area
    warnings: list[str] = field(default_factory=list)  # e.g. a split far from its asked fraction

    def summary(self) -> str:
        sizes = ", ".join(f"{name} {count}" for name, count in self.split_sizes.items())
        text = f"wrote {sum(self.split_sizes.values())} scenes to {self.out} ({sizes})"
        if self.num_reversing:
            text += f"; {self.num_reversing} drive backwards (kept)"
        if self.num_expert_offroad:
            text += f"; {self.num_expert_offroad} experts leave their drivable_area (kept)"
        if self.num_rejected:
            reasons = ", ".join(f"{name}: {count}" for name, count in sorted(self.reject_reasons.items()))
            text += f"; rejected {self.num_rejected} record(s) ({reasons}), see {self.rejects_path}"
        return text


# ---------------------------------------------------------------------------- output folder
def _write_rejects(result: Path, out: Path, rejects: list) -> Path | None:
    """Write ``rejects`` (dicts, or JSON lines already encoded) into the staged ``result``.

    Returns where the file will be once ``result`` is committed to ``out``, or ``None``
    when nothing was rejected.
    """
    if not rejects:
        return None
    with (result / REJECTS_FILE).open("w", encoding="utf-8") as handle:
        for entry in rejects:
            handle.write((entry if isinstance(entry, str) else json.dumps(entry)) + "\n")
    return out / REJECTS_FILE


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite (overwrite=True) to replace it")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a directory; remove it or choose another --out")


def _commit(result: Path, out: Path) -> None:
    """Move the finished ``result`` folder to ``out``, replacing an old ``out`` only at the end."""
    if out.exists():
        old = out.with_name(f".{out.name}.old-{result.parent.name}")
        out.rename(old)
        result.rename(out)
        shutil.rmtree(old)
    else:
        result.rename(out)


class _SplitWriters:
    """One Arrow file per split in a staging folder, written row by row."""

    def __init__(self, staging: Path):
        from datasets.arrow_writer import ArrowWriter

        self._features = scene_features()
        self._paths = {split: staging / f"{split}.arrow" for split in SPLITS}
        self._writers = {
            split: ArrowWriter(features=self._features, path=str(p)) for split, p in self._paths.items()
        }
        self.sizes = dict.fromkeys(SPLITS, 0)

    def write(self, split: str, encoded_row: dict) -> None:
        self._writers[split].write(encoded_row)
        self.sizes[split] += 1

    def finish(self, result: Path, format: str, progress: bool) -> None:
        from datasets import Dataset, DatasetDict

        for writer in self._writers.values():
            writer.finalize()
        splits = {s: Dataset.from_file(str(self._paths[s])) for s in SPLITS if self.sizes[s]}
        if format == "arrow":
            with _datasets_progress(progress):
                DatasetDict(splits).save_to_disk(str(result))
            return
        result.mkdir()
        for split, dataset in splits.items():
            (result / split).mkdir()
            shards = max(1, -(-len(dataset) // PARQUET_SHARD_ROWS))
            for index in range(shards):
                name = f"{split}-{index:05d}-of-{shards:05d}.parquet"
                dataset.shard(shards, index, contiguous=True).to_parquet(str(result / split / name))


@contextmanager
def _datasets_progress(enabled: bool):
    """Show or hide ``datasets``' own progress bars for the block, restoring the setting after."""
    import datasets

    was_enabled = datasets.is_progress_bar_enabled()
    if was_enabled and not enabled:
        datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was_enabled and not enabled:
            datasets.enable_progress_bars()


def _write_metadata(result: Path, statistics: DatasetStatistics, build_info: dict) -> None:
    statistics.to_json(result / STATISTICS_FILE)
    (result / BUILD_FILE).write_text(json.dumps(build_info, indent=2) + "\n")


def worker_context(preload: str = __name__):
    """The ``multiprocessing`` context of the builders' workers: forkserver, or spawn where it is missing.

    Never fork: the builders run inside processes that have loaded torch (the training
    recipe builds its data in-process, tests run under pytest), and a forked child inherits
    their threads' locks half-held. Workers start from a fresh interpreter with the module
    ``preload`` imported once (forkserver), so nothing but the task travels.
    """
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([preload])
        return context
    return multiprocessing.get_context("spawn")


def _imap(function: Callable, items: Iterable, num_proc: int, chunksize: int) -> Iterator:
    """``map`` in order, in ``num_proc`` worker processes (``worker_context``) when ``num_proc > 1``."""
    if num_proc <= 1:
        yield from map(function, items)
        return
    with start_pool(worker_context(), num_proc) as pool:
        yield from pool.imap(function, items, chunksize=chunksize)


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="scene", disable=not enabled, dynamic_ncols=True)


def _check_common(num_proc: int, format: str) -> None:
    if not isinstance(num_proc, int) or num_proc < 1:
        raise ValueError(f"num_proc must be a positive integer, got {num_proc!r}")
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")


# ---------------------------------------------------------------------------- synthetic
def split_sizes(num_scenes: int, val_fraction: float, test_fraction: float) -> dict[str, int]:
    """Scenes per split: validation and test get their rounded fraction, train the rest (>= 1)."""
    if not isinstance(num_scenes, int) or num_scenes < 1:
        raise ValueError(f"num_scenes must be a positive integer, got {num_scenes!r}")
    for name, value in (("val_fraction", val_fraction), ("test_fraction", test_fraction)):
        if not 0.0 <= value < 1.0:
            raise ValueError(f"{name} must lie in [0, 1), got {value}")
    num_val = round(num_scenes * val_fraction)
    num_test = round(num_scenes * test_fraction)
    num_train = num_scenes - num_val - num_test
    if num_train < 1:
        raise ValueError(
            f"val_fraction={val_fraction} and test_fraction={test_fraction} leave no training scene "
            f"out of {num_scenes}; lower them or build more scenes"
        )
    return {"train": num_train, "validation": num_val, "test": num_test}


def scene_seed(seed: int, split: str, index: int) -> int:
    """Seed of scene ``index`` of ``split``: independent streams per (seed, split), disjoint across splits.

    Derived with ``numpy.random.SeedSequence`` so that nearby base seeds do not share scenes
    and a validation scene never reappears in train, whatever the split sizes.
    """
    state = np.random.SeedSequence([seed, SPLITS.index(split), index]).generate_state(2, dtype=np.uint32)
    return int(state[0]) << 31 ^ int(state[1])  # 63 bits


def _encode_image(image) -> dict:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", compress_level=1)  # fast; PNG stays lossless at any level
    return {"bytes": buffer.getvalue(), "path": None}


def _synthetic_task(task: tuple) -> tuple[str, list[dict]]:
    from read_vla.data.synthetic import make_scene_group

    split, seed, config = task
    rows = make_scene_group(seed, config)
    image = _encode_image(rows[0]["image"])  # a counterfactual group shares one image
    return split, [encode_row(dict(row, image=image)) for row in rows]


def build_synthetic(
    out,
    num_scenes: int,
    *,
    seed: int = 0,
    val_fraction: float = VAL_FRACTION,
    test_fraction: float = TEST_FRACTION,
    config=None,
    num_proc: int = 1,
    overwrite: bool = False,
    format: str = "arrow",
    progress: bool = True,
) -> BuildReport:
    """Build a synthetic scene dataset with train/validation/test splits of disjoint seeds.

    A sampled scene may yield several rows, a counterfactual group (one per reachable
    branch, see ``read_vla.data.synthetic.make_scene_group``); a group stays in its split.

    Args:
        out: output directory (created; see the module docstring for its layout).
        num_scenes: sampled scenes in all splits together (rows: more, with counterfactual groups).
        seed: base seed; scene seeds come from ``scene_seed(seed, split, index)``.
        val_fraction, test_fraction: shares of ``num_scenes`` for validation and test.
        config: ``read_vla.data.synthetic`` world configuration (``None`` = defaults).
        num_proc: worker processes generating scenes.
        overwrite: replace an existing ``out``.
        format: ``"arrow"`` (``save_to_disk``) or ``"parquet"`` shards.
        progress: show a progress bar.

    Returns:
        The ``BuildReport``.
    """
    out = Path(out)
    _check_common(num_proc, format)
    sizes = split_sizes(num_scenes, val_fraction, test_fraction)
    _check_out(out, overwrite)
    tasks = [(split, scene_seed(seed, split, i), config) for split in SPLITS for i in range(sizes[split])]
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.build-", dir=out.parent))
    try:
        writers = _SplitWriters(work)
        accumulator = StatisticsAccumulator()
        results = _imap(_synthetic_task, tasks, num_proc, chunksize=8)
        num_groups = dict.fromkeys(SPLITS, 0)
        with _progress(len(tasks), "synthetic scenes", progress) as bar, closing(results):
            for split, group in results:
                num_groups[split] += len(group) > 1
                for encoded in group:
                    writers.write(split, encoded)
                    if split == "train":
                        accumulator.add(encoded)
                bar.update()
        result = work / "result"
        writers.finish(result, format, progress)
        rows = {split: writers.sizes[split] for split in sizes}
        statistics = accumulator.compute(split_sizes=rows)
        _write_metadata(
            result,
            statistics,
            {
                "builder": "synthetic",
                "schema_version": SCHEMA_VERSION,
                "num_scenes": num_scenes,
                "seed": seed,
                "scene_split_sizes": sizes,
                "split_sizes": rows,
                "counterfactual_groups": num_groups,
                "config": repr(config) if config is not None else None,
                "format": format,
            },
        )
        _commit(result, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return BuildReport(out=out, split_sizes=rows, statistics=statistics)


# ---------------------------------------------------------------------------- records
RECORD_VAL_FRACTION = 0.1  # default share of logs for validation (records that name no split)
RECORD_TEST_FRACTION = 0.1  # and for test
SPLIT_METHODS = ("quota", "hash")


def _unit_hash(key: str) -> float:
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2.0**64  # uniform in [0, 1)


def hashed_split(key: str, val_fraction: float, test_fraction: float) -> str:
    """Deterministic split of ``key`` (a log name or token): the same key always lands in the same split."""
    value = _unit_hash(key)
    if value < test_fraction:
        return "test"
    if value < test_fraction + val_fraction:
        return "validation"
    return "train"


def assign_splits(
    keys: Iterable[str], val_fraction: float, test_fraction: float, method: str = "quota"
) -> dict[str, str]:
    """The split of every distinct ``key`` (a log name, or the token of a record without one).

    ``"quota"`` (the default) orders the keys by a hash and gives test and validation their
    rounded share of the keys, at least one each when the fraction is above 0 and there are
    3 keys or more, and train the rest (at least one): splits come out as asked whenever
    there are enough logs, and a log never straddles two splits. The assignment depends on
    the whole set of keys, so adding logs can move others. ``"hash"`` (``hashed_split``)
    decides each key on its own: stable as a dataset grows, but a few logs may leave a split
    empty.
    """
    if method not in SPLIT_METHODS:
        raise ValueError(f"split method must be one of {', '.join(SPLIT_METHODS)}, got {method!r}")
    keys = sorted(set(keys), key=lambda k: (_unit_hash(k), k))
    if method == "hash":
        return {key: hashed_split(key, val_fraction, test_fraction) for key in keys}
    n = len(keys)
    wanted = {}
    for name, fraction in (("test", test_fraction), ("validation", val_fraction)):
        count = round(n * fraction)
        wanted[name] = max(count, 1) if fraction > 0 and n >= 3 else count
    while n and wanted["test"] + wanted["validation"] > n - 1:  # train keeps at least one key
        bigger = "validation" if wanted["validation"] >= wanted["test"] else "test"
        wanted[bigger] -= 1
    order = ["test"] * wanted["test"] + ["validation"] * wanted["validation"]
    return {key: order[i] if i < len(order) else "train" for i, key in enumerate(keys)}


def _split_key(record, default_token: str) -> str | None:
    """The key ``assign_splits`` groups a parsed record by, ``None`` when it names its split."""
    if not isinstance(record, dict):
        return None
    if record.get("split") is not None:
        return None
    log = record.get("log_name")
    if isinstance(log, str) and log:
        return log
    token = record.get("token")
    return token if isinstance(token, str) and token else default_token


def _row_key(row: dict) -> str:
    return row["log_name"] or row["token"]


def _split_warnings(
    sizes: dict[str, int], asked: dict[str, float], num_keys: int, num_rejected: int
) -> list[str]:
    """Warnings for a split that came out empty or far from its asked share of the scenes."""
    total = sum(sizes.values())
    notes = []
    for name, fraction in asked.items():
        if fraction <= 0 or total == 0:
            continue
        share = sizes.get(name, 0) / total
        why = (
            f"splits are made of whole logs and the records come from {num_keys} log(s) "
            "(a record without log_name counts as its own log)"
        )
        if num_rejected:
            why += f", and {num_rejected} rejected record(s) are missing from their logs"
        fix = 'add logs, or name each record\'s split in its "split" field'
        if sizes.get(name, 0) == 0:
            notes.append(
                f"split {name!r} is empty although {fraction:g} of the logs was asked for: {why}; {fix}"
            )
        elif abs(share - fraction) > max(0.05, 0.5 * fraction):
            notes.append(
                f"split {name!r} holds {100 * share:.0f}% of the scenes, {100 * fraction:.0f}% was asked for: "
                f"{why}; {fix}"
            )
    return notes


def _record_task(task: tuple) -> dict:
    line, text, image_root, default_token, limits = task
    try:
        record = parse_record_line(text, line)
        if record is None:
            return {"line": line, "blank": True}
        explicit_split = record.get("split") is not None
        row, split = record_to_row(record, image_root, line=line, default_token=default_token, limits=limits)
    except RecordError as error:
        return {"line": line, "error": error.to_dict(), "text": text}
    return {
        "line": line,
        "row": encode_row(row),
        "split": split if explicit_split else None,
        "reverses": reverses(row["ego_velocity"], row["trajectory"]),
        "expert_offroad": expert_leaves_drivable_area(row),
        "text": text,
    }


def expert_leaves_drivable_area(row: dict) -> bool:
    """Whether a pose of the expert (its rear axle) lies outside every ``drivable_area`` polygon.

    False when the row has no polygons. A real expert stays on its road; many that do not
    mean polygons and poses in different frames (or units), which would make the drivable-area
    score and the non-drivable constraint wrong without an error.
    """
    polygons = [np.asarray(p, dtype=np.float64) for p in row.get("drivable_area") or []]
    if not polygons:
        return False
    points = np.asarray(row["trajectory"], dtype=np.float64)[:, :2]
    return not bool(points_in_any(points, polygons).all())


def _read_lines(path: Path) -> Iterator[tuple[int, str]]:
    with path.open(encoding="utf-8") as handle:
        yield from enumerate(handle, start=1)


def _reject_entry(error: dict, text: str) -> dict:
    try:
        record = json.loads(text)
    except json.JSONDecodeError:
        record = text.rstrip("\n")
    return {**error, "record": record}


def _record_split_keys(records: Path) -> tuple[int, list]:
    """A first pass over the JSON alone (the split of a log needs every log's name): the
    number of lines and each parsable record's split key."""
    keys, total = [], 0
    for line, text in _read_lines(records):
        total += 1
        try:
            key = _split_key(json.loads(text), f"{records.stem}-{line}") if text.strip() else None
        except json.JSONDecodeError:
            key = None  # rejected in the main pass
        if key is not None:
            keys.append(key)
    return total, keys


@dataclass
class _RecordTally:
    rejects: list = field(default_factory=list)
    num_reversing: int = 0
    num_offroad: int = 0


def _write_records(results, bar, writers, accumulator, split_of, records: Path, skip_invalid: bool):
    """Write each validated record to its split; stop at (or, ``skip_invalid``, set aside) a bad one."""
    tally = _RecordTally()
    first_line: dict[str, int] = {}
    for item in results:
        bar.update()
        if item.get("blank"):
            continue
        error = item.get("error")
        if error is None:
            row = item["row"]
            if row["token"] in first_line:
                error = RecordError(
                    f"duplicate token {row['token']!r} (first on line {first_line[row['token']]}); "
                    "tokens must be unique",
                    "token",
                    item["line"],
                ).to_dict()
        if error is not None:
            if not skip_invalid:
                raise RecordError(
                    f"{error['reason']} (pass --skip-invalid to skip bad records)",
                    error["field"],
                    error["line"],
                    file=records,
                )
            tally.rejects.append(_reject_entry(error, item["text"]))
            continue
        first_line[row["token"]] = item["line"]
        split = item["split"] or split_of.get(_row_key(row), "train")
        writers.write(split, row)
        tally.num_reversing += bool(item["reverses"])
        tally.num_offroad += bool(item["expert_offroad"])
        if split == "train":
            accumulator.add(row)
    return tally


def _check_record_build(
    records: Path,
    image_root: Path,
    out: Path,
    overwrite,
    num_proc,
    format,
    split_method,
    val_fraction,
    test_fraction,
) -> None:
    """Refuse a records build that cannot start, before any record is read."""
    _check_common(num_proc, format)
    split_sizes(1_000_000, val_fraction, test_fraction)  # validates the fractions
    if not records.is_file():
        raise FileNotFoundError(f"records file {records} does not exist")
    if not image_root.is_dir():
        raise FileNotFoundError(f"image root {image_root} is not a directory")
    _check_out(out, overwrite)
    if split_method not in SPLIT_METHODS:
        raise ValueError(f"split_method must be one of {', '.join(SPLIT_METHODS)}, got {split_method!r}")


def _offroad_warning(num_offroad: int, kept: int) -> list[str]:
    """A warning when at least ``OFFROAD_WARNING_SHARE`` of the kept experts leave their drivable area."""
    if not num_offroad or num_offroad < OFFROAD_WARNING_SHARE * kept:
        return []
    return [
        f"{num_offroad} of {kept} experts ({num_offroad / kept:.0%}) leave their drivable_area: are the "
        "polygons in the ego frame of the current pose, in metres, like the poses? The drivable-area "
        "score and the non-drivable constraint read them as given"
    ]


def build_from_records(
    records,
    image_root,
    out,
    *,
    skip_invalid: bool = False,
    overwrite: bool = False,
    num_proc: int = 1,
    val_fraction: float = RECORD_VAL_FRACTION,
    test_fraction: float = RECORD_TEST_FRACTION,
    split_method: str = "quota",
    limits: RecordLimits | None = None,
    format: str = "arrow",
    progress: bool = True,
) -> BuildReport:
    """Build a scene dataset from a JSONL file of records (``read_vla.data.records``).

    Every record is validated. By default the first bad record (in file order) stops the
    build with a ``RecordError`` naming the file, line, field and reason, and nothing is
    written. With ``skip_invalid`` bad records go to ``out/rejects.jsonl`` with their reason.

    Records go to the split they name (``"split"``); the others are grouped by ``log_name``
    (a record without one is its own group) and whole groups are given to validation and
    test with ``val_fraction`` and ``test_fraction`` (``assign_splits``), so every scene of
    a log lands in the same split. A split that comes out empty or far from its fraction
    (too few logs) is reported in ``BuildReport.warnings``.

    Args:
        records: the JSONL file.
        image_root: directory every record's ``image`` path is relative to.
        out: output directory.
        skip_invalid: skip bad records instead of stopping.
        overwrite: replace an existing ``out``.
        num_proc: worker processes validating records and reading images.
        val_fraction, test_fraction: shares of the logs for records without ``split``.
        split_method: ``"quota"`` or ``"hash"`` (see ``assign_splits``).
        limits: physical plausibility bounds (``RecordLimits``).
        format: ``"arrow"`` or ``"parquet"``.
        progress: show a progress bar.

    Returns:
        The ``BuildReport``.

    Raises:
        FileNotFoundError: when ``records`` or ``image_root`` does not exist.
        RecordError: at the first bad record unless ``skip_invalid``.
        ValueError: when no valid training record is left.
    """
    records, image_root, out = Path(records), Path(image_root), Path(out)
    _check_record_build(
        records, image_root, out, overwrite, num_proc, format, split_method, val_fraction, test_fraction
    )
    limits = limits or RecordLimits()
    stem = records.stem
    total, keys = _record_split_keys(records)
    split_of = assign_splits(keys, val_fraction, test_fraction, split_method)
    tasks = ((line, text, str(image_root), f"{stem}-{line}", limits) for line, text in _read_lines(records))
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.build-", dir=out.parent))
    try:
        result = work / "result"
        writers = _SplitWriters(work)
        accumulator = StatisticsAccumulator()
        results = _imap(_record_task, tasks, num_proc, chunksize=16)
        with _progress(total, f"records {records.name}", progress) as bar, closing(results):
            tally = _write_records(results, bar, writers, accumulator, split_of, records, skip_invalid)
        rejects, num_reversing, num_offroad = tally.rejects, tally.num_reversing, tally.num_offroad
        if not accumulator:
            raise ValueError(
                f"{records}: no valid training record "
                f"({sum(writers.sizes.values())} kept in other splits, {len(rejects)} rejected)"
            )
        writers.finish(result, format, progress)
        sizes = {split: count for split, count in writers.sizes.items() if count}
        statistics = accumulator.compute(split_sizes=sizes)
        reasons = Counter(r["field"] or "record" for r in rejects)  # "record": not one field's fault
        notes = _split_warnings(
            sizes, {"validation": val_fraction, "test": test_fraction}, len(split_of), len(rejects)
        )
        notes += _offroad_warning(num_offroad, sum(sizes.values()))
        _write_metadata(
            result,
            statistics,
            {
                "builder": "records",
                "schema_version": SCHEMA_VERSION,
                "records": str(records.resolve()),
                "image_root": str(image_root.resolve()),
                "split_sizes": sizes,
                "split_method": split_method,
                "val_fraction": val_fraction,
                "test_fraction": test_fraction,
                "num_logs": len(split_of),
                "num_rejected": len(rejects),
                "num_reversing": num_reversing,
                "num_expert_offroad": num_offroad,
                "limits": limits.to_dict(),
                "warnings": notes,
                "format": format,
            },
        )
        rejects_path = _write_rejects(result, out, rejects)
        _commit(result, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return BuildReport(
        out=out,
        split_sizes=sizes,
        statistics=statistics,
        num_rejected=len(rejects),
        reject_reasons=dict(reasons),
        rejects_path=rejects_path,
        num_reversing=num_reversing,
        num_expert_offroad=num_offroad,
        warnings=notes,
    )
