"""Shared pieces of the figures: the Agg figure, atomic PNG saving, colours, input checks."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ppl_ood.atomic import atomic_path

#: Dots per inch of saved figures.
DPI = 120

#: Fixed colours of the known families (tab10), so a family keeps its colour across figures.
FAMILY_COLOURS = {
    "deterministic": "#1f77b4",
    "bootstrap": "#ff7f0e",
    "concrete_dropout": "#2ca02c",
    "bbb": "#d62728",
    "mcmc": "#9467bd",
    "deterministic+nll": "#8c564b",
}
SPARE_COLOURS = ("#e377c2", "#bcbd22", "#17becf", "#9467bd", "#8c564b", "#1f77b4")
NLL_COLOUR = "#7f7f7f"


def new_figure(width: float, height: float, layout: str | None = None) -> Figure:
    """A figure with its own Agg canvas (no pyplot, no global backend)."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout=layout)
    FigureCanvasAgg(fig)  # per-figure canvas: no pyplot, no global backend
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Write ``fig`` as a PNG atomically (temporary file in the same folder, then rename).

    Args:
        fig: The figure.
        path: Destination (``.png``); parent folders are created.
        dpi: Resolution.

    Returns:
        The path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"path: {str(path)!r} must end in .png (figures are written as PNG)")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return path


def check_finite(a: np.ndarray, arg: str) -> None:
    """Refuse NaN or infinite values in ``a``, naming the argument."""
    if not np.all(np.isfinite(a)):
        bad = int(np.sum(~np.isfinite(a)))
        raise ValueError(f"{arg}: {bad} NaN or infinite value(s); drop or fix them first")


def image_array(x: object, arg: str, lead: int) -> np.ndarray:
    """``x`` as uint8 images with ``lead`` leading axes before (36, 64, 3), checked."""
    """Check an image array of shape (*lead dims, H, W, 3), uint8 (or floats in [0, 1])."""
    a = np.asarray(x)
    if a.ndim != lead + 3 or a.shape[-1] != 3:
        want = "(N, H, W, 3)" if lead == 1 else "(N, K, H, W, 3)"
        raise ValueError(f"{arg}: expected shape {want} (channels last), got {a.shape}")
    if a.dtype != np.uint8:
        a = a.astype(np.float64)
        check_finite(a, arg)
        if a.min() < 0 or a.max() > 1:
            raise ValueError(f"{arg}: float images must lie in [0, 1]; or pass uint8")
    return a


def default_groups(labels: Sequence[str]) -> list[str]:
    """``"Train 1"`` -> ``"train"``: the label without trailing digits, lower-cased."""
    return [re.sub(r"[\s_\-#]*\d+$", "", str(lb)).strip().lower() for lb in labels]
