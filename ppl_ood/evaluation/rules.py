r"""The decision rules of the paper [V], in one open registry.

**Rules.** Each rule declares what it consumes and asks for help ("intervenes") on a
motion when, with the paper's 2 s threshold [V]:

=========================  =========================  ==========================================
rule (registered name)    consumes (each (N,))       intervene when
=========================  =========================  ==========================================
``uncertainty``            ``ttc_mean``, ``ttc_std``  :math:`\mu - \beta_\sigma \sigma < 2`
``deterministic``          ``ttc_mean``               :math:`\mu - \beta_\mu < 2`
``nll``                    ``nll``                    :math:`\mathrm{NLL}(x^*) > \beta_{NLL}`
``deterministic+nll``      ``ttc_mean``, ``nll``      either of the two above
=========================  =========================  ==========================================

They work on numpy arrays (saved predictions), so evaluation runs without torch. This module is
the one home of every rule: the report, the figures and the benchmarks all call them. A rule of
your own subclasses :class:`DecisionRule` and is registered with ``@register_rule("name")``.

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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import ClassVar

import numpy as np

from ppl_ood.evaluation.curves import (
    THRESHOLD_S,
    Curve,
    gap_point,
    make_curve,
    n_crashes,
    scalar_points,
    tie_groups,
)
from ppl_ood.evaluation.metrics import as_vector, crashed_within_2s
from ppl_ood.registry import RULES, register_rule


# ----------------------------------------------------------------------------- rules
class DecisionRule:
    """Base of the rules: declares its inputs, applies itself, sweeps its thresholds.

    Class attributes: ``name`` (its registered name), ``consumes`` (the names of the (N,) arrays
    the rule reads, passed as keyword arguments), ``beta_names`` (its P thresholds) and
    ``increasing`` (True when a larger beta means more interventions).

    Attributes:
        threshold: Seconds of the time-to-collision rules (2 s in the paper).
    """

    name: ClassVar[str] = ""
    consumes: ClassVar[tuple[str, ...]]
    beta_names: ClassVar[tuple[str, ...]] = ("beta",)
    increasing: ClassVar[bool] = True
    #: The index of the threshold whose sign says whether the rule is risk-averse (>= 0) at a
    #: point; None for a rule without that reading (NLL).
    risk_column: ClassVar[int | None] = None
    #: The risk-neutral thresholds (the mean alone decides: ``beta = 0``), where the curve's
    #: ``neutral`` point is measured; None for a rule without one.
    neutral: ClassVar[tuple[float, ...] | None] = None

    def __init__(self, threshold: float = THRESHOLD_S) -> None:
        self.threshold = float(threshold)

    def inputs(self, given: Mapping[str, object], n: int | None = None) -> dict[str, np.ndarray]:
        """Validate the named inputs: exactly :attr:`consumes`, finite vectors of length N."""
        missing = [k for k in self.consumes if k not in given]
        extra = [k for k in given if k not in self.consumes]
        if missing or extra:
            raise ValueError(
                f"rule {self.name!r} consumes {list(self.consumes)}; "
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

    def thresholds(self, beta: object) -> np.ndarray:
        """``beta`` as a (K, P) array of K settings of the rule's P thresholds (checked)."""
        p = len(self.beta_names)
        b = np.asarray(beta, dtype=np.float64)
        if p == 1 and b.ndim <= 1:
            b = b.reshape(-1, 1)
        elif b.ndim == 1 and b.shape[0] == p:
            b = b.reshape(1, p)
        if b.ndim != 2 or b.shape[1] != p or np.any(np.isnan(b)):
            raise ValueError(
                f"beta: rule {self.name!r} takes thresholds {list(self.beta_names)}; pass "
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
        b = self.thresholds(beta)  # (K, P)
        mask = self.apply(b, x)  # (K, N)
        scalar = np.ndim(beta) == 0 or (len(self.beta_names) > 1 and np.ndim(beta) == 1)
        return mask[0] if scalar else mask

    def apply(self, b: np.ndarray, x: dict[str, np.ndarray]) -> np.ndarray:
        """The rule itself, for a subclass to define: (K, N) mask for thresholds ``b`` (K, P).

        ``x`` holds the (N,) arrays named in :attr:`consumes`, already checked.
        """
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
        c = n_crashes(y)
        n_int, c_int, beta = scalar_points(self.break_even(**x), y, self.increasing)
        curve = make_curve(
            self.name, len(y) - n_int, c_int, beta[:, None], self.beta_names, len(y), c
        )
        return self.with_neutral(curve, y, x)

    def with_neutral(self, curve: Curve, y: np.ndarray, x: dict[str, np.ndarray]) -> Curve:
        """``curve`` with its :attr:`neutral` point measured on labels ``y`` and inputs ``x``."""
        if self.neutral is None:
            return curve
        m = self.apply(self.thresholds(self.neutral), x)[0]  # (N,)
        point = (1.0 - float(m.mean()), float((m & y).sum()) / curve.n_crashes)
        return dataclasses.replace(curve, neutral=point)


RULES.bind(DecisionRule)


def _limits(b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Apply the trivial-rule conventions: beta = +inf always, -inf never intervenes."""
    mask[b[:, 0] == np.inf] = True
    mask[b[:, 0] == -np.inf] = False
    return mask


@register_rule("uncertainty")
class UncertaintyRule(DecisionRule):
    r"""Intervene when :math:`\mu - \beta\sigma < 2` s (every Bayesian family) [V]."""

    consumes = ("ttc_mean", "ttc_std")
    beta_names = ("beta_sigma",)
    risk_column, neutral = 0, (0.0,)

    def apply(self, b, x):  # noqa: D102 (see DecisionRule.apply)
        with np.errstate(invalid="ignore"):
            m = x["ttc_mean"][None, :] - b * x["ttc_std"][None, :] < self.threshold  # (K, N)
        return _limits(b, m)

    def break_even(self, ttc_mean, ttc_std):
        """(mu - 2) / sigma; for sigma = 0, -inf (always intervened) or +inf (never)."""
        pos = ttc_std > 0
        out = np.where(ttc_mean < self.threshold, -np.inf, np.inf)
        out[pos] = (ttc_mean[pos] - self.threshold) / ttc_std[pos]
        return out


@register_rule("deterministic")
class DeterministicRule(DecisionRule):
    r"""Intervene when :math:`\mu - \beta_\mu < 2` s (the deterministic baseline, no std) [V]."""

    consumes = ("ttc_mean",)
    beta_names = ("beta_mu",)
    risk_column, neutral = 0, (0.0,)

    def apply(self, b, x):  # noqa: D102 (see DecisionRule.apply)
        return _limits(b, x["ttc_mean"][None, :] - b < self.threshold)  # (K, N)

    def break_even(self, ttc_mean):
        """The break-even value mu - 2."""
        return ttc_mean - self.threshold


@register_rule("nll")
class NLLRule(DecisionRule):
    r"""Intervene when the VAE's NLL of :math:`x^*` exceeds :math:`\beta_{NLL}` [V]."""

    consumes = ("nll",)
    beta_names = ("beta_nll",)
    increasing = False

    def apply(self, b, x):  # noqa: D102 (see DecisionRule.apply)
        return x["nll"][None, :] > b  # (K, N); +-inf behave as the trivial rules already

    def break_even(self, nll):
        """NLL itself (intervene iff beta < NLL)."""
        return nll


@register_rule("deterministic+nll")
class DeterministicNLLRule(DecisionRule):
    r"""Intervene when :math:`\mu - \beta_\mu < 2` s or :math:`\mathrm{NLL} > \beta_{NLL}`.

    Its curve is the upper envelope over both thresholds [appendix]. The exact envelope costs
    O(N) per distinct NLL value, O(N^2) in all (seconds for N = 30,000).

    Args:
        threshold: Seconds.
        max_nll_thresholds: If set, use at most this many NLL thresholds (evenly spaced among the
            exact ones, both ends kept) to bound the cost; None = all (exact).
    """

    consumes = ("ttc_mean", "nll")
    beta_names = ("beta_mu", "beta_nll")
    risk_column, neutral = 0, (0.0, np.inf)  # the NLL never fires at +inf

    def __init__(self, threshold: float = THRESHOLD_S, max_nll_thresholds: int | None = None):
        super().__init__(threshold)
        if max_nll_thresholds is not None and max_nll_thresholds < 2:
            raise ValueError(
                f"max_nll_thresholds: must be >= 2 (both ends kept) or None, "
                f"got {max_nll_thresholds!r}"
            )
        self.max_nll_thresholds = max_nll_thresholds

    def apply(self, b, x):  # noqa: D102 (see DecisionRule.apply)
        det = DeterministicRule(self.threshold).apply(b[:, :1], x)  # (K, N)
        return det | NLLRule().apply(b[:, 1:], x)

    def sweep(self, collided: object, **inputs: object) -> Curve:
        r"""The upper envelope of all (autonomy, averted) points over both thresholds.

        Ties in crash count at one autonomy level keep the largest :math:`\beta_{NLL}` (the least
        use of the NLL). Args and returns as :meth:`DecisionRule.sweep`.
        """
        y = crashed_within_2s(collided)
        x = self.inputs(inputs, len(y))
        n, c = len(y), n_crashes(y)
        order = np.argsort(x["ttc_mean"], kind="stable")  # deterministic intervention order
        mu, ys, nll = x["ttc_mean"][order], y[order], x["nll"][order]
        starts, ends = tie_groups(mu - self.threshold)
        u = mu - self.threshold
        beta_mu = gap_point(np.r_[-np.inf, u[ends]], np.r_[u[starts], np.inf])  # (m + 1,)
        _, _, beta_nll = scalar_points(nll, ys, increasing=False)  # (q + 1,), largest first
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
        curve = make_curve(self.name, lv, c - best[lv], betas, self.beta_names, n, c)
        after = np.r_[np.maximum.accumulate(curve.averted[::-1])[::-1][1:], -np.inf]
        keep = curve.averted >= after  # drop points beaten by one with more autonomy (Pareto)
        front = Curve(
            curve.rule,
            curve.autonomy[keep],
            curve.averted[keep],
            curve.betas[keep],
            curve.beta_names,
            n,
            c,
        )
        return self.with_neutral(front, y, x)


def get_rule(rule: str | DecisionRule, **options: object) -> DecisionRule:
    """A rule by registered name (an unknown name lists the registered ones), or as given."""
    if isinstance(rule, DecisionRule):
        return rule
    return RULES.get(rule, "rule")(**options)



def sweep(rule: str | DecisionRule, collided: object, **inputs: object) -> Curve:
    """Sweep a rule's thresholds exactly: ``sweep("uncertainty", collided, ttc_mean=m, ttc_std=s)``.

    Args:
        rule: A registered rule name or a :class:`DecisionRule`.
        collided: (N, 16) or (N,) labels.
        **inputs: The arrays the rule consumes, each (N,).

    Returns:
        The rule's :class:`Curve` (autonomy 0 to 1).
    """
    return get_rule(rule).sweep(collided, **inputs)


def evaluate_at(
    rule: str | DecisionRule,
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
    c = n_crashes(y)
    b = r.thresholds(betas)  # (K, P)
    n_int = np.empty(len(b), dtype=np.int64)
    c_int = np.empty(len(b), dtype=np.int64)
    for s in range(0, len(b), 256):  # chunks bound the (K, N) mask
        m = r.apply(b[s : s + 256], x)  # (k, N)
        n_int[s : s + 256], c_int[s : s + 256] = m.sum(1), (m & y[None, :]).sum(1)
    curve = make_curve(r.name, len(y) - n_int, c_int, b, r.beta_names, len(y), c, ties)
    return r.with_neutral(curve, y, x)
