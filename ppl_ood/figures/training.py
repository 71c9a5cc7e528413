"""Learning curves: did a model converge before its row is trusted? (issue 24, item 8)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from ppl_ood.figures.common import new_figure


def _curve(record: Mapping, key: str, name: str) -> np.ndarray:
    v = record.get(key)
    if v is None:
        return np.zeros(0)
    if not isinstance(v, list) or not all(isinstance(x, int | float) for x in v):
        raise ValueError(f"records[{name!r}][{key!r}]: expected a list of numbers per epoch")
    return np.asarray(v, dtype=np.float64)


def learning_curves_figure(records: Mapping[str, Mapping], title: str = "") -> Figure:
    """Training and validation loss per epoch of every model, with the kept epoch marked.

    One panel per model: the training loss (per data point, nats) and the validation loss
    (VAE: negative ELBO per image; a family: the predictive NLL of the labels per motion), the
    epoch whose weights were kept (a dot and a dotted line), and whether early stopping or the
    epoch cap ended training. A bootstrap ensemble shows its members' mean curves.

    Args:
        records: Model name -> its training record (a checkpoint's ``meta["record"]``:
            ``losses``, ``val_losses``, ``best_epoch`` (0-based), ``stopped_early``).
        title: The figure's title.

    Returns:
        The figure.
    """
    if not isinstance(records, Mapping) or not records:
        raise ValueError("records: pass a non-empty dict of model name -> training record")
    n = len(records)
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig = new_figure(3.0 * cols, 2.3 * rows + (0.3 if title else 0.0))
    for k, (name, rec) in enumerate(records.items()):
        ax = fig.add_subplot(rows, cols, k + 1)
        train = _curve(rec, "losses", name)
        val = _curve(rec, "val_losses", name)
        handles = []
        if val.size and np.all(np.isfinite(val)):
            handles += ax.plot(np.arange(1, val.size + 1), val, "-", color="C1", lw=1.4,
                               label="validation (left)")  # fmt: skip
        if train.size and np.all(np.isfinite(train)):  # its own scale: a family's training
            twin = ax.twinx()  # loss holds the weights' KL per data point
            handles += twin.plot(np.arange(1, train.size + 1), train, "--", color="C0", lw=1.1,
                                 label="training (right)")  # fmt: skip
            twin.tick_params(labelsize=6.5, colors="C0")
        best = int(rec.get("best_epoch", -1)) + 1
        if 1 <= best <= val.size:
            ax.axvline(best, ls=":", color="0.4", lw=0.9)
            handles += ax.plot([best], [val[best - 1]], "o", color="black", ms=4,
                               label="kept epoch")  # fmt: skip
        how = "stopped early" if rec.get("stopped_early") else "ran to its cap"
        ax.set_title(f"{name}: kept {best} of {max(val.size, train.size)} ({how})", fontsize=7.5)
        ax.set_xlabel("epoch", fontsize=7)
        ax.set_ylabel("validation loss (nats)", fontsize=7)
        ax.tick_params(labelsize=6.5)
        ax.grid(alpha=0.3, lw=0.5)
        if k == 0 and handles:
            ax.legend(handles=handles, fontsize=6.5, framealpha=0.9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
