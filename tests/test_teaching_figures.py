"""The teaching figures: they draw what they are given and refuse bad arrays by name."""

from __future__ import annotations

import numpy as np
import pytest

from ppl_ood.figures import curve_fan_figure, rule_scatter_figure, ttc_histogram_figure


def test_rule_scatter_draws_one_boundary_per_beta_and_every_group():
    rng = np.random.default_rng(0)
    groups = {g: (rng.uniform(0, 4, 50), rng.uniform(0, 1, 50)) for g in ("train", "test")}
    fig = rule_scatter_figure(groups, betas=(0, 1, 2))
    ax = fig.axes[0]
    assert len(ax.lines) == 3 and len(ax.collections) == 2
    # the beta = 1 line is mean = 2 + std
    x, y = ax.lines[1].get_data()
    np.testing.assert_allclose(y, 2 + x)
    with pytest.raises(ValueError, match=r"groups\['bad'\] mean"):
        rule_scatter_figure({"bad": (np.array([np.nan]), np.array([0.1]))})


def test_histograms_say_which_images_the_rule_hands_over():
    fig = ttc_histogram_figure({"familiar": np.full(8, 3.5), "unfamiliar": np.linspace(0.5, 4, 8)})
    titles = [ax.get_title() for ax in fig.axes]
    assert "drive" in titles[0] and "hand over" in titles[1]


def test_fan_has_a_curve_per_sample_and_the_mean():
    p = np.sort(np.random.default_rng(0).uniform(size=(5, 16)), axis=1)
    fig = curve_fan_figure(p)
    assert len(fig.axes[0].lines) == 6
    with pytest.raises(ValueError, match="probs"):
        curve_fan_figure(p[0])
