"""Tables of crashes averted at fixed autonomy levels, laid out like the paper's Table I [V].

Every cell also carries the thresholds that reach it (:meth:`Curve.thresholds_at
<ppl_ood.evaluation.curves.Curve.thresholds_at>`), and a cell reached with ``beta < 0`` (where
the rule is not risk-averse: more spread makes the car drive on) is marked: ``†`` in every
seed, ``‡`` in some. Every table ends with the random rule's reference (crashes averted =
1 - autonomy: intervening on motions at random).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence

import numpy as np

from ppl_ood.evaluation.curves import AUTONOMY_LEVELS, Curve, json_float
from ppl_ood.evaluation.metrics import bootstrap_ci

#: The marks of a cell reached with beta < 0: in every seed, in some seeds.
BELOW_ZERO_ALL, BELOW_ZERO_SOME = "†", "‡"
#: The reference row: intervening at random averts 1 - autonomy of the crashes.
RANDOM_ROW = "Random rule (1 - autonomy)"


def _risk_column(rule: str) -> int | None:
    from ppl_ood.evaluation.rules import get_rule

    try:
        return get_rule(rule).risk_column
    except (KeyError, ValueError):  # a rule not registered in this process: no reading
        return None


def _thresholds(cs: Sequence[Curve], levels: Sequence[float]) -> dict:
    """The thresholds of a row's cells: median over seeds, and how many seeds need beta < 0."""
    b = np.stack([cv.thresholds_at(levels) for cv in cs])  # (R, L, P)
    col = _risk_column(cs[0].rule)
    neutral = [cv.neutral for cv in cs if cv.neutral is not None]
    return {
        "beta_names": list(cs[0].beta_names),
        "thresholds": [[json_float(v) for v in lv] for lv in np.median(b, axis=0)],
        "below_zero": None if col is None else (b[:, :, col] < 0).sum(0).tolist(),
        "neutral": None
        if len(neutral) < len(cs)
        else [float(np.mean([p[0] for p in neutral])), float(np.mean([p[1] for p in neutral]))],
    }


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
        ``{"method", "n_seeds", "averted": [%], "low": [%] | None, "high": [%] | None,
        "beta_names", "thresholds": [[per beta] per level] (median over seeds; infinite ones
        as "inf" / "-inf"), "below_zero": [seeds needing beta < 0, per level] | None,
        "neutral": [autonomy, averted] at beta = 0 (mean over seeds) | None}``, and
        ``random``: the random rule's crashes averted (%) per level.
    """
    out_rows = []
    for name, curves in rows.items():
        cs = [curves] if isinstance(curves, Curve) else list(curves)
        if not cs or not all(isinstance(cv, Curve) for cv in cs):
            raise ValueError(f"rows[{name!r}]: pass a Curve or a non-empty sequence of Curves")
        vals = 100.0 * np.stack([cv.averted_at(levels) for cv in cs])  # (R, L)
        row = {"method": name, "n_seeds": len(cs), "averted": vals.mean(0).tolist()}
        row["low"] = row["high"] = None
        row |= _thresholds(cs, levels)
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
        "random": [100.0 * (1.0 - float(v)) for v in levels],
    }


def _below_zero_mark(r: dict, i: int) -> str:
    k = (r.get("below_zero") or [0] * (i + 1))[i]
    if not k:
        return ""
    return BELOW_ZERO_ALL if k == r["n_seeds"] else BELOW_ZERO_SOME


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
            cell += _below_zero_mark(r, i)
            if r["low"] is not None:
                cell += f" [{r['low'][i]:.1f}, {r['high'][i]:.1f}]"
            cells.append(cell)
        lines.append(f"| {r['method']} | " + " | ".join(cells) + " |")
    if "random" in table:
        lines.append(f"| *{RANDOM_ROW}* | " + " | ".join(f"*{v:.1f}*" for v in table["random"]))
        lines[-1] += " |"
    return "\n".join(lines) + "\n"


def _beta_text(names: Sequence[str], values: Sequence) -> str:
    short = {"beta_sigma": "", "beta_mu": "", "beta_nll": "NLL ", "beta": ""}
    parts = []
    for n, v in zip(names, values, strict=True):
        f = float(v)
        if not np.isfinite(f):
            txt = "+inf" if f > 0 else "-inf"
        else:
            txt = f"{f:+.2f}" if abs(f) < 1e3 else f"{f:+.3g}"
        parts.append(short.get(n, f"{n} ") + txt)
    return ", ".join(parts)


def thresholds_markdown(table: dict) -> str:
    """The thresholds that reach each cell of a table, and each row's ``beta = 0`` point.

    ``| Method (thresholds) | 50% | ... | beta = 0 point |`` for :func:`averted_table`'s table.

    A cell shows its beta (median over seeds; the Deterministic row's is beta_mu, the
    Deterministic + NLL row's the pair beta_mu, NLL threshold) with the mark of a cell reached
    with beta < 0; the last column the autonomy and crashes averted (%) at beta = 0 (mean over
    seeds), where the rule trusts the predicted mean alone. A rule without that reading (NLL)
    shows its thresholds unmarked and no beta = 0 point.
    """
    cols = table["columns"]
    lines = [
        "| Method (thresholds) | " + " | ".join(cols) + " | beta = 0 point |",
        "|:--" + "|--:" * (len(cols) + 1) + "|",
    ]
    for r in table["rows"]:
        if "thresholds" not in r:
            continue
        cells = [
            _beta_text(r["beta_names"], th) + _below_zero_mark(r, i)
            for i, th in enumerate(r["thresholds"])
        ]
        nz = r.get("neutral")
        cells.append(
            "" if nz is None else f"{100 * nz[0]:.0f} % autonomy, {100 * nz[1]:.1f} averted"
        )
        lines.append(f"| {r['method']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_csv(table: dict) -> str:
    """The table of :func:`averted_table` as CSV.

    Columns: method, n_seeds, then per level its value, low, high, the thresholds that reach it
    (``;``-separated when a rule has two) and how many seeds reach it with beta < 0; the random
    rule's row last.
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["method", "n_seeds"]
    for c in table["columns"]:
        head += [c, f"{c} low", f"{c} high", f"{c} thresholds", f"{c} seeds below zero"]
    w.writerow(head)
    for r in table["rows"]:
        row = [r["method"], r["n_seeds"]]
        for i, v in enumerate(r["averted"]):
            lo = "" if r["low"] is None else f"{r['low'][i]:.4f}"
            hi = "" if r["high"] is None else f"{r['high'][i]:.4f}"
            th = ";".join(str(b) for b in r["thresholds"][i]) if "thresholds" in r else ""
            bz = "" if r.get("below_zero") is None else r["below_zero"][i]
            row += [f"{v:.4f}", lo, hi, th, bz]
        w.writerow(row)
    if "random" in table:
        w.writerow(
            [RANDOM_ROW, ""] + [x for v in table["random"] for x in (f"{v:.4f}", "", "", "", "")]
        )
    return buf.getvalue()
