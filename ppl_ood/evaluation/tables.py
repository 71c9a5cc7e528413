"""Tables of crashes averted at fixed autonomy levels, laid out like the paper's Table I [V]."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence

import numpy as np

from ppl_ood.evaluation.curves import AUTONOMY_LEVELS, Curve
from ppl_ood.evaluation.metrics import bootstrap_ci


def averted_table(
    rows: Mapping[str, Curve | Sequence[Curve]],
    levels: Sequence[float] = AUTONOMY_LEVELS,
    level: float = 0.95,
    n_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """Crashes averted (%) per method at each autonomy level, as the paper's Table I.

    Args:
        rows: Method name -> its curve, or its curves over seeds (mean over seeds, with a
            percentile-bootstrap interval of the mean over seeds when there are >= 2).
        levels: Autonomy levels (fractions).
        level: Confidence level of the intervals.
        n_boot: Bootstrap replicates.
        seed: Bootstrap seed.

    Returns:
        JSON-able dict: ``columns`` (["50%", ...]), ``levels`` and ``rows``, each row
        ``{"method", "n_seeds", "averted": [%], "low": [%] | None, "high": [%] | None}``.
    """
    out_rows = []
    for name, curves in rows.items():
        cs = [curves] if isinstance(curves, Curve) else list(curves)
        if not cs or not all(isinstance(cv, Curve) for cv in cs):
            raise ValueError(f"rows[{name!r}]: pass a Curve or a non-empty sequence of Curves")
        vals = 100.0 * np.stack([cv.averted_at(levels) for cv in cs])  # (R, L)
        row = {"method": name, "n_seeds": len(cs), "averted": vals.mean(0).tolist()}
        row["low"] = row["high"] = None
        if len(cs) >= 2:
            cis = [
                bootstrap_ci(np.mean, vals[:, i], n_boot=n_boot, level=level, seed=seed)
                for i in range(vals.shape[1])
            ]
            row["low"], row["high"] = [ci.low for ci in cis], [ci.high for ci in cis]
        out_rows.append(row)
    cols = [f"{100 * lv:g}%" for lv in levels]
    return {
        "columns": cols,
        "levels": [float(v) for v in levels],
        "ci_level": level,
        "rows": out_rows,
    }


def table_markdown(table: dict, bold_best: bool = True) -> str:
    """The table of :func:`averted_table` in Markdown, laid out like the paper's Table I.

    ``| Method | 50% | 60% | 70% | 80% | 90% |``, percentages with one decimal, the best of each
    column in bold (all that tie after rounding), and ``[low, high]`` where a row has intervals.
    """
    cols = table["columns"]
    best = [max(round(r["averted"][i], 1) for r in table["rows"]) for i in range(len(cols))]
    lines = ["| Method | " + " | ".join(cols) + " |", "|:--" + "|--:" * len(cols) + "|"]
    for r in table["rows"]:
        cells = []
        for i, v in enumerate(r["averted"]):
            cell = f"{v:.1f}"
            if bold_best and round(v, 1) == best[i]:
                cell = f"**{cell}**"
            if r["low"] is not None:
                cell += f" [{r['low'][i]:.1f}, {r['high'][i]:.1f}]"
            cells.append(cell)
        lines.append(f"| {r['method']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_csv(table: dict) -> str:
    """The table of :func:`averted_table` as CSV: method, n_seeds, then value/low/high per level."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["method", "n_seeds"]
    for c in table["columns"]:
        head += [c, f"{c} low", f"{c} high"]
    w.writerow(head)
    for r in table["rows"]:
        row = [r["method"], r["n_seeds"]]
        for i, v in enumerate(r["averted"]):
            lo = "" if r["low"] is None else f"{r['low'][i]:.4f}"
            hi = "" if r["high"] is None else f"{r['high'][i]:.4f}"
            row += [f"{v:.4f}", lo, hi]
        w.writerow(row)
    return buf.getvalue()
