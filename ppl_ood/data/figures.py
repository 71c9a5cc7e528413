"""Figures of a motions file: a grid of sample start images, each marked with its crash step."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ppl_ood.data.controller import first_crash_step
from ppl_ood.data.storage import open_motions, read_motions
from ppl_ood.sim.car import CRASH_STEP_2S, DT


def sample_indices(n: int, count: int, seed: int = 0) -> np.ndarray:
    """``min(n, count)`` distinct motion indices, sorted, chosen by ``default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=min(n, count), replace=False))


def plot_grid(
    path: str | Path, out: str | Path, rows: int = 4, cols: int = 6, seed: int = 0
) -> Path:
    """Draw ``rows x cols`` sample images of a motions file and save them as a PNG.

    Each panel is the image at a motion's start, titled with the first collided step (``crash
    t=5 (1.50 s)``, red when within 2 s, i.e. step <= 7) or ``no crash``; the suptitle names
    the file's scenario and environment and its crash rates.

    Args:
        path: A motions ``.h5`` file.
        out: The ``.png`` to write (its folder is created).
        rows: Rows of the grid.
        cols: Columns of the grid.
        seed: Seed of the choice of motions.

    Returns:
        ``out`` as a :class:`~pathlib.Path`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open_motions(path) as f:
        n = int(f["images"].shape[0])
    idx = sample_indices(n, rows * cols, seed)
    m = read_motions(path, rows=idx)
    crash = first_crash_step(m.collided)  # (K,)
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.7, rows * 1.25 + 0.6), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.set_axis_off()
        if k >= len(idx):
            continue
        ax.imshow(m.images[k], interpolation="nearest")
        t = int(crash[k])
        if t < 0:
            title, color = f"#{idx[k]} no crash", "black"
        else:
            title = f"#{idx[k]} crash t={t} ({(t + 1) * DT:.2f} s)"
            color = "red" if t <= CRASH_STEP_2S else "darkorange"
        ax.set_title(title, fontsize=6.5, color=color, pad=2)
    scenario = m.attrs.get("scenario", "?")
    env = m.attrs.get("env_name", "?")
    rates = ""
    if "crash_rate_2s" in m.attrs:
        rates = (
            f"  (N={n}; crash within 2 s: {m.attrs['crash_rate_2s']:.0%}, "
            f"within 4 s: {m.attrs['crash_rate_4s']:.0%})"
        )
    fig.suptitle(f"{scenario} / {env}{rates}", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.96), pad=0.3)
    from ppl_ood.atomic import atomic_path

    try:  # atomic, and never through a link
        with atomic_path(out) as tmp, open(tmp, "wb") as fh:
            fig.savefig(fh, format="png", dpi=120)
    finally:
        plt.close(fig)
    return Path(out)
