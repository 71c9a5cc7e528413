"""The animation of a risk-averse closed-loop drive (``ppl-ood drive``), from numpy arrays.

Each frame has three panels: the camera image x* at the decision; the top-down map with the path
so far, coloured by the predicted std of the time to collision (interventions as blue squares,
crashes as red crosses); and the histogram of the chosen plan's time-to-collision samples with
its mean, mean - beta * std and the 2-s threshold marked. Frames are drawn on an Agg canvas and
written as an animated GIF with Pillow (matplotlib's own image dependency).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppl_ood.atomic import atomic_path
from ppl_ood.figures.common import new_figure

__all__ = ["DriveFrames", "drive_frame", "drive_animation"]

#: Event codes (as in :mod:`ppl_ood.closed_loop`).
_INTERVENE, _CRASH = 1, 2


@dataclass(frozen=True)
class DriveFrames:
    """What the frames of one drive show.

    Attributes:
        poses: (T, 3) poses per decision (those of :class:`~ppl_ood.closed_loop.ClosedLoopDrive`).
        images: (T, 36, 64, 3) camera images.
        ttc: (T, S) the chosen plan's time-to-collision samples.
        events: (T,) event codes (0 drive, 1 ask for help, 2 crash).
        top_down: (H, W, 3) plan view; extent: its ``(x0, x1, y0, y1)`` in metres.
        beta, threshold: The rule mean - beta * std < threshold (s) marked on the histogram.
        title: Figure title.
    """

    poses: np.ndarray
    images: np.ndarray
    ttc: np.ndarray
    events: np.ndarray
    top_down: np.ndarray
    extent: tuple[float, float, float, float]
    beta: float = 1.0
    threshold: float = 2.0
    title: str = ""


def drive_frame(d: DriveFrames, t: int, std_max: float | None = None):
    """The figure of decision ``t`` (see the module docstring).

    ``std_max``: the top of the colour scale (default this drive's largest TTC std).
    """
    poses, images, events, beta, threshold = d.poses, d.images, d.events, d.beta, d.threshold
    ttc = np.asarray(d.ttc, dtype=np.float64)  # (T, S)
    if not 0 <= t < len(poses):
        raise ValueError(f"t: expected 0 <= t < {len(poses)}, got {t}")
    std = ttc.std(1)  # (T,)
    vmax = float(std_max if std_max is not None else max(std.max(), 1e-6))
    fig = new_figure(9.0, 3.0)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.4, 1.0, 1.2]})
    axes[0].imshow(images[t])
    axes[0].set_title(f"camera, decision {t}")
    axes[0].axis("off")
    ax = axes[1]
    ax.imshow(d.top_down, extent=d.extent)
    drove = events[: t + 1] == 0
    sc = ax.scatter(poses[: t + 1, 0][drove], poses[: t + 1, 1][drove], c=std[: t + 1][drove],
                    s=6, cmap="viridis", vmin=0.0, vmax=vmax)  # fmt: skip
    for code, marker, colour in ((_INTERVENE, "s", "tab:blue"), (_CRASH, "x", "tab:red")):
        m = events[: t + 1] == code
        ax.scatter(poses[: t + 1, 0][m], poses[: t + 1, 1][m], marker=marker, c=colour, s=18)
    ax.plot(poses[t, 0], poses[t, 1], "o", mfc="none", mec="k", ms=8)
    fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.02, label="TTC std (s)")
    ax.set_title("map (path by TTC std)")
    ax.set_xticks([])
    ax.set_yticks([])
    ax = axes[2]
    mu, sd = ttc[t].mean(), ttc[t].std()
    ax.hist(ttc[t], bins=np.linspace(0, 4.25, 18), color="0.6")
    ax.axvline(mu, color="k", label=f"mean {mu:.2f} s")
    ax.axvline(mu - beta * sd, color="tab:orange", ls="--", label=f"mean - {beta:g} std")
    ax.axvline(threshold, color="tab:red", ls=":", label=f"{threshold:g} s")
    what = {0: "drive", _INTERVENE: "ask for help", _CRASH: "crash"}[int(events[t])]
    ax.set_title(f"time to collision: {what}")
    ax.set_xlabel("s")
    ax.legend(fontsize=6, loc="upper left")
    if d.title:
        fig.suptitle(d.title, fontsize=9)
    fig.tight_layout()
    return fig


def drive_animation(
    d: DriveFrames,
    path: str | Path,
    every: int = 1,
    frame_ms: int = 150,
    progress: bool = False,
) -> Path:
    """Write the drive as an animated GIF (every ``every``-th decision, and the last one).

    Returns:
        ``path``, written atomically.
    """
    from PIL import Image
    from tqdm.auto import tqdm

    if every < 1:
        raise ValueError(f"every: expected an integer >= 1, got {every!r}")
    n = len(d.poses)
    ticks = sorted({*range(0, n, every), n - 1})
    vmax = float(max(np.asarray(d.ttc).std(1).max(), 1e-6))
    frames = []
    for t in tqdm(ticks, desc="animation", disable=not progress):
        fig = drive_frame(d, t, std_max=vmax)
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frames.append(Image.fromarray(rgba[..., :3].copy()))
    path = Path(path)
    with atomic_path(path) as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:],
                       duration=frame_ms, loop=0)  # fmt: skip
    return path
