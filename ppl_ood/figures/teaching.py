"""Figures that show how the rule decides: the pieces of the posterior predictive [III-D].

* :func:`rule_scatter_figure`: each motion's mean against std of the time to collision, per
  group (familiar, unfamiliar), with the rule's boundary ``mean - beta * std = 2 s`` for several
  beta: the motions left of a line are the ones the car hands over at that beta;
* :func:`ttc_histogram_figure`: the S time-to-collision samples of a few images, familiar beside
  unfamiliar, with mean and mean - beta * std marked;
* :func:`curve_fan_figure`: the S sampled 16-step collision-probability curves of one image
  and action sequence (one curve per sample of z, x and w), with their mean.

All take numpy arrays and return a :class:`matplotlib.figure.Figure`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from ppl_ood.figures.common import SPARE_COLOURS, check_finite, new_figure

__all__ = ["curve_fan_figure", "rule_scatter_figure", "ttc_histogram_figure"]


def rule_scatter_figure(
    groups: Mapping[str, tuple[np.ndarray, np.ndarray]],
    betas: Sequence[float] = (0.0, 1.0, 2.0),
    threshold: float = 2.0,
    title: str = "",
    max_points: int = 2000,
    seed: int = 0,
) -> Figure:
    """Mean against std of the time to collision per motion, with the rule's lines.

    Args:
        groups: Name -> ``(ttc_mean (N,), ttc_std (N,))`` in seconds.
        betas: The betas whose boundary ``mean = threshold + beta * std`` is drawn.
        threshold: Seconds (the paper: 2).
        title: Figure title.
        max_points: At most this many points per group (a seeded subsample).
        seed: Seed of the subsample.
    """
    if not groups:
        raise ValueError("groups: pass a non-empty dict of name -> (ttc_mean, ttc_std)")
    fig = new_figure(5.0, 4.0)
    ax = fig.add_subplot()
    rng = np.random.default_rng(seed)
    top = 0.0
    for k, (name, (mean, std)) in enumerate(groups.items()):
        mean, std = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
        check_finite(mean, f"groups[{name!r}] mean")
        check_finite(std, f"groups[{name!r}] std")
        if mean.shape != std.shape or mean.ndim != 1:
            raise ValueError(f"groups[{name!r}]: mean and std must be (N,) arrays of one length")
        pick = rng.permutation(len(mean))[:max_points]
        colour = SPARE_COLOURS[k % len(SPARE_COLOURS)]
        ax.scatter(std[pick], mean[pick], s=5, alpha=0.4, color=colour,
                   label=f"{name} ({len(mean)})")  # fmt: skip
        top = max(top, float(std.max(initial=0.0)))
    s = np.linspace(0.0, max(top, 0.1) * 1.05, 50)
    for beta in betas:
        ax.plot(s, threshold + beta * s, color="k", lw=1,
                ls=["-", "--", ":", "-."][int(beta) % 4] if float(beta).is_integer() else "-",
                label=f"mean = {threshold:g} + {beta:g} std")  # fmt: skip
    ax.set_xlabel("std of time to collision (s)")
    ax.set_ylabel("mean time to collision (s)")
    ax.set_title(title or "hand over below a line: mean - beta * std < 2 s", fontsize=9)
    ax.legend(fontsize=6, loc="lower right")
    return fig


def ttc_histogram_figure(
    samples: Mapping[str, np.ndarray],
    beta: float = 1.0,
    threshold: float = 2.0,
    title: str = "",
) -> Figure:
    """The S time-to-collision samples of each named image, one panel each.

    Args:
        samples: Name (e.g. ``"familiar"``, ``"unfamiliar"``) -> (S,) samples in seconds.
        beta: The marked mean - beta * std.
        threshold: Seconds, marked.
        title: Figure title.
    """
    if not samples:
        raise ValueError("samples: pass a non-empty dict of name -> (S,) samples")
    fig = new_figure(3.0 * len(samples), 2.6)
    axes = np.atleast_1d(fig.subplots(1, len(samples), sharey=True))
    for ax, (name, t) in zip(axes, samples.items()):
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        check_finite(t, f"samples[{name!r}]")
        mu, sd = t.mean(), t.std()
        ax.hist(t, bins=np.linspace(0.0, 4.25, 18), color="0.6")
        ax.axvline(mu, color="k", label=f"mean {mu:.2f}")
        ax.axvline(mu - beta * sd, color="tab:orange", ls="--", label=f"mean - {beta:g} std")
        ax.axvline(threshold, color="tab:red", ls=":", label=f"{threshold:g} s")
        verdict = "hand over" if mu - beta * sd < threshold else "drive"
        ax.set_title(f"{name}: std {sd:.2f} s, {verdict}", fontsize=8)
        ax.set_xlabel("time to collision (s)")
        ax.legend(fontsize=6)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def curve_fan_figure(
    probs: np.ndarray,
    step_seconds: float = 0.25,
    title: str = "",
) -> Figure:
    """The S sampled curves P(collided by step t) of one motion, and their mean.

    Args:
        probs: (S, 16) per-sample cumulative collision probabilities.
        step_seconds: Seconds per step (the paper: 0.25).
        title: Figure title.
    """
    p = np.asarray(probs, dtype=np.float64)
    check_finite(p, "probs")
    if p.ndim != 2:
        raise ValueError(f"probs: expected (S, 16), got shape {p.shape}")
    t = step_seconds * np.arange(1, p.shape[1] + 1)
    fig = new_figure(4.0, 3.0)
    ax = fig.add_subplot()
    for row in p:
        ax.plot(t, row, color="tab:blue", alpha=0.25, lw=0.8)
    ax.plot(t, p.mean(0), color="k", lw=2, label="mean over samples")
    ax.set_ylim(0, 1)
    ax.set_xlabel("seconds ahead")
    ax.set_ylabel("P(collided by then)")
    ax.set_title(title or f"{len(p)} samples of (z, x, w)", fontsize=9)
    ax.legend(fontsize=7)
    return fig
