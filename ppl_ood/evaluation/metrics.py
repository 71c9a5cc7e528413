r"""Scores beyond the paper's curve: AUROC, AUPR, Brier, ECE and bootstrap intervals.

The paper [V] reports only crashes averted against autonomy (:mod:`ppl_ood.evaluation.curves`).
These metrics summarise the same predictions without a decision threshold. Everything here is plain
numpy (no torch), so it runs on saved arrays.

=====================================  =====================================================
metric                                 consumes
=====================================  =====================================================
:func:`auroc`, :func:`aupr`            ``score`` (N,) (higher = riskier), ``crashed`` (N,)
:func:`brier_score`                    mean probabilities ``probs`` (N, 16), ``collided`` (N, 16)
:func:`expected_calibration_error`     ``probs`` (N, 16), ``collided`` (N, 16), ``n_bins``
:func:`reliability_bins`               the same; per-bin counts, confidences and frequencies
:func:`bootstrap_ci`                   a statistic and the arrays it is computed from
=====================================  =====================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ppl_ood.task import CRASH_STEP_2S

#: The number of equal-width bins of the expected calibration error.
ECE_BINS = 15


# ----------------------------------------------------------------------------- validation
def as_vector(x: object, arg: str, n: int | None = None) -> np.ndarray:
    """Return ``x`` as a finite float64 vector (N,), or raise an error naming ``arg``."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(
            f"{arg}: expected a 1-D array (N,), got shape {a.shape}; pass one value per motion"
        )
    if n is not None and a.shape[0] != n:
        raise ValueError(
            f"{arg}: length {a.shape[0]} does not match the {n} motions of the labels; "
            "pass one value per motion, in the same order"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(
            f"{arg}: contains {int(np.sum(~np.isfinite(a)))} NaN or infinite values; "
            "remove or fix them"
        )
    return a


def crashed_within_2s(collided: object, arg: str = "collided") -> np.ndarray:
    """The paper's positive label: a crash within 2 s, ``collided[:, CRASH_STEP_2S]`` [V].

    Args:
        collided: (N, 16) cumulative collision labels, or (N,) labels already reduced to the 2 s
            step; values 0/1 (or bool).
        arg: The argument's name, for error messages.

    Returns:
        (N,) bool.

    Raises:
        ValueError: On a wrong shape, NaN, or values other than 0 and 1.
    """
    a = np.asarray(collided, dtype=np.float64)
    if a.ndim == 2:
        if a.shape[1] <= CRASH_STEP_2S:
            raise ValueError(
                f"{arg}: shape {a.shape} has no step {CRASH_STEP_2S}; pass (N, 16) labels"
            )
        a = a[:, CRASH_STEP_2S]
    elif a.ndim != 1:
        raise ValueError(f"{arg}: expected (N, 16) or (N,) labels, got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{arg}: no motions; pass at least one")
    if not np.all((a == 0) | (a == 1)):
        raise ValueError(
            f"{arg}: labels must be 0 or 1 (no NaN); "
            f"got values such as {a[(a != 0) & (a != 1)][:3]}"
        )
    return a.astype(bool)


def _probs_and_labels(probs: object, collided: object) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(probs, dtype=np.float64)
    y = np.asarray(collided, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(
            f"probs: expected (N, 16) mean probabilities, got shape {p.shape}; "
            "average the (S, N, 16) samples over S first"
        )
    if y.shape != p.shape:
        raise ValueError(
            f"collided: shape {y.shape} does not match probs {p.shape}; "
            "pass (N, 16) labels for the same motions"
        )
    if not np.all((p >= 0) & (p <= 1)):
        raise ValueError(
            "probs: values must lie in [0, 1] (no NaN); pass probabilities, not logits"
        )
    if not np.all((y == 0) | (y == 1)):
        raise ValueError("collided: labels must be 0 or 1 (no NaN)")
    return p, y


# ----------------------------------------------------------------------------- ranking
def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..N of ``x`` (N,) with ties given their average rank (as ``scipy.stats.rankdata``).

    ``x`` must hold no NaN (the callers check); NaN propagates to every rank, as in ``rankdata``.
    """
    if np.isnan(x).any():
        return np.full(x.shape, np.nan)
    order = np.argsort(x, kind="stable")
    xs = x[order]
    ends = np.flatnonzero(np.r_[xs[1:] != xs[:-1], True])  # last index of each tie group
    starts = np.r_[0, ends[:-1] + 1]
    group_rank = (starts + ends) / 2.0 + 1.0  # average of 1-based ranks in the group
    ranks = np.empty_like(x, dtype=np.float64)
    ranks[order] = np.repeat(group_rank, ends - starts + 1)
    return ranks


def _score_labels(score: object, crashed: object) -> tuple[np.ndarray, np.ndarray]:
    y = crashed_within_2s(crashed, "crashed")
    s = as_vector(score, "score", len(y))
    n1 = int(y.sum())
    if n1 == 0 or n1 == len(y):
        raise ValueError(f"crashed: needs both classes, got {n1} crashes in {len(y)} motions")
    return s, y


def auroc(score: object, crashed: object) -> float:
    r"""Area under the ROC curve of "crash within 2 s" from a risk score, exact with ties.

    The Mann-Whitney form with average ranks :math:`r_i`:

    .. math::
        \mathrm{AUROC} = \frac{\sum_{i: y_i = 1} r_i - n_1 (n_1 + 1) / 2}{n_1 n_0}
        = P(s_+ > s_-) + \tfrac12 P(s_+ = s_-),

    so a tie between a crash and a non-crash counts one half (the trapezoid under the ROC).

    Args:
        score: (N,) risk score, higher = more likely to crash (e.g. ``2 - (mu - beta sigma)``,
            ``-ttc_mean`` or ``P(collided by 2 s)``).
        crashed: (N,) or (N, 16) labels (see :func:`crashed_within_2s`).

    Returns:
        AUROC in [0, 1]: 1 for a perfect score, 0 for a reversed one, 0.5 for a constant one.
    """
    s, y = _score_labels(score, crashed)
    n1 = float(y.sum())
    n0 = float(len(y)) - n1
    r = average_ranks(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def aupr(score: object, crashed: object) -> float:
    r"""Area under the precision-recall curve of "crash within 2 s", as average precision.

    Thresholds at every distinct score (ties move together):

    .. math:: \mathrm{AP} = \sum_k (R_k - R_{k-1})\, P_k,

    with precision :math:`P_k` and recall :math:`R_k` when flagging every motion with score at
    least the :math:`k`-th largest distinct value (the step-wise, non-interpolated area, as
    scikit-learn's ``average_precision_score``; the trapezoid would be optimistic).

    Args:
        score: (N,) risk score, higher = more likely to crash.
        crashed: (N,) or (N, 16) labels.

    Returns:
        AP in (0, 1]; the crash rate for an uninformative (constant) score.
    """
    s, y = _score_labels(score, crashed)
    order = np.argsort(-s, kind="stable")
    ss, ys = s[order], y[order]
    ends = np.flatnonzero(np.r_[ss[1:] != ss[:-1], True])
    tp = np.cumsum(ys)[ends]  # (K,) true positives at each distinct threshold
    flagged = ends + 1.0
    precision = tp / flagged
    recall = tp / float(y.sum())
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


# ----------------------------------------------------------------------------- calibration
def brier_score(probs: object, collided: object) -> np.ndarray:
    r"""Brier score per horizon step, :math:`\frac1N \sum_i (p_{i,t} - y_{i,t})^2`.

    Args:
        probs: (N, 16) mean predicted probabilities of "collided by step t" (the mean over the S
            Monte Carlo samples of the predictive).
        collided: (N, 16) 0/1 labels.

    Returns:
        (16,) Brier score per step (lower is better; 0.25 for always predicting 1/2).
    """
    p, y = _probs_and_labels(probs, collided)
    return np.mean((p - y) ** 2, axis=0)


@dataclass(frozen=True)
class Reliability:
    """Per-bin calibration data, for reliability diagrams (T steps, B bins).

    Attributes:
        edges: (B + 1,) bin edges on [0, 1].
        counts: (T, B) motions per bin.
        confidence: (T, B) mean predicted probability per bin (NaN where empty).
        frequency: (T, B) observed collision frequency per bin (NaN where empty).
    """

    edges: np.ndarray
    counts: np.ndarray
    confidence: np.ndarray
    frequency: np.ndarray

    def to_dict(self) -> dict:
        """JSON-able dict (NaN for an empty bin becomes ``None``)."""

        def clean(a: np.ndarray) -> list:
            return [[None if np.isnan(v) else float(v) for v in row] for row in a]

        return {
            "edges": self.edges.tolist(),
            "counts": self.counts.tolist(),
            "confidence": clean(self.confidence),
            "frequency": clean(self.frequency),
        }


def reliability_bins(probs: object, collided: object, n_bins: int = ECE_BINS) -> Reliability:
    r"""Bin the predictions of each step into ``n_bins`` equal-width bins of [0, 1].

    Bin :math:`b` holds :math:`p \in [b/B, (b+1)/B)`; the last bin also holds :math:`p = 1`.

    Args:
        probs: (N, T) mean probabilities (T = 16 steps).
        collided: (N, T) 0/1 labels.
        n_bins: Number of bins B >= 1.

    Returns:
        A :class:`Reliability` with (T, B) arrays.
    """
    p, y = _probs_and_labels(probs, collided)
    if int(n_bins) != n_bins or n_bins < 1:
        raise ValueError(f"n_bins: must be a positive integer, got {n_bins!r}")
    n_bins = int(n_bins)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    # By the returned edges exactly (floor(p * B) differs from them by one bin at some grid
    # values, e.g. B = 10, p = 0.3, since linspace's edge 3 is 0.30000000000000004).
    idx = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, n_bins - 1)  # (N, T)
    steps = p.shape[1]
    flat = idx + n_bins * np.arange(steps)[None, :]  # (N, T) bin id per (step, bin)
    size = steps * n_bins
    counts = np.bincount(flat.ravel(), minlength=size).reshape(steps, n_bins)
    sum_p = np.bincount(flat.ravel(), weights=p.ravel(), minlength=size).reshape(steps, n_bins)
    sum_y = np.bincount(flat.ravel(), weights=y.ravel(), minlength=size).reshape(steps, n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.where(counts > 0, sum_p / counts, np.nan)
        freq = np.where(counts > 0, sum_y / counts, np.nan)
    return Reliability(edges, counts, conf, freq)


def expected_calibration_error(
    probs: object, collided: object, n_bins: int = ECE_BINS
) -> np.ndarray:
    r"""Expected calibration error per horizon step, with equal-width bins.

    .. math:: \mathrm{ECE}_t = \sum_b \frac{n_{t,b}}{N} \left| \bar y_{t,b} - \bar p_{t,b} \right|

    over the bins of :func:`reliability_bins` (15 by default).

    Args:
        probs: (N, 16) mean probabilities.
        collided: (N, 16) 0/1 labels.
        n_bins: Number of bins.

    Returns:
        (16,) ECE per step in [0, 1].
    """
    rel = reliability_bins(probs, collided, n_bins)
    gap = np.where(rel.counts > 0, np.abs(rel.frequency - rel.confidence), 0.0)  # (T, B)
    return np.sum(rel.counts * gap, axis=1) / rel.counts.sum(axis=1)


# ----------------------------------------------------------------------------- bootstrap
@dataclass(frozen=True)
class ConfidenceInterval:
    r"""A point estimate and its percentile-bootstrap interval.

    Attributes:
        estimate: The statistic on the original data.
        low: Lower end, the :math:`(1 - \text{level})/2` quantile of the bootstrap replicates.
        high: Upper end, the :math:`(1 + \text{level})/2` quantile.
        level: Confidence level, e.g. 0.95.
        n_boot: Number of bootstrap replicates.
        n: Number of resampled units (seeds or motions).
    """

    estimate: float
    low: float
    high: float
    level: float
    n_boot: int
    n: int

    def to_dict(self) -> dict:
        """JSON-able dict."""
        return asdict(self)


def bootstrap_ci(
    statistic: Callable[..., float],
    *arrays: object,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> ConfidenceInterval:
    r"""Percentile bootstrap interval of any scalar statistic, resampling units with replacement.

    The arrays share their first axis (the units: seeds, or motions); each replicate draws N
    indices with replacement from a seeded ``numpy.random.Generator`` and calls
    ``statistic(*[a[idx] for a in arrays])``. The interval is
    :math:`[\hat\theta^*_{(1-\alpha)/2}, \hat\theta^*_{(1+\alpha)/2}]` (quantiles of the
    replicates, linear interpolation), :math:`\alpha` = ``level``.

    Examples: over seeds, ``bootstrap_ci(np.mean, per_seed_values)``; over motions,
    ``bootstrap_ci(lambda y, s: auroc(s, y), crashed, score)``. A statistic that raises on a
    degenerate resample (e.g. no crash in it) propagates the error.

    Args:
        statistic: Maps the (resampled) arrays to a float.
        *arrays: One or more arrays with the same length N >= 2 along axis 0.
        n_boot: Number of replicates (>= 1).
        level: Confidence level in (0, 1).
        seed: Seed of the generator (the same seed gives the same interval).

    Returns:
        A :class:`ConfidenceInterval`.
    """
    if not arrays:
        raise ValueError("arrays: pass at least one array to resample")
    arrs = [np.asarray(a) for a in arrays]
    n = arrs[0].shape[0] if arrs[0].ndim else 0
    for i, a in enumerate(arrs):
        if a.ndim == 0 or a.shape[0] != n:
            raise ValueError(
                f"arrays[{i}]: first axis {a.shape[:1]} differs from arrays[0]'s {n}; "
                "resampled arrays must share it"
            )
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            raise ValueError(f"arrays[{i}]: contains NaN or infinite values")
    if n < 2:
        raise ValueError(f"arrays: need at least 2 units to resample, got {n}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: must lie in (0, 1), got {level!r}")
    if int(n_boot) != n_boot or n_boot < 1:
        raise ValueError(f"n_boot: must be a positive integer, got {n_boot!r}")
    rng = np.random.default_rng(seed)
    estimate = float(statistic(*arrs))
    reps = np.empty(int(n_boot))
    for b in range(int(n_boot)):
        idx = rng.integers(0, n, size=n)
        reps[b] = float(statistic(*[a[idx] for a in arrs]))
    low, high = np.quantile(reps, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return ConfidenceInterval(estimate, float(low), float(high), float(level), int(n_boot), int(n))
