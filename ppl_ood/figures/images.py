"""Figs. 3, 7 and 8: images with sampled VAE reconstructions, and histograms of the NLL."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from enum import Enum

import numpy as np
from matplotlib.figure import Figure

from ppl_ood.config import choose
from ppl_ood.figures.common import check_finite, default_groups, image_array, new_figure


def reconstructions_figure(
    images: np.ndarray,
    recon: np.ndarray,
    labels: Sequence[str],
    groups: Sequence[str] | None = None,
    title: str = "",
) -> Figure:
    """Images with K sampled VAE reconstructions underneath (the paper's Figs. 3 and 7).

    One column per image, the input on top and its K reconstructions below; consecutive
    columns of different groups (for example train and test) are separated by a gap.

    Args:
        images: (N, H, W, 3) uint8 images (or floats in [0, 1]), e.g. (N, 36, 64, 3).
        recon: (N, K, H, W, 3) sampled reconstructions of each image (``vae.sample_x``).
        labels: N column titles, e.g. ``["Train 1", "Train 2", "Test 1", "Test 2"]``.
        groups: N group names; None to read them from ``labels`` without trailing digits.
        title: Figure title.

    Returns:
        The figure.
    """
    img = image_array(images, "images", 1)
    rec = image_array(recon, "recon", 2)
    n = img.shape[0]
    if rec.shape[0] != n or rec.shape[2:] != img.shape[1:]:
        raise ValueError(
            f"recon: shape {rec.shape} must be (N, K, H, W, 3) matching images {img.shape}"
        )
    labels = list(labels)
    if len(labels) != n:
        raise ValueError(f"labels: {len(labels)} labels for {n} images; give one per image")
    grp = default_groups(labels) if groups is None else [str(g) for g in groups]
    if len(grp) != n:
        raise ValueError(f"groups: {len(grp)} groups for {n} images; give one per image")
    k = rec.shape[1]
    cols: list[int | None] = []
    for i in range(n):
        if i and grp[i] != grp[i - 1]:
            cols.append(None)  # spacer between blocks
        cols.append(i)
    h, w = img.shape[1:3]
    cw = 1.3  # inches per image column
    widths = [1.0 if c is not None else 0.25 for c in cols]
    fig = new_figure(0.9 + cw * sum(widths), 0.35 + (cw * h / w + 0.12) * (k + 1) + 0.3)
    gs = fig.add_gridspec(k + 1, len(cols), width_ratios=widths, wspace=0.05, hspace=0.08)
    first = True
    for j, c in enumerate(cols):
        if c is None:
            continue
        for r in range(k + 1):
            ax = fig.add_subplot(gs[r, j])
            ax.imshow(img[c] if r == 0 else rec[c, r - 1], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(labels[c], fontsize=8)
            if first:
                ax.set_ylabel("input" if r == 0 else f"recon. {r}", fontsize=8)
            if r == 1:
                for s in ax.spines.values():
                    s.set_visible(True)
        first = False
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.02, top=0.86 if title else 0.9)
    return fig


# ----------------------------------------------------------------------------- Fig. 8
class NLLUnit(str, Enum):
    """Unit of :func:`nll_histogram_figure`'s horizontal axis."""

    NATS = "nats"
    """Nats per image (what ``vae.nll`` returns)."""

    BITS_PER_DIM = "bits/dim"
    """Bits per pixel channel: nats / (dims * ln 2), comparable across image sizes."""


def nll_histogram_figure(
    nll_by_split: Mapping[str, np.ndarray],
    bins: int = 50,
    unit: NLLUnit | str = NLLUnit.NATS,
    dims: int = 36 * 64 * 3,
    title: str = "",
    density: bool = True,
) -> Figure:
    """Overlaid histograms of the VAE's negative log-likelihood per split (the paper's Fig. 8).

    Args:
        nll_by_split: Split name (``"train"``, ``"test"``) -> (n,) NLL in nats per image.
        bins: Number of bins, shared by all splits.
        unit: :class:`NLLUnit` (``"nats"`` or ``"bits/dim"``).
        dims: Dimensions per image for bits/dim (36 * 64 * 3 = 6912).
        title: Axes title.
        density: Normalise each histogram (splits of different sizes stay comparable).

    Returns:
        The figure (one axes).
    """
    u = choose(NLLUnit, unit, "unit")
    if not isinstance(nll_by_split, Mapping) or not nll_by_split:
        raise ValueError("nll_by_split: pass a non-empty dict of split name -> (n,) NLL array")
    if int(bins) < 1:
        raise ValueError(f"bins: {bins} must be >= 1")
    vals = {}
    for name, v in nll_by_split.items():
        a = np.asarray(v, dtype=np.float64)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"nll_by_split[{name!r}]: expected a non-empty (n,) array, {a.shape}")
        check_finite(a, f"nll_by_split[{name!r}]")
        vals[name] = a / (dims * np.log(2.0)) if u is NLLUnit.BITS_PER_DIM else a
    allv = np.concatenate(list(vals.values()))
    lo, hi = float(allv.min()), float(allv.max())
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    edges = np.linspace(lo, hi, int(bins) + 1)
    fig = new_figure(6.0, 4.0)
    ax = fig.add_subplot()
    for i, (name, a) in enumerate(vals.items()):
        c = f"C{i}"
        ax.hist(a, edges, density=density, color=c, alpha=0.35, label=f"{name} (n={a.size})")
        ax.hist(a, edges, density=density, color=c, histtype="step", lw=1.2)
        ax.axvline(np.median(a), color=c, ls="--", lw=0.9)
    ax.set_xlabel("NLL (nats per image)" if u is NLLUnit.NATS else "NLL (bits per dimension)")
    ax.set_ylabel("density" if density else "count")
    ax.legend(fontsize=8, title="dashed: medians", title_fontsize=7)
    ax.grid(alpha=0.3, lw=0.5)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


