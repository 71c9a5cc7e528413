"""Fig. 5: drives on the top-down map, coloured by the predicted uncertainty."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import matplotlib as mpl
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from ppl_ood.figures.common import check_finite, new_figure


@dataclass(frozen=True)
class Drive:
    """One drive for :func:`drive_uncertainty_panels`.

    Attributes:
        top_down: (H, W, 3) uint8 plan view (``World.top_down``).
        extent: ``(x0, x1, y0, y1)`` in metres, as ``World.top_down`` returns it.
        trajectory: (T, 2) or (T, 3) poses (x, y[, yaw]) in metres.
        uncertainty: (T,) predicted uncertainty at each pose (e.g. the TTC std).
        title: Panel title.
    """

    top_down: np.ndarray
    extent: tuple[float, float, float, float]
    trajectory: np.ndarray
    uncertainty: np.ndarray
    title: str = ""


def _check_drive(d: Drive, arg: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    img = np.asarray(d.top_down)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{arg}top_down: expected an (H, W, 3) image, got shape {img.shape}")
    ext = np.asarray(d.extent, dtype=np.float64)
    if ext.shape != (4,) or not np.all(np.isfinite(ext)) or ext[1] <= ext[0] or ext[3] <= ext[2]:
        raise ValueError(f"{arg}extent: expected (x0, x1, y0, y1) with x0 < x1, y0 < y1: {ext}")
    tr = np.asarray(d.trajectory, dtype=np.float64)
    if tr.ndim != 2 or tr.shape[1] not in (2, 3) or tr.shape[0] < 2:
        raise ValueError(f"{arg}trajectory: expected (T, 2) or (T, 3) with T >= 2, {tr.shape}")
    check_finite(tr, f"{arg}trajectory")
    un = np.asarray(d.uncertainty, dtype=np.float64)
    if un.shape != (tr.shape[0],):
        raise ValueError(
            f"{arg}uncertainty: shape {un.shape} must be (T,) = ({tr.shape[0]},), one value per "
            "trajectory pose"
        )
    check_finite(un, f"{arg}uncertainty")
    return img, tr[:, :2], un


def drive_uncertainty_panels(
    drives: Sequence[Drive],
    vmin: float | None = None,
    vmax: float | None = None,
    title: str = "",
    label: str = "predicted uncertainty",
) -> Figure:
    """Drives on top-down maps coloured by predicted uncertainty, one colour scale (Fig. 5).

    Blue is low and red high uncertainty (the paper's colouring); the colour bar's ends read
    "certain" and "uncertain" beside the values. Fig. 5 is two panels, without and with cones.

    Args:
        drives: One :class:`Drive` per panel.
        vmin: Bottom of the colour scale; None for the minimum over all drives.
        vmax: Top of the colour scale; None for the maximum over all drives.
        title: Figure title.
        label: Colour bar label (e.g. ``"std of time to collision (s)"``).

    Returns:
        The figure.
    """
    drives = list(drives)
    if not drives or not all(isinstance(d, Drive) for d in drives):
        raise ValueError("drives: pass a non-empty sequence of Drive records")
    checked = [_check_drive(d, f"drives[{i}].") for i, d in enumerate(drives)]
    allu = np.concatenate([c[2] for c in checked])
    lo = float(allu.min()) if vmin is None else float(vmin)
    hi = float(allu.max()) if vmax is None else float(vmax)
    if hi <= lo:
        hi = lo + 1e-9
    norm = Normalize(lo, hi)
    cmap = mpl.colormaps["coolwarm"]
    ratios = [
        (float(d.extent[1]) - float(d.extent[0])) / (float(d.extent[3]) - float(d.extent[2]))
        for d in drives
    ]
    h = 4.2
    width = sum(min(max(r, 0.4), 3.0) * (h - 0.8) + 0.7 for r in ratios) + 1.0
    fig = new_figure(width, h + (0.3 if title else 0.0), layout="constrained")
    axes = fig.subplots(1, len(drives), squeeze=False)[0]
    lc = None
    for ax, d, (img, xy, un) in zip(axes, drives, checked):
        ax.imshow(img, extent=tuple(float(v) for v in d.extent), interpolation="nearest")
        segs = np.stack([xy[:-1], xy[1:]], 1)  # (T - 1, 2, 2)
        lc = LineCollection(segs, cmap=cmap, norm=norm, linewidths=3.0, capstyle="round")
        lc.set_array((un[:-1] + un[1:]) / 2.0)  # each segment: mean of its two ends
        ax.add_collection(lc)
        ax.plot(*xy[0], "o", color="k", ms=5, label="start")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(d.title, fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    cb = fig.colorbar(lc, ax=list(axes), shrink=0.85, pad=0.02)
    cb.set_label(label)
    cb.ax.text(1.0, -0.03, "certain", transform=cb.ax.transAxes, ha="center", va="top", fontsize=8)
    cb.ax.text(
        1.0, 1.03, "uncertain", transform=cb.ax.transAxes, ha="center", va="bottom", fontsize=8
    )
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def drive_uncertainty_figure(
    top_down: np.ndarray,
    extent: tuple[float, float, float, float],
    trajectory: np.ndarray,
    uncertainty: np.ndarray,
    title: str = "",
    vmin: float | None = None,
    vmax: float | None = None,
    label: str = "predicted uncertainty",
) -> Figure:
    """One drive on the top-down map coloured by predicted uncertainty (Fig. 5, one panel).

    Args:
        top_down: (H, W, 3) uint8 plan view (``World.top_down``).
        extent: ``(x0, x1, y0, y1)`` in metres.
        trajectory: (T, 2) or (T, 3) poses (x, y[, yaw]).
        uncertainty: (T,) uncertainty at each pose.
        title: Panel title.
        vmin: Bottom of the colour scale (None: the drive's minimum).
        vmax: Top of the colour scale (None: the drive's maximum).
        label: Colour bar label.

    Returns:
        The figure.
    """
    d = Drive(top_down, extent, trajectory, uncertainty, title)
    _check_drive(d, "")  # errors name this function's arguments rather than drives[0]
    return drive_uncertainty_panels([d], vmin=vmin, vmax=vmax, label=label)
