"""Score plots: the survival function's values, and the figures write (never over a file unasked)."""

from __future__ import annotations

import numpy as np
import pytest

from read_vla.viz.scores import plot_risk_survival, plot_subscores, survival
from tests.pictures import assert_picture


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
    assert_picture(path, min_height=150)  # one row of panels, two planners
    with pytest.raises(FileExistsError):
        plot_subscores(means, ["pdms"], out=path)
    risks = {"model": np.array([0.0, 0.01, 0.4]), "expert": np.array([0.0, 0.0, 0.02])}
    figure = plot_risk_survival(risks, rho=0.1, highlight="model")
    labels = [text.get_text() for text in figure.axes[0].get_legend().get_texts()]
    assert labels == ["model (median 0.010)", "expert (median 0.000)", "rho = 0.1"]


def test_subscore_panels_span_their_values_not_the_unit_interval():
    from read_vla.viz.scores import subscore_range

    # span 0.1, padded by a quarter of it on each side
    np.testing.assert_allclose(subscore_range([0.8, 0.9, np.nan]), (0.775, 0.925))
    # a span below 0.02 is widened to 0.02, then shifted (not shrunk) to stay inside [0, 1]
    np.testing.assert_allclose(subscore_range([1.0, 1.0]), (0.97, 1.0))
    np.testing.assert_allclose(subscore_range([0.0, 0.005]), (0.0, 0.03))
    assert subscore_range([np.nan]) == (0.0, 1.0)
    assert subscore_range([0.0, 1.0]) == (0.0, 1.0)
    means = {
        "model": {"ego_progress": 0.86, "pdms": 0.83},
        "constant_velocity": {"ego_progress": 0.88, "pdms": 0.80},
        "model+refine": {"ego_progress": 0.87, "pdms": np.nan},
    }
    figure = plot_subscores(means, ["ego_progress", "pdms"], {"pdms": "PDMS"})
    progress, pdms = figure.axes
    assert [progress.get_title(), pdms.get_title()] == ["ego_progress", "PDMS"]
    low, _ = subscore_range([0.86, 0.88, 0.87])
    assert progress.get_xlim()[0] == pytest.approx(low) and low > 0.8  # the 0.02 spread fills the panel
    assert all(tick <= 1.0 for tick in pdms.get_xticks())
    # every dot carries its value; the missing one says so
    assert {text.get_text() for text in progress.texts} == {"0.860", "0.880", "0.870"}
    assert {text.get_text() for text in pdms.texts} == {"0.830", "0.800", "n/a"}
    # the refined copy shares the planner's colour, drawn hollow
    model, _, refined = progress.lines
    assert model.get_color() == refined.get_color() and refined.get_markerfacecolor() == "white"
