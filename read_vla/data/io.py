"""Loading scene datasets with their statistics, whichever builder wrote them.

``load_scenes(path)`` reads a folder written by ``datasets``' ``save_to_disk`` (a
``DatasetDict`` or a single ``Dataset``) or holding Parquet shards (``<split>/*.parquet``,
``data/<split>-*.parquet`` as on the Hugging Face Hub, or ``<split>-*.parquet``), reads
``statistics.json`` beside it and checks the schema version and features.
"""

from __future__ import annotations

from pathlib import Path

from read_vla.data.dataset_statistics import STATISTICS_FILE, DatasetStatistics, compute_statistics
from read_vla.data.records import SPLITS
from read_vla.data.schema import check_compatible


def _parquet_files(path: Path) -> dict[str, list[str]]:
    """Parquet shards per split under ``path``, in name order (empty when there are none)."""
    found: dict[str, list[str]] = {}
    for split in SPLITS:
        files = sorted(path.glob(f"{split}/*.parquet")) or sorted(path.glob(f"data/{split}-*.parquet"))
        files = files or sorted(path.glob(f"{split}-*.parquet"))
        if files:
            found[split] = [str(f) for f in files]
    return found


def _load_datasets(path: Path, cache_dir=None):
    """The splits stored under ``path`` as a ``DatasetDict``."""
    from datasets import DatasetDict, load_dataset, load_from_disk

    if not path.exists():
        raise FileNotFoundError(f"dataset folder {path} does not exist")
    if not path.is_dir():
        raise NotADirectoryError(f"{path} is not a folder; give the folder a data_prep builder wrote")
    if (path / "dataset_dict.json").is_file():
        return load_from_disk(str(path))
    if (path / "state.json").is_file():  # a single Dataset saved with save_to_disk: one train split
        return DatasetDict({"train": load_from_disk(str(path))})
    files = _parquet_files(path)
    if files:
        return load_dataset("parquet", data_files=files, cache_dir=cache_dir)
    raise FileNotFoundError(
        f"{path} holds no scene dataset (no dataset_dict.json from save_to_disk and no "
        f"<split>/*.parquet shards for splits {', '.join(SPLITS)}); build one with "
        "data_prep/build_synthetic.py or data_prep/build_from_records.py"
    )


def load_statistics(path) -> DatasetStatistics:
    """The ``statistics.json`` of a dataset folder, with a message saying how to create a missing one."""
    path = Path(path)
    file = path / STATISTICS_FILE
    if not file.is_file():
        raise FileNotFoundError(
            f"{path} has no {STATISTICS_FILE} (residual scales and normalisation statistics of the "
            "train split). The data_prep builders write it; for a dataset built another way, create it "
            f"with: python -c \"from read_vla.data.io import write_dataset_statistics; write_dataset_statistics('{path}')\""
        )
    return DatasetStatistics.from_json(file)


def load_scenes(path, split: str | None = None, *, cache_dir=None):
    """Load a scene dataset and its statistics, checking the schema.

    Args:
        path: the dataset folder (as a builder wrote it).
        split: ``"train"``, ``"validation"`` or ``"test"`` for one split; ``None`` for all.
        cache_dir: where ``datasets`` caches converted Parquet shards (default: its own cache).

    Returns:
        ``(dataset, statistics)``: a ``datasets.Dataset`` for one split or a ``DatasetDict``,
        and the ``DatasetStatistics``.

    Raises:
        FileNotFoundError: no dataset, or no ``statistics.json`` (the message says how to create it).
        KeyError: the split is not in the dataset (the message lists the ones that are).
        ValueError: the dataset was built with another schema version or has other features.
    """
    path = Path(path)
    splits = _load_datasets(path, cache_dir)
    statistics = load_statistics(path)
    for name, dataset in splits.items():
        check_compatible(statistics.schema_version, dataset.features, where=f"{path} (split {name!r})")
    if split is None:
        return splits, statistics
    if split not in splits:
        raise KeyError(f"{path} has no split {split!r}; it has {', '.join(splits)}")
    return splits[split], statistics


def write_dataset_statistics(path, *, overwrite: bool = False, cache_dir=None) -> DatasetStatistics:
    """Compute ``statistics.json`` from the train split of a dataset folder that lacks it.

    Args:
        path: the dataset folder.
        overwrite: replace an existing ``statistics.json``.
        cache_dir: as in ``load_scenes``.

    Returns:
        The statistics written.
    """
    from read_vla.data.schema import SCHEMA_VERSION

    path = Path(path)
    file = path / STATISTICS_FILE
    if file.exists() and not overwrite:
        raise FileExistsError(f"{file} exists; pass overwrite=True to recompute it")
    splits = _load_datasets(path, cache_dir)
    for name, dataset in splits.items():
        check_compatible(SCHEMA_VERSION, dataset.features, where=f"{path} (split {name!r})")
    if "train" not in splits:
        raise KeyError(f"{path} has no train split to compute statistics from; it has {', '.join(splits)}")
    columns = ["trajectory", "ego_velocity", "ego_acceleration", "command"]
    train = splits["train"].select_columns(columns).with_format("numpy")
    statistics = compute_statistics(
        train["trajectory"],
        train["ego_velocity"],
        train["ego_acceleration"],
        [str(c) for c in train["command"]],
        split_sizes={name: len(dataset) for name, dataset in splits.items()},
    )
    statistics.to_json(file)
    return statistics
