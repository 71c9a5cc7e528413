"""Figures of the VAE comparison: reconstructions per setting, and validation loss per epoch."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from ppl_ood.figures.common import (
    SPARE_COLOURS,
    check_finite,
    default_groups,
    image_array,
    new_figure,
)


def settings_reconstructions_figure(
    images: np.ndarray,
    rows: Mapping[str, np.ndarray],
    labels: Sequence[str],
    groups: Sequence[str] | None = None,
) -> Figure:
    """The inputs on top, then one row per entry of ``rows`` (a setting's reconstructions).

    Args:
        images: (N, H, W, 3) inputs, uint8 or floats in [0, 1].
        rows: Row label -> (N, H, W, 3) reconstructions of the N inputs.
        labels: N column titles.
        groups: N group names (a gap between groups); None: ``labels`` without trailing digits.
    """
    img = image_array(images, "images", 1)
    recs = {k: image_array(v, f"rows[{k!r}]", 1) for k, v in rows.items()}
    n = img.shape[0]
    for k, v in recs.items():
        if v.shape != img.shape:
            raise ValueError(f"rows[{k!r}]: shape {v.shape} must equal the images' {img.shape}")
    if len(labels) != n:
        raise ValueError(f"labels: {len(labels)} labels for {n} images; give one per image")
    grp = default_groups(labels) if groups is None else list(groups)
    cols: list[int | None] = []
    for i in range(n):
        if i and grp[i] != grp[i - 1]:
            cols.append(None)
        cols.append(i)
    h, w = img.shape[1:3]
    widths = [1.0 if c is not None else 0.2 for c in cols]
    cw = 1.1
    names = ["input", *recs]
    fig = new_figure(2.4 + cw * sum(widths), 0.5 + (cw * h / w + 0.06) * len(names))
    gs = fig.add_gridspec(len(names), len(cols), width_ratios=widths, wspace=0.04, hspace=0.06)
    for j, c in enumerate(cols):
        if c is None:
            continue
        for r, name in enumerate(names):
            ax = fig.add_subplot(gs[r, j])
            ax.imshow(img[c] if r == 0 else recs[name][c], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(labels[c], fontsize=7)
            if j == 0:
                ax.set_ylabel(name, fontsize=7, rotation=0, ha="right", va="center")
    fig.subplots_adjust(left=0.2, right=0.99, bottom=0.01, top=0.95)
    return fig


def loss_curves_figure(curves: Mapping[str, Sequence[float]], ylabel: str) -> Figure:
    """One line per entry (a loss per epoch), the best epoch marked with a dot."""
    fig = new_figure(6.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    for i, (name, values) in enumerate(curves.items()):
        v = np.asarray(values, dtype=float)
        check_finite(v, f"curves[{name!r}]")
        x = np.arange(1, len(v) + 1)
        colour = SPARE_COLOURS[i % len(SPARE_COLOURS)]
        ax.plot(x, v, color=colour, label=name)
        b = int(np.argmin(v))
        ax.plot([x[b]], [v[b]], "o", color=colour)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
