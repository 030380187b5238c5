"""Score plots: the survival function's values, and the figures write (never over a file unasked)."""

from __future__ import annotations

import numpy as np
import pytest

from read_vla.viz.scores import plot_risk_survival, plot_subscores, survival


def test_survival_counts_values_strictly_above():
    r, s = survival([0.5, 0.1, 0.2, 0.2])
    np.testing.assert_allclose(r, [0.0, 0.1, 0.2, 0.2, 0.5])
    # P(value > 0) = 1, P(> 0.1) = 3/4, P(> 0.2) = 1/4 (ties count once, not as above), P(> 0.5) = 0.
    np.testing.assert_allclose(s, [1.0, 0.75, 0.25, 0.25, 0.0])
    r, s = survival([0.0, 0.0, 0.3])
    assert s[0] == pytest.approx(1 / 3)  # zero risk is not above 0
    with pytest.raises(ValueError, match="NaN or Inf"):
        survival([0.1, np.nan])


def test_plots_write_and_refuse_to_overwrite(tmp_path):
    means = {
        "model": {"pdms": 0.8, "ego_progress": 0.7},
        "model+refine": {"pdms": 0.82, "ego_progress": np.nan},
    }
    path = plot_subscores(means, ["ego_progress", "pdms"], {"pdms": "PDMS"}, out=tmp_path / "bars.png")
    assert path.stat().st_size > 0
    with pytest.raises(FileExistsError):
        plot_subscores(means, ["pdms"], out=path)
    risks = {"model": np.array([0.0, 0.01, 0.4]), "expert": np.array([0.0, 0.0, 0.02])}
    figure = plot_risk_survival(risks, rho=0.1, highlight="model")
    labels = [text.get_text() for text in figure.axes[0].get_legend().get_texts()]
    assert labels == ["model (median 0.010)", "expert (median 0.000)", "rho = 0.1"]
