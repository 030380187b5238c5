"""Build a driving-QA dataset (stage 1) from any scene dataset: questions from each row's ground truth.

``build_driving_qa(scenes, out)`` reads a folder a scene builder wrote (synthetic, records,
NAVSIM; ``read_vla.data.load_scenes``), asks :func:`read_vla.data.driving_qa.driving_qa` of
every row, balances the answers of each kind per split (:func:`~read_vla.data.driving_qa.balance_pairs`)
and writes a ``datasets`` ``DatasetDict`` with the scenes' own splits, so held-out questions
are about held-out scenes. One row per scene keeps its image once::

    token      str             the scene's token
    image      datasets.Image  the scene's image, bytes as stored
    questions  list of str     one per kind asked (read_vla.data.driving_qa.QUESTIONS)
    answers    list of str     the canonical answer of each
    kinds      list of str     the kind of each
    source     str             the scene's source (synthetic, records, navsim)

Rows of a counterfactual group share one image and everything it shows; only the group's
first row (in dataset order) is asked, so a question never has two answers for one image.
Scenes with no question left after balancing are left out. ``out/qa_build.json`` records
the source, the seed, the ratio and the answer counts per split and kind. Like the scene
builders, the build goes to a temporary folder beside ``out`` that is renamed into place
only when complete, and an existing ``out`` is replaced only with ``overwrite``.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from read_vla.data.builders import _check_out, _commit, _datasets_progress, _progress
from read_vla.data.driving_qa import QUESTION_KINDS, balance_pairs, conversation_order, driving_qa

QA_BUILD_FILE = "qa_build.json"
QA_FORMAT_VERSION = "1.0"
DEFAULT_MAX_ANSWER_RATIO = 2.0  # no answer of a kind more than twice as common as its rarest
# The scene fields the questions read (the rest of a row is not decoded).
_READ = (
    "token",
    "group_id",
    "source",
    "route",
    "agents",
    "lanes",
    "drivable_area",
    "intersections",
    "red_lights",
    "red_light_states",
)


def qa_features():
    """The ``datasets.Features`` of one driving-QA row (see the module docstring)."""
    import datasets
    from datasets import Features, List, Value

    return Features(
        {
            "token": Value("string"),
            "image": datasets.Image(),
            "questions": List(Value("string")),
            "answers": List(Value("string")),
            "kinds": List(Value("string")),
            "source": Value("string"),
        }
    )


@dataclass
class QABuildReport:
    """What a driving-QA build wrote."""

    out: Path  # the dataset directory
    split_sizes: dict[str, int]  # scenes (rows) per split
    answer_counts: dict[str, dict[str, dict[str, int]]] = field(
        default_factory=dict
    )  # split -> kind -> answer

    def summary(self) -> str:
        pairs = {s: sum(sum(a.values()) for a in kinds.values()) for s, kinds in self.answer_counts.items()}
        sizes = ", ".join(
            f"{s} {self.split_sizes[s]} scenes / {pairs.get(s, 0)} questions" for s in self.split_sizes
        )
        return f"wrote driving QA to {self.out} ({sizes})"


def _split_pairs(dataset, split: str, where: Path, progress: bool) -> list[tuple[int, list]]:
    """``(row index, pairs)`` of every asked row of one split (the first of each counterfactual group)."""
    columns = dataset.select_columns([c for c in _READ if c in dataset.column_names])
    seen_groups: set[str] = set()
    asked = []
    with _progress(len(columns), f"questions {split}", progress) as bar:
        for index, row in enumerate(columns):
            bar.update()
            group = row.get("group_id") or ""
            if group:
                if group in seen_groups:
                    continue
                seen_groups.add(group)
            try:
                pairs = driving_qa(row)
            except (ValueError, TypeError, KeyError, IndexError) as error:
                raise ValueError(
                    f"{where} (split {split!r}, row {index}, token {row.get('token')!r}): cannot derive the "
                    f"driving questions ({type(error).__name__}: {error}); check the row's route, agents and map "
                    "fields against read_vla/data/schema.py, or rebuild the scene dataset"
                ) from None
            if pairs:
                asked.append((index, pairs))
    return asked


def build_driving_qa(
    scenes,
    out,
    *,
    seed: int = 0,
    max_answer_ratio: float | None = DEFAULT_MAX_ANSWER_RATIO,
    kinds: list[str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> QABuildReport:
    """Write the driving-QA dataset of the scene dataset ``scenes`` to ``out``.

    Args:
        scenes: a scene dataset folder (any builder's; ``read_vla.data.load_scenes``).
        out: output folder (created; see the module docstring for its rows).
        seed: seed of the balancing draw (the questions themselves are deterministic).
        max_answer_ratio: largest count of an answer over the rarest answer of its kind,
            per split (``balance_pairs``); ``None`` keeps every question.
        kinds: the question kinds to ask (default: all of ``QUESTION_KINDS``).
        overwrite: replace an existing ``out``.
        progress: show progress bars.

    Returns:
        The ``QABuildReport``.

    Raises:
        FileNotFoundError: no scene dataset at ``scenes`` (or no ``statistics.json``).
        FileExistsError: ``out`` exists and ``overwrite`` is not set.
        ValueError: an unknown kind, a bad ratio, a row whose fields cannot be read (named by
            split, index and token), or no question at all in the train split.
    """
    import datasets
    from datasets import Dataset, DatasetDict

    from read_vla.data.io import load_scenes

    scenes, out = Path(scenes), Path(out)
    kinds = list(QUESTION_KINDS if kinds is None else kinds)
    unknown = [k for k in kinds if k not in QUESTION_KINDS]
    if unknown or not kinds:
        raise ValueError(
            f"unknown question kind(s) {unknown or kinds}; choose from {', '.join(QUESTION_KINDS)}"
        )
    if max_answer_ratio is not None and not max_answer_ratio >= 1:
        raise ValueError(f"max_answer_ratio must be >= 1 or None, got {max_answer_ratio}")
    if scenes.resolve() == out.resolve():
        raise ValueError(f"--out {out} is the scene dataset itself; choose another folder")
    _check_out(out, overwrite)
    splits, _ = load_scenes(scenes)
    built, counts, sizes = {}, {}, {}
    for split_index, (split, dataset) in enumerate(splits.items()):
        asked = _split_pairs(dataset, split, scenes, progress)
        flat = [(row, p) for row, pairs in asked for p in pairs if p.kind in kinds]
        keep = balance_pairs(
            [p.kind for _, p in flat],
            [p.answer for _, p in flat],
            max_answer_ratio,
            seed=int(np.random.SeedSequence([seed, split_index]).generate_state(1)[0]),
        )
        per_row: dict[int, list] = {}
        for (row, pair), kept in zip(flat, keep):
            if kept:
                per_row.setdefault(row, []).append(pair)
        if not per_row:
            if split == "train":
                raise ValueError(
                    f"{scenes}: no driving question could be asked of the train split ({len(dataset)} rows); "
                    "its rows need a route or a drivable area"
                )
            continue
        order = sorted(per_row)
        source_rows = (
            dataset.select_columns(["image", "token", "source"])
            .cast_column("image", datasets.Image(decode=False))  # the stored bytes, not re-encoded
            .select(order)
        )
        built[split] = {
            "token": source_rows["token"],
            "image": source_rows["image"],
            "questions": [[p.question for p in per_row[i]] for i in order],
            "answers": [[p.answer for p in per_row[i]] for i in order],
            "kinds": [[p.kind for p in per_row[i]] for i in order],
            "source": source_rows["source"],
        }
        sizes[split] = len(order)
        tally: dict[str, Counter] = {}
        for i in order:
            for pair in per_row[i]:
                tally.setdefault(pair.kind, Counter())[pair.answer] += 1
        counts[split] = {k: dict(sorted(tally[k].items())) for k in QUESTION_KINDS if k in tally}
    if "train" not in built:
        raise ValueError(f"{scenes} has no train split; the driving-QA stage trains on 'train'")

    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.build-", dir=out.parent))
    try:
        result = work / "result"
        features = qa_features()
        with _datasets_progress(progress):
            DatasetDict({s: Dataset.from_dict(v, features=features) for s, v in built.items()}).save_to_disk(
                str(result)
            )
        info = {
            "builder": "driving_qa",
            "format_version": QA_FORMAT_VERSION,
            "scenes": str(scenes.resolve()),
            "seed": seed,
            "max_answer_ratio": max_answer_ratio,
            "kinds": kinds,
            "split_sizes": sizes,
            "answer_counts": counts,
        }
        (result / QA_BUILD_FILE).write_text(json.dumps(info, indent=2) + "\n")
        _commit(result, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return QABuildReport(out=out, split_sizes=sizes, answer_counts=counts)


def load_driving_qa(path, split: str | None = None):
    """Load a driving-QA dataset that :func:`build_driving_qa` wrote.

    Returns:
        A ``DatasetDict``, or the ``Dataset`` of ``split``.

    Raises:
        FileNotFoundError: when ``path`` holds no driving-QA build (the message says how to make one).
        KeyError: when ``split`` is missing (the message lists the splits there are).
    """
    from datasets import load_from_disk

    path = Path(path)
    if not (path / QA_BUILD_FILE).is_file() or not (path / "dataset_dict.json").is_file():
        raise FileNotFoundError(
            f"{path} holds no driving-QA dataset (no {QA_BUILD_FILE}); build one from a scene dataset with "
            f"python data_prep/build_driving_qa.py --scenes <scene folder> --out {path}"
        )
    splits = load_from_disk(str(path))
    if split is None:
        return splits
    if split not in splits:
        raise KeyError(f"{path} has no split {split!r}; it has {', '.join(splits)}")
    return splits[split]


class QAPairs:
    """The questions of a driving-QA split as a flat, map-style dataset: one item per question.

    Item ``i`` is ``{"token", "image", "question", "answer", "kind"}`` (the image decoded by
    ``datasets``). Usable as a ``torch.utils.data.DataLoader`` dataset.

    Args:
        dataset: one split of :func:`load_driving_qa`.
        kinds: keep only these kinds (``None`` or empty: all).
        limit: keep only the first ``limit`` questions (``None``: all).
    """

    def __init__(self, dataset, kinds: list[str] | None = None, limit: int | None = None):
        self.dataset = dataset
        index = [
            (row, position)
            for row, row_kinds in enumerate(dataset["kinds"])
            for position, kind in enumerate(row_kinds)
            if not kinds or kind in kinds
        ]
        self.index = index if limit is None else index[:limit]
        self._text = dataset.select_columns(["token", "questions", "answers", "kinds"])[:]

    def __len__(self) -> int:
        return len(self.index)

    @property
    def num_questions(self) -> int:
        """Questions in all (one per item)."""
        return len(self.index)

    @property
    def kinds(self) -> list[str]:
        return [self._text["kinds"][row][position] for row, position in self.index]

    @property
    def answers(self) -> list[str]:
        return [self._text["answers"][row][position] for row, position in self.index]

    def __getitem__(self, item: int) -> dict:
        row, position = self.index[item]
        return {
            "token": self._text["token"][row],
            "image": self.dataset[row]["image"],
            "question": self._text["questions"][row][position],
            "answer": self._text["answers"][row][position],
            "kind": self._text["kinds"][row][position],
        }


class QAConversations:
    """The questions of a driving-QA split as conversations: one item per scene, all its questions in turn.

    Item ``i`` is ``{"token", "image", "questions", "answers", "kinds"}``: scene ``i``'s questions
    (those of ``kinds``) in a seeded random order in which a follow-up comes right after the
    question it follows (:func:`read_vla.data.driving_qa.conversation_order`). One image then
    carries every answer of its scene into one loss, as DriveLM-style frame conversations do;
    held-out questions are still asked one at a time (:class:`QAPairs`). Scenes with no question
    of ``kinds`` are left out.

    Args:
        dataset: one split of :func:`load_driving_qa`.
        kinds: keep only these kinds (``None`` or empty: all).
        seed: seed of the turn orders (item ``i`` always has the same order).
    """

    def __init__(self, dataset, kinds: list[str] | None = None, seed: int = 0):
        self.dataset = dataset
        self.seed = seed
        text = dataset.select_columns(["token", "questions", "answers", "kinds"])[:]
        self._rows = []
        for row, row_kinds in enumerate(text["kinds"]):
            kept = [p for p, kind in enumerate(row_kinds) if not kinds or kind in kinds]
            if not kept:
                continue
            order = conversation_order([row_kinds[p] for p in kept], np.random.default_rng((seed, row)))
            positions = [kept[i] for i in order]
            self._rows.append(
                (
                    row,
                    text["token"][row],
                    *[[text[c][row][p] for p in positions] for c in ("questions", "answers", "kinds")],
                )
            )
        self._num_questions = sum(len(r[2]) for r in self._rows)

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def num_questions(self) -> int:
        """Questions over all conversations."""
        return self._num_questions

    @property
    def kinds(self) -> list[str]:
        return [kind for row in self._rows for kind in row[4]]

    @property
    def answers(self) -> list[str]:
        return [answer for row in self._rows for answer in row[3]]

    def __getitem__(self, item: int) -> dict:
        row, token, questions, answers, kinds = self._rows[item]
        return {
            "token": token,
            "image": self.dataset[row]["image"],
            "questions": list(questions),
            "answers": list(answers),
            "kinds": list(kinds),
        }
