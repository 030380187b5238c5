"""Join scene datasets: the shards of one NAVSIM build, or navtrain and navtest built apart.

Splits of the same name are concatenated in the order given (the builders' staging and
rename, so nothing half-written appears), statistics are recomputed from the joined train
split, and rejects are joined too.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from read_vla.data.builders import (
    BUILD_FILE,
    FORMATS,
    REJECTS_FILE,
    BuildReport,
    _check_out,
    _commit,
    _write_metadata,
    _write_rejects,
)
from read_vla.data.dataset_statistics import StatisticsAccumulator
from read_vla.data.schema import SCHEMA_VERSION

from .build import _STATISTICS_COLUMNS, _TableWriters, shard_name


def _dataset_folders(sources: Sequence) -> list[Path]:
    """Every dataset folder named in ``sources`` (a folder of ``shard-*-of-*`` counts as its shards)."""
    folders = []
    for source in map(Path, sources):
        shards = sorted(source.glob("shard-*-of-*"))
        if shards and not (source / "dataset_dict.json").is_file():
            count = int(shards[0].name.rsplit("-", 1)[1])
            expected = {shard_name(i, count) for i in range(count)}
            found = {s.name for s in shards if s.is_dir() and not s.name.endswith(".partial")}
            if found != expected:
                missing = ", ".join(sorted(expected - found)) or "none"
                raise FileNotFoundError(
                    f"{source} lacks finished shard(s) {missing} (or mixes shard counts); build them first"
                )
            folders.extend(source / name for name in sorted(expected, key=lambda n: int(n.split("-")[1])))
        else:
            folders.append(source)
    return folders


def merge_datasets(
    sources: Sequence, out, *, overwrite: bool = False, format: str = "arrow", progress: bool = True
) -> BuildReport:
    """Join scene datasets (the shards of one build, or navtrain and navtest) into ``out``.

    Splits of the same name are concatenated in the order given; statistics are recomputed
    from the joined train split; rejects are joined too. Tokens must be unique.

    Raises:
        ValueError: for a token in two sources, or a source of another schema version.
    """
    from read_vla.data.io import load_scenes

    out = Path(out)
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    folders = _dataset_folders(sources)
    if not folders:
        raise ValueError("merge needs at least one dataset folder")
    _check_out(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / f".{out.name}.merge"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        writers = _TableWriters(work)
        accumulator = StatisticsAccumulator()
        fallback = StatisticsAccumulator()
        seen: dict[str, Path] = {}
        rejects: list[str] = []
        infos = []
        for folder in folders:
            splits, _ = load_scenes(folder)
            for split, dataset in splits.items():
                for token in dataset["token"]:
                    if token in seen:
                        raise ValueError(
                            f"scene token {token} is in both {seen[token]} and {folder}; merge each once"
                        )
                    seen[token] = folder
                table = dataset.data.table
                writers.write_table(split, table)
                for row in table.select(_STATISTICS_COLUMNS).to_pylist():
                    (accumulator if split == "train" else fallback).add(row)
            if (folder / REJECTS_FILE).is_file():
                rejects.extend(
                    line for line in (folder / REJECTS_FILE).read_text().splitlines() if line.strip()
                )
            infos.append(
                json.loads((folder / BUILD_FILE).read_text()) if (folder / BUILD_FILE).is_file() else None
            )
        sizes = {split: count for split, count in writers.sizes.items() if count}
        result = work / "result"
        writers.finish(result, format, progress)
        statistics = (accumulator if len(accumulator) else fallback).compute(split_sizes=sizes)
        _write_metadata(
            result,
            statistics,
            {
                "builder": "navsim-merge",
                "schema_version": SCHEMA_VERSION,
                "sources": [str(f.resolve()) for f in folders],
                "split_sizes": sizes,
                "num_rejected": len(rejects),
                "format": format,
                "source_builds": infos,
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
        rejects_path=rejects_path,
    )
