r"""Crashes averted vs autonomy: the curve of a decision rule and its exact sweep [V].

**The curve** [V, footnote on TPR/FPR]. For a threshold :math:`\beta` with intervened set
:math:`I(\beta)` among N motions, C of which crash within 2 s (``collided[:, 7]``):

.. math::
    \mathrm{autonomy}(\beta) = 1 - \frac{|I(\beta)|}{N}, \qquad
    \mathrm{averted}(\beta) = \frac{|I(\beta) \cap \mathrm{crash}|}{C} = \mathrm{TPR}.

(The paper's footnote writes the time not autonomous as "FPR = FP/(FP+TP)"; we follow its text
and the design: autonomy is the fraction of motions without intervention, 1 - (TP+FP)/N. The
footnote's reading, 1 - FP/(FP+TP) = TP/(TP+FP), the share of interventions that were needed,
is :meth:`Curve.footnote_autonomy`; the report draws it as a second figure per set.)

**Where the rule is risk-averse.** The rule :math:`\mu - \beta\sigma < 2` is risk-averse only
at :math:`\beta \ge 0`; at :math:`\beta < 0` it reads :math:`\mu + |\beta|\sigma < 2`, and
more spread makes the car drive on. :meth:`Curve.thresholds_at` gives the thresholds that reach
each autonomy level, and ``Curve.neutral`` the operating point at the rule's risk-neutral
setting (``beta = 0``: the mean alone decides), so a table or figure can say which of its
points lie at :math:`\beta < 0`.

**The sweep is exact.** Every scalar rule is "intervene iff :math:`\beta > b_i`" (or
:math:`\beta < b_i`) for a break-even value :math:`b_i` per motion: :math:`b_i = (\mu_i - 2) /
\sigma_i` (uncertainty; :math:`\mp\infty` when :math:`\sigma_i = 0`), :math:`b_i = \mu_i - 2`
(deterministic), :math:`b_i = \mathrm{NLL}_i` (nll, reversed). So :math:`I(\beta)` only changes
when :math:`\beta` crosses a value of :math:`b`: between adjacent distinct values
:math:`u_k < u_{k+1}` it is :math:`\{i : b_i \le u_k\}`. Sorting :math:`b` therefore gives every
distinct operating point (at most N + 1, from autonomy 1 to autonomy 0); no grid can find more.
Each point's recorded beta lies strictly inside its gap (the midpoint), so applying the rule at
that beta (:func:`evaluate_at`) gives back the point. Values closer than ``TIE_TOLERANCE``
(1e-9, relative) count as ties, since rounding in :math:`(\mu - 2)/\sigma` splits exact ties.
:math:`\beta = \pm\infty` denote the trivial rules "always" / "never intervene", which end
every curve at autonomy 0 and 1.

**Interpolation.** Crashes averted at an autonomy level is read off the curve by linear
interpolation between adjacent operating points (no convex hull). The curve is a step function
of beta; a point on the segment between two operating points is the expected outcome of a
randomized rule mixing their two thresholds (equivalently, of breaking the tie of a tied group
at random), so every interpolated value is achievable in expectation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ppl_ood.task import THRESHOLD_S  # noqa: F401 (re-exported)

#: The autonomy levels of the paper's Table I.
AUTONOMY_LEVELS = (0.5, 0.6, 0.7, 0.8, 0.9)


# ----------------------------------------------------------------------------- the curve
def json_float(x: float) -> float | str:
    """``x`` for strict JSON: a float, or ``"inf"`` / ``"-inf"`` (``from_dict`` reads both)."""
    return float(x) if np.isfinite(x) else str(float(x))  # "inf", "-inf": strict JSON


@dataclass(frozen=True)
class Curve:
    """Crashes averted against autonomy over a rule's operating points (K of them).

    Attributes:
        rule: The rule's registered name.
        autonomy: (K,) fraction of motions without intervention, strictly increasing.
        averted: (K,) fraction of 2 s crashes in which the rule intervened.
        betas: (K, P) the thresholds of each point, one column per ``beta_names``.
        beta_names: The P threshold names, e.g. ``("beta",)`` or ``("beta_mu", "beta_nll")``.
        n_motions: N, the motions evaluated.
        n_crashes: C, those that crash within 2 s.
        neutral: ``(autonomy, averted)`` at the rule's risk-neutral thresholds
            (:attr:`ppl_ood.evaluation.rules.DecisionRule.neutral`, ``beta = 0``), or None for
            a rule without one (NLL).
    """

    rule: str
    autonomy: np.ndarray
    averted: np.ndarray
    betas: np.ndarray
    beta_names: tuple[str, ...]
    n_motions: int
    n_crashes: int
    neutral: tuple[float, float] | None = None

    def thresholds_at(self, levels: Sequence[float] | float = AUTONOMY_LEVELS) -> np.ndarray:
        """The thresholds that reach each autonomy level: (L, P), one column per beta name.

        A level between two operating points is reached by mixing their two rules
        (:meth:`averted_at`); its thresholds are interpolated linearly in autonomy between
        theirs (where one is infinite, the finite one; at an operating point, its own). For a
        rule whose larger beta means more interventions this is monotone, so the sign of a
        level's beta says on which side of the ``beta = 0`` point it lies.

        Args:
            levels: (L,) autonomy levels inside the curve's range.

        Returns:
            (L, P) float array (infinite only where both neighbours are).
        """
        lv = np.atleast_1d(np.asarray(levels, dtype=np.float64))
        self.averted_at(lv)  # the same range checks
        k = np.clip(np.searchsorted(self.autonomy, lv, side="right") - 1, 0, len(self.autonomy) - 1)
        k1 = np.minimum(k + 1, len(self.autonomy) - 1)
        a0, a1 = self.autonomy[k], self.autonomy[k1]
        w = np.where(a1 > a0, (lv - a0) / np.where(a1 > a0, a1 - a0, 1.0), 0.0)[:, None]
        b0, b1 = self.betas[k], self.betas[k1]  # (L, P)
        with np.errstate(invalid="ignore"):
            mix = (1 - w) * b0 + w * b1
        out = np.where(np.isfinite(b0) & np.isfinite(b1), mix, np.where(np.isfinite(b0), b0, b1))
        return np.where(w == 0, b0, np.where(w == 1, b1, out))

    def footnote_autonomy(self) -> np.ndarray:
        """(K,) the paper's footnote reading of autonomy: 1 - FP / (FP + TP) = TP / (TP + FP).

        The share of a point's interventions that were needed (a crash followed); 1 where the
        rule never intervenes (no intervention was unnecessary).
        """
        inter = (1.0 - self.autonomy) * self.n_motions  # TP + FP
        tp = self.averted * self.n_crashes
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(inter > 0.5, tp / np.maximum(inter, 1e-12), 1.0)

    def averted_at(self, levels: Sequence[float] | float = AUTONOMY_LEVELS) -> np.ndarray:
        """Crashes averted at the given autonomy levels, linear between operating points.

        Args:
            levels: (L,) autonomy levels (fractions) inside the curve's range ([0, 1] for a sweep).

        Returns:
            (L,) fractions of crashes averted (a 0-d array for a scalar ``levels``).
        """
        lv = np.asarray(levels, dtype=np.float64)
        lo, hi = self.autonomy[0], self.autonomy[-1]
        if not np.all(np.isfinite(lv)) or np.any(lv < lo) or np.any(lv > hi):
            raise ValueError(
                f"levels: {lv.tolist()} must lie inside the curve's autonomy range "
                f"[{lo:.4g}, {hi:.4g}]; pass fractions, e.g. 0.5 for 50 %"
            )
        return np.interp(lv, self.autonomy, self.averted)

    def to_dict(self) -> dict:
        """JSON-able dict (strict JSON: infinite betas become ``"inf"`` / ``"-inf"``)."""
        return {
            "rule": self.rule,
            "autonomy": self.autonomy.tolist(),
            "averted": self.averted.tolist(),
            "betas": [[json_float(v) for v in row] for row in self.betas],
            "beta_names": list(self.beta_names),
            "n_motions": self.n_motions,
            "n_crashes": self.n_crashes,
            "neutral": None if self.neutral is None else [float(v) for v in self.neutral],
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> Curve:
        """Inverse of :meth:`to_dict`."""
        names = tuple(d["beta_names"])
        betas = [[float(v) for v in row] for row in d["betas"]]
        return cls(
            rule=str(d["rule"]),
            autonomy=np.asarray(d["autonomy"], dtype=np.float64),
            averted=np.asarray(d["averted"], dtype=np.float64),
            betas=np.asarray(betas, dtype=np.float64).reshape(-1, len(names)),
            beta_names=names,
            n_motions=int(d["n_motions"]),
            n_crashes=int(d["n_crashes"]),
            neutral=None if d.get("neutral") is None else tuple(float(v) for v in d["neutral"]),
        )


def make_curve(
    rule: str,
    n_aut: np.ndarray,
    c_int: np.ndarray,
    betas: np.ndarray,
    names: tuple[str, ...],
    n: int,
    c: int,
    ties: str = "best",
) -> Curve:
    """Sort points by autonomy; of points with equal autonomy keep the most crashes averted.

    With ``ties="mean"`` equal-autonomy points get their mean crashes averted instead (what
    picking one of them at random gives), so that the labels do not choose among thresholds.
    """
    if ties not in ("best", "mean"):
        raise ValueError(f"ties: must be 'best' or 'mean', got {ties!r}")
    autonomy = n_aut / float(n)  # (K,)
    averted = c_int / float(c)  # (K,)
    order = np.lexsort((-averted, autonomy))  # autonomy ascending, then averted descending
    autonomy, averted, betas = autonomy[order], averted[order], betas[order]
    first = np.r_[True, autonomy[1:] != autonomy[:-1]]
    if ties == "mean":
        group = np.cumsum(first) - 1  # (K,) group of each point
        averted = np.bincount(group, averted) / np.bincount(group)
        return Curve(rule, autonomy[first], averted, betas[first], names, n, c)
    return Curve(rule, autonomy[first], averted[first], betas[first], names, n, c)


def gap_point(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A beta strictly inside each gap (lo, hi] of break-even values; +-inf for empty end gaps."""
    out = np.zeros_like(lo)
    fl, fh = np.isfinite(lo), np.isfinite(hi)
    both = fl & fh
    mid = lo[both] + (hi[both] - lo[both]) / 2.0
    out[both] = np.where(mid > lo[both], mid, hi[both])
    out[~fl & fh] = hi[~fl & fh] - np.maximum(1.0, np.abs(hi[~fl & fh]))
    out[fl & ~fh] = lo[fl & ~fh] + np.maximum(1.0, np.abs(lo[fl & ~fh]))
    same = ~fl & ~fh & (lo == hi)  # (-inf, -inf] or (+inf, +inf]: only the trivial rule
    out[same] = lo[same]
    return out


#: Break-even values closer than this (relative, absolute below 1) are one tie group.
TIE_TOLERANCE = 1e-9


def tie_groups(ks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""First and last index of each tie group of the sorted values ``ks`` (N,).

    Values within ``TIE_TOLERANCE`` of their neighbour are merged: rounding in
    :math:`(\mu - 2) / \sigma` would otherwise split exact ties (e.g. 0.5 / 0.5 and 1.0 / 1.0)
    into values the literal rule cannot tell apart.
    """
    with np.errstate(invalid="ignore"):
        gap = ks[1:] - ks[:-1]  # inf - inf = nan: equal infinities are ties
        near = np.isfinite(gap) & (gap <= TIE_TOLERANCE * np.maximum(1.0, np.abs(ks[1:])))
        tied = (ks[1:] == ks[:-1]) | near
    ends = np.flatnonzero(np.r_[~tied, True])
    return np.r_[0, ends[:-1] + 1], ends


def scalar_points(b: np.ndarray, crashed: np.ndarray, increasing: bool):
    """Every operating point of "intervene iff beta > b" (or beta < b if not increasing).

    Returns (n_int (K,), c_int (K,), beta (K,)): motions and crashes intervened, and a beta.
    """
    key = b if increasing else -b  # intervene iff beta_key > key
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts, ends = tie_groups(ks)  # (m,) each
    n_int = np.r_[0, ends + 1]  # (m + 1,)
    c_int = np.r_[0, np.cumsum(crashed[order])[ends]]
    beta = gap_point(np.r_[-np.inf, ks[ends]], np.r_[ks[starts], np.inf])
    return n_int, c_int, (beta if increasing else -beta)


def n_crashes(y: np.ndarray) -> int:
    """The number of crashes within 2 s among (N,) labels; refuses 0 (averted is undefined)."""
    c = int(y.sum())
    if c == 0:
        raise ValueError(
            "collided: no motion crashes within 2 s, so crashes averted is undefined; "
            "evaluate on a set that contains crashes"
        )
    return c


