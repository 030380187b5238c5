"""The ablation report's picture: each variant's PDMS and collision rate with their intervals."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from read_vla.files import atomic_file


def plot_ablation(report: dict, out) -> Path:
    """PDMS and collision rate per variant of an ablation report, with their 95% intervals.

    Replaces ``out`` (the report is rewritten as runs finish), through a staged file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, e in report["variants"].items() if e["runs"]]
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.45 * len(names) + 1.6), sharey=True)
    for ax, metric, label in (
        (axes[0], "pdms", "PDMS (higher is better)"),
        (axes[1], "collision_rate", "collision rate (lower is better)"),
    ):
        means = [report["variants"][n]["mean"].get(metric) for n in names]
        halves = [report["variants"][n]["ci95"].get(metric) for n in names]
        means = [np.nan if m is None else m for m in means]
        halves = [0.0 if h is None or math.isnan(h) else h for h in halves]
        y = np.arange(len(names))
        colors = ["tab:blue" if n == "read" else "tab:gray" for n in names]
        ax.barh(y, means, xerr=halves, color=colors, capsize=3)
        reference = report["variants"].get("read", {}).get("mean", {}).get(metric)
        if reference is not None and not math.isnan(reference):
            ax.axvline(reference, color="tab:blue", linestyle="--", linewidth=1)
        ax.set_xlabel(label)
        ax.set_yticks(y, names)
        high = [min(1.0, m + h) for m, h in zip(means, halves) if not math.isnan(m)]
        low = [max(0.0, m - h) for m, h in zip(means, halves) if not math.isnan(m)]
        if high:  # both metrics live in [0, 1]; zoom on the spread of the variants
            span = max(high) - min(low)
            ax.set_xlim(max(0.0, min(low) - 0.15 * span - 1e-3), min(1.0, max(high) + 0.15 * span + 1e-3))
    axes[0].invert_yaxis()  # shared: the suite's order from the top
    fig.suptitle(f"Ablation ({report['suite']}, {len(report['seeds'])} seed(s), 95% intervals)")
    fig.tight_layout()
    out = Path(out)
    with atomic_file(out) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return out
