"""Exact-match accuracy of driving-QA answers, per question kind, beside a majority-answer baseline.

A reply counts when it equals the canonical answer after :func:`normalize_answer` (case,
surrounding whitespace and a final full stop do not matter). Each kind also reports the
accuracy per answer, their mean (balanced accuracy: a model that always gives one answer
scores ``1 / answers`` whatever the mix) and the accuracy of always giving the training
split's commonest answer of that kind (the named baseline).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence


def normalize_answer(text: str) -> str:
    """``text`` lower-cased, stripped, without a final full stop."""
    return text.strip().lower().removesuffix(".").strip()


def majority_answers(kinds: Sequence[str], answers: Sequence[str]) -> dict[str, str]:
    """The commonest answer of each kind (ties: the first in sorted order)."""
    counts: dict[str, Counter] = {}
    for kind, answer in zip(kinds, answers):
        counts.setdefault(kind, Counter())[answer] += 1
    return {kind: min(c, key=lambda a: (-c[a], a)) for kind, c in counts.items()}


def qa_accuracy(
    kinds: Sequence[str],
    answers: Sequence[str],
    predictions: Sequence[str],
    majority: Mapping[str, str] | None = None,
) -> dict:
    """Accuracy per kind and overall.

    Args:
        kinds, answers, predictions: ``(N,)`` each question's kind, canonical answer and the
            model's reply.
        majority: the baseline's answer per kind (``majority_answers`` of the training split);
            ``None`` leaves the baseline out.

    Returns:
        ``{"num_questions", "accuracy", "balanced_accuracy", "kinds": {kind: {"num_questions",
        "accuracy", "balanced_accuracy", "majority_answer", "majority_accuracy", "answers":
        {answer: {"count", "accuracy"}}}}}``; the overall balanced accuracy is the mean over kinds.
    """
    if not len(kinds) == len(answers) == len(predictions):
        raise ValueError(
            f"kinds, answers and predictions need one entry per question, got {len(kinds)}, "
            f"{len(answers)} and {len(predictions)}"
        )
    correct = [normalize_answer(p) == normalize_answer(a) for a, p in zip(answers, predictions)]
    per_kind = {}
    for kind in sorted(set(kinds)):
        index = [i for i, k in enumerate(kinds) if k == kind]
        per_answer = {}
        for answer in sorted({answers[i] for i in index}):
            hits = [correct[i] for i in index if answers[i] == answer]
            per_answer[answer] = {"count": len(hits), "accuracy": sum(hits) / len(hits)}
        entry = {
            "num_questions": len(index),
            "accuracy": sum(correct[i] for i in index) / len(index),
            "balanced_accuracy": sum(a["accuracy"] for a in per_answer.values()) / len(per_answer),
            "answers": per_answer,
        }
        if majority is not None and kind in majority:
            entry["majority_answer"] = majority[kind]
            entry["majority_accuracy"] = sum(answers[i] == majority[kind] for i in index) / len(index)
        per_kind[kind] = entry
    return {
        "num_questions": len(kinds),
        "accuracy": sum(correct) / len(correct) if correct else float("nan"),
        "balanced_accuracy": (
            sum(k["balanced_accuracy"] for k in per_kind.values()) / len(per_kind)
            if per_kind
            else float("nan")
        ),
        "kinds": per_kind,
    }


def format_qa_table(results: Mapping) -> str:
    """One line per kind: questions, accuracy, balanced accuracy and the majority baseline."""
    lines = [f"{'kind':<18} {'n':>5} {'accuracy':>9} {'balanced':>9} {'majority':>9}"]
    for kind, entry in results["kinds"].items():
        majority = entry.get("majority_accuracy", float("nan"))
        lines.append(
            f"{kind:<18} {entry['num_questions']:>5} {entry['accuracy']:>9.3f} "
            f"{entry['balanced_accuracy']:>9.3f} {majority:>9.3f}"
        )
    lines.append(
        f"{'all':<18} {results['num_questions']:>5} {results['accuracy']:>9.3f} {results['balanced_accuracy']:>9.3f}"
    )
    return "\n".join(lines)
