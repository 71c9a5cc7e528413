r"""The paper's evaluation [V]: decision rules, the beta sweep and crashes averted vs autonomy.

**Rules.** Each rule declares what it consumes (STYLE 6) and asks for help ("intervenes") on a
motion when, with the paper's 2 s threshold [V]:

=========================  =========================  ==========================================
rule (:class:`RuleName`)   consumes (each (N,))       intervene when
=========================  =========================  ==========================================
``uncertainty``            ``ttc_mean``, ``ttc_std``  :math:`\mu - \beta_\sigma \sigma < 2`
``deterministic``          ``ttc_mean``               :math:`\mu - \beta_\mu < 2`
``nll``                    ``nll``                    :math:`\mathrm{NLL}(x^*) > \beta_{NLL}`
``deterministic+nll``      ``ttc_mean``, ``nll``      either of the two above
=========================  =========================  ==========================================

They are the numpy twins of :mod:`ppl_ood.risk` (which works on torch tensors), so evaluation
runs on saved arrays without torch; the tests check that both agree.

**The curve** [V, footnote on TPR/FPR]. For a threshold :math:`\beta` with intervened set
:math:`I(\beta)` among N motions, C of which crash within 2 s (``collided[:, 7]``):

.. math::
    \mathrm{autonomy}(\beta) = 1 - \frac{|I(\beta)|}{N}, \qquad
    \mathrm{averted}(\beta) = \frac{|I(\beta) \cap \mathrm{crash}|}{C} = \mathrm{TPR}.

(The paper's footnote writes the time not autonomous as "FPR = FP/(FP+TP)"; we follow its text
and the design: autonomy is the fraction of motions without intervention, 1 - (TP+FP)/N.)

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

**Deterministic + NLL** [appendix]: the paper tested "all combinations of :math:`\beta_\mu` and
:math:`\beta_{NLL}`" and kept those that "maximized the ROC curve at each point along the
x-axis". We do this exactly: for every distinct NLL threshold, the exact deterministic sweep on
the motions it lets through; at each autonomy level the fewest crashes let through; then the
Pareto front (points beaten by one with more autonomy and more crashes averted are dropped).
The paper writes the rule as :math:`\mu - \beta_\mu - \beta_{NLL} < 2`, which with two
constants is a single threshold; we read it as the OR above. Its Deterministic+NLL row lies far
*below* Deterministic on the test set (35.5 vs 64.9 at 80 %), impossible for an envelope taken
on that set (it contains the deterministic rule at :math:`\beta_{NLL} = \infty`); so the paper
likely chose the combinations on other data and "ran the same set of intervention rules" on the
test set: sweep on the selection data, then :func:`evaluate_at` on the test data with
``curve.betas``.

**Interpolation.** Crashes averted at an autonomy level is read off the curve by linear
interpolation between adjacent operating points (no convex hull). The curve is a step function
of beta; a point on the segment between two operating points is the expected outcome of a
randomized rule mixing their two thresholds (equivalently, of breaking the tie of a tied group
at random), so every interpolated value is achievable in expectation.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import ClassVar

import numpy as np

from ppl_ood.config import choose
from ppl_ood.metrics import as_vector, bootstrap_ci, crashed_within_2s

#: The paper's decision threshold in seconds (as ``ppl_ood.risk.THRESHOLD_S``) [V].
THRESHOLD_S = 2.0

#: The autonomy levels of the paper's Table I.
AUTONOMY_LEVELS = (0.5, 0.6, 0.7, 0.8, 0.9)


class RuleName(str, Enum):
    """The decision rules of the paper's evaluation [V]."""

    UNCERTAINTY = "uncertainty"
    """Every Bayesian family, with or without the VAE: intervene when mu - beta * sigma < 2 s."""

    DETERMINISTIC = "deterministic"
    """The deterministic baseline, no spread: intervene when mu - beta < 2 s."""

    NLL = "nll"
    """The generative baseline: intervene when the VAE's NLL of x* exceeds beta."""

    DETERMINISTIC_NLL = "deterministic+nll"
    """Appendix baseline: mu - beta_mu < 2 s or NLL > beta_nll, upper envelope over both."""


# ----------------------------------------------------------------------------- the curve
def _encode(x: float) -> float | str:
    return float(x) if np.isfinite(x) else str(float(x))  # "inf", "-inf": strict JSON


@dataclass(frozen=True)
class Curve:
    """Crashes averted against autonomy over a rule's operating points (K of them).

    Attributes:
        rule: The rule's name (a :class:`RuleName` value).
        autonomy: (K,) fraction of motions without intervention, strictly increasing.
        averted: (K,) fraction of 2 s crashes in which the rule intervened.
        betas: (K, P) the thresholds of each point, one column per ``beta_names``.
        beta_names: The P threshold names, e.g. ``("beta",)`` or ``("beta_mu", "beta_nll")``.
        n_motions: N, the motions evaluated.
        n_crashes: C, those that crash within 2 s.
    """

    rule: str
    autonomy: np.ndarray
    averted: np.ndarray
    betas: np.ndarray
    beta_names: tuple[str, ...]
    n_motions: int
    n_crashes: int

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
            "betas": [[_encode(v) for v in row] for row in self.betas],
            "beta_names": list(self.beta_names),
            "n_motions": self.n_motions,
            "n_crashes": self.n_crashes,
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
        )


def _make_curve(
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


def _gap_point(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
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


def _tie_groups(ks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def _scalar_points(b: np.ndarray, crashed: np.ndarray, increasing: bool):
    """Every operating point of "intervene iff beta > b" (or beta < b if not increasing).

    Returns (n_int (K,), c_int (K,), beta (K,)): motions and crashes intervened, and a beta.
    """
    key = b if increasing else -b  # intervene iff beta_key > key
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts, ends = _tie_groups(ks)  # (m,) each
    n_int = np.r_[0, ends + 1]  # (m + 1,)
    c_int = np.r_[0, np.cumsum(crashed[order])[ends]]
    beta = _gap_point(np.r_[-np.inf, ks[ends]], np.r_[ks[starts], np.inf])
    return n_int, c_int, (beta if increasing else -beta)


# ----------------------------------------------------------------------------- rules
class DecisionRule:
    """Base of the rules: declares its inputs, applies itself, sweeps its thresholds.

    Class attributes: ``name`` (a :class:`RuleName`), ``consumes`` (the names of the (N,) arrays
    the rule reads, passed as keyword arguments), ``beta_names`` (its P thresholds) and
    ``increasing`` (True when a larger beta means more interventions).

    Attributes:
        threshold: Seconds of the time-to-collision rules (2 s in the paper).
    """

    name: ClassVar[RuleName]
    consumes: ClassVar[tuple[str, ...]]
    beta_names: ClassVar[tuple[str, ...]] = ("beta",)
    increasing: ClassVar[bool] = True

    def __init__(self, threshold: float = THRESHOLD_S) -> None:
        self.threshold = float(threshold)

    def inputs(self, given: Mapping[str, object], n: int | None = None) -> dict[str, np.ndarray]:
        """Validate the named inputs: exactly :attr:`consumes`, finite vectors of length N."""
        missing = [k for k in self.consumes if k not in given]
        extra = [k for k in given if k not in self.consumes]
        if missing or extra:
            raise ValueError(
                f"rule {self.name.value!r} consumes {list(self.consumes)}; "
                f"missing {missing}, unexpected {extra}"
            )
        out = {k: as_vector(given[k], k, n) for k in self.consumes}
        n = len(out[self.consumes[0]]) if n is None else n
        for k in self.consumes:
            if len(out[k]) != n:
                raise ValueError(f"{k}: length {len(out[k])} differs from {self.consumes[0]}'s {n}")
        if "ttc_std" in out and np.any(out["ttc_std"] < 0):
            raise ValueError("ttc_std: standard deviations must be >= 0")
        return out

    def _betas(self, beta: object) -> np.ndarray:
        p = len(self.beta_names)
        b = np.asarray(beta, dtype=np.float64)
        if p == 1 and b.ndim <= 1:
            b = b.reshape(-1, 1)
        elif b.ndim == 1 and b.shape[0] == p:
            b = b.reshape(1, p)
        if b.ndim != 2 or b.shape[1] != p or np.any(np.isnan(b)):
            raise ValueError(
                f"beta: rule {self.name.value!r} takes thresholds {list(self.beta_names)}; pass "
                f"({p},) or (K, {p}) without NaN, got shape {np.shape(beta)}"
            )
        return b  # (K, P)

    def intervene(self, beta: object, **inputs: object) -> np.ndarray:
        """Apply the rule literally: True where it asks for help.

        Args:
            beta: A float (or (P,) for P thresholds) gives (N,); (K,) or (K, P) gives (K, N).
            **inputs: Exactly the arrays named in :attr:`consumes`, each (N,).

        Returns:
            Boolean mask (N,) or (K, N). ``beta = +inf`` means always, ``-inf`` never.
        """
        x = self.inputs(inputs)
        b = self._betas(beta)  # (K, P)
        mask = self._apply(b, x)  # (K, N)
        scalar = np.ndim(beta) == 0 or (len(self.beta_names) > 1 and np.ndim(beta) == 1)
        return mask[0] if scalar else mask

    def _apply(self, b: np.ndarray, x: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def break_even(self, **inputs: np.ndarray) -> np.ndarray:
        """(N,) values b_i with "intervene iff beta > b_i" (or beta < b_i, see ``increasing``)."""
        raise NotImplementedError

    def sweep(self, collided: object, **inputs: object) -> Curve:
        """Every operating point of the rule, exactly (module docstring).

        Args:
            collided: (N, 16) labels or (N,) "crash within 2 s" labels.
            **inputs: The arrays in :attr:`consumes`, each (N,).

        Returns:
            A :class:`Curve` from autonomy 0 to 1.
        """
        y = crashed_within_2s(collided)
        x = self.inputs(inputs, len(y))
        c = _n_crashes(y)
        n_int, c_int, beta = _scalar_points(self.break_even(**x), y, self.increasing)
        return _make_curve(
            self.name.value, len(y) - n_int, c_int, beta[:, None], self.beta_names, len(y), c
        )


def _n_crashes(y: np.ndarray) -> int:
    c = int(y.sum())
    if c == 0:
        raise ValueError(
            "collided: no motion crashes within 2 s, so crashes averted is undefined; "
            "evaluate on a set that contains crashes"
        )
    return c


def _limits(b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Apply the trivial-rule conventions: beta = +inf always, -inf never intervenes."""
    mask[b[:, 0] == np.inf] = True
    mask[b[:, 0] == -np.inf] = False
    return mask


class UncertaintyRule(DecisionRule):
    r"""Intervene when :math:`\mu - \beta\sigma < 2` s (every Bayesian family) [V]."""

    name = RuleName.UNCERTAINTY
    consumes = ("ttc_mean", "ttc_std")
    beta_names = ("beta_sigma",)

    def _apply(self, b, x):
        with np.errstate(invalid="ignore"):
            m = x["ttc_mean"][None, :] - b * x["ttc_std"][None, :] < self.threshold  # (K, N)
        return _limits(b, m)

    def break_even(self, ttc_mean, ttc_std):
        """(mu - 2) / sigma; for sigma = 0, -inf (always intervened) or +inf (never)."""
        pos = ttc_std > 0
        out = np.where(ttc_mean < self.threshold, -np.inf, np.inf)
        out[pos] = (ttc_mean[pos] - self.threshold) / ttc_std[pos]
        return out


class DeterministicRule(DecisionRule):
    r"""Intervene when :math:`\mu - \beta_\mu < 2` s (the deterministic baseline, no std) [V]."""

    name = RuleName.DETERMINISTIC
    consumes = ("ttc_mean",)
    beta_names = ("beta_mu",)

    def _apply(self, b, x):
        return _limits(b, x["ttc_mean"][None, :] - b < self.threshold)  # (K, N)

    def break_even(self, ttc_mean):
        """The break-even value mu - 2."""
        return ttc_mean - self.threshold


class NLLRule(DecisionRule):
    r"""Intervene when the VAE's NLL of :math:`x^*` exceeds :math:`\beta_{NLL}` [V]."""

    name = RuleName.NLL
    consumes = ("nll",)
    beta_names = ("beta_nll",)
    increasing = False

    def _apply(self, b, x):
        return x["nll"][None, :] > b  # (K, N); +-inf behave as the trivial rules already

    def break_even(self, nll):
        """NLL itself (intervene iff beta < NLL)."""
        return nll


class DeterministicNLLRule(DecisionRule):
    r"""Intervene when :math:`\mu - \beta_\mu < 2` s or :math:`\mathrm{NLL} > \beta_{NLL}`.

    Its curve is the upper envelope over both thresholds [appendix]. The exact envelope costs
    O(N) per distinct NLL value, O(N^2) in all (seconds for N = 30,000).

    Args:
        threshold: Seconds.
        max_nll_thresholds: If set, use at most this many NLL thresholds (evenly spaced among the
            exact ones, both ends kept) to bound the cost; None = all (exact).
    """

    name = RuleName.DETERMINISTIC_NLL
    consumes = ("ttc_mean", "nll")
    beta_names = ("beta_mu", "beta_nll")

    def __init__(self, threshold: float = THRESHOLD_S, max_nll_thresholds: int | None = None):
        super().__init__(threshold)
        if max_nll_thresholds is not None and max_nll_thresholds < 2:
            raise ValueError(
                f"max_nll_thresholds: must be >= 2 (both ends kept) or None, "
                f"got {max_nll_thresholds!r}"
            )
        self.max_nll_thresholds = max_nll_thresholds

    def _apply(self, b, x):
        det = DeterministicRule(self.threshold)._apply(b[:, :1], x)  # (K, N)
        return det | NLLRule()._apply(b[:, 1:], x)

    def sweep(self, collided: object, **inputs: object) -> Curve:
        r"""The upper envelope of all (autonomy, averted) points over both thresholds.

        Ties in crash count at one autonomy level keep the largest :math:`\beta_{NLL}` (the least
        use of the NLL). Args and returns as :meth:`DecisionRule.sweep`.
        """
        y = crashed_within_2s(collided)
        x = self.inputs(inputs, len(y))
        n, c = len(y), _n_crashes(y)
        order = np.argsort(x["ttc_mean"], kind="stable")  # deterministic intervention order
        mu, ys, nll = x["ttc_mean"][order], y[order], x["nll"][order]
        starts, ends = _tie_groups(mu - self.threshold)
        u = mu - self.threshold
        beta_mu = _gap_point(np.r_[-np.inf, u[ends]], np.r_[u[starts], np.inf])  # (m + 1,)
        _, _, beta_nll = _scalar_points(nll, ys, increasing=False)  # (q + 1,), largest first
        js = np.arange(len(beta_nll))
        if self.max_nll_thresholds is not None and len(js) > self.max_nll_thresholds:
            js = np.unique(np.round(np.linspace(0, len(js) - 1, self.max_nll_thresholds)))
        big = n + 1
        best = np.full(n + 1, big)  # fewest crashes let through, per number of autonomous motions
        arg_j = np.zeros(n + 1, dtype=np.int64)
        arg_k = np.zeros(n + 1, dtype=np.int64)
        idx = np.r_[0, ends + 1]  # (m + 1,) prefix lengths at the tie-group boundaries
        allowed = np.zeros(n + 1, dtype=bool)  # [0] stays False: prefix sums start at 0
        allowed_crash = np.zeros(n + 1, dtype=bool)
        ys_ext = np.r_[False, ys]
        for j in js.astype(np.int64):
            np.less_equal(nll, beta_nll[j], out=allowed[1:])  # (N,) not stopped by the NLL rule
            np.logical_and(allowed, ys_ext, out=allowed_crash)
            cum_a = np.cumsum(allowed, dtype=np.int32)  # (N + 1,)
            cum_ac = np.cumsum(allowed_crash, dtype=np.int32)
            n_aut = cum_a[-1] - cum_a[idx]  # (m + 1,) autonomous motions at each mu threshold
            c_aut = cum_ac[-1] - cum_ac[idx]  # (m + 1,) crashes among them
            better = c_aut < best[n_aut]
            hit = n_aut[better]
            best[hit] = c_aut[better]
            arg_j[hit] = j
            arg_k[hit] = np.flatnonzero(better)
        lv = np.flatnonzero(best < big)
        betas = np.stack([beta_mu[arg_k[lv]], beta_nll[arg_j[lv]]], axis=1)  # (K, 2)
        curve = _make_curve(self.name.value, lv, c - best[lv], betas, self.beta_names, n, c)
        after = np.r_[np.maximum.accumulate(curve.averted[::-1])[::-1][1:], -np.inf]
        keep = curve.averted >= after  # drop points beaten by one with more autonomy (Pareto)
        return Curve(
            curve.rule,
            curve.autonomy[keep],
            curve.averted[keep],
            curve.betas[keep],
            curve.beta_names,
            n,
            c,
        )


RULES: dict[RuleName, type[DecisionRule]] = {
    RuleName.UNCERTAINTY: UncertaintyRule,
    RuleName.DETERMINISTIC: DeterministicRule,
    RuleName.NLL: NLLRule,
    RuleName.DETERMINISTIC_NLL: DeterministicNLLRule,
}


def get_rule(rule: RuleName | str | DecisionRule, **options: object) -> DecisionRule:
    """A rule by name (an unknown name raises an error listing the valid ones), or as given."""
    if isinstance(rule, DecisionRule):
        return rule
    return RULES[choose(RuleName, rule, "rule")](**options)


def sweep(rule: RuleName | str | DecisionRule, collided: object, **inputs: object) -> Curve:
    """Sweep a rule's thresholds exactly: ``sweep("uncertainty", collided, ttc_mean=m, ttc_std=s)``.

    Args:
        rule: A :class:`RuleName`, its value, or a :class:`DecisionRule`.
        collided: (N, 16) or (N,) labels.
        **inputs: The arrays the rule consumes, each (N,).

    Returns:
        The rule's :class:`Curve` (autonomy 0 to 1).
    """
    return get_rule(rule).sweep(collided, **inputs)


def evaluate_at(
    rule: RuleName | str | DecisionRule,
    betas: object,
    collided: object,
    ties: str = "best",
    **inputs: object,
) -> Curve:
    """Apply a rule at fixed thresholds (e.g. ``curve.betas`` chosen on other data).

    Args:
        rule: The rule.
        betas: (K,) or (K, P) thresholds.
        collided: (N, 16) or (N,) labels.
        ties: Of thresholds that give the same autonomy here, keep the ``"best"`` crashes
            averted, or their ``"mean"`` (for thresholds transferred from other data: then
            these labels do not choose among them).
        **inputs: The arrays the rule consumes, each (N,).

    Returns:
        A :class:`Curve` of the K points sorted by autonomy; it covers [0, 1] only if the
        betas do.
    """
    r = get_rule(rule)
    y = crashed_within_2s(collided)
    x = r.inputs(inputs, len(y))
    c = _n_crashes(y)
    b = r._betas(betas)  # (K, P)
    n_int = np.empty(len(b), dtype=np.int64)
    c_int = np.empty(len(b), dtype=np.int64)
    for s in range(0, len(b), 256):  # chunks bound the (K, N) mask
        m = r._apply(b[s : s + 256], x)  # (k, N)
        n_int[s : s + 256], c_int[s : s + 256] = m.sum(1), (m & y[None, :]).sum(1)
    return _make_curve(r.name.value, len(y) - n_int, c_int, b, r.beta_names, len(y), c, ties)


# ----------------------------------------------------------------------------- tables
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
