"""Cross-checks of the hand-written metrics against scikit-learn and scipy.

Every metric in ``ppl_ood.metrics`` is recomputed with a reference implementation on seeded
random inputs (several seeds and sizes, ties in the scores, tiny sets, all-equal scores, heavy
class imbalance):

=================================  =====================================================
ours                               reference
=================================  =====================================================
``average_ranks``                  ``scipy.stats.rankdata(method="average")``
``auroc``                          ``sklearn.metrics.roc_auc_score``
``aupr``                           ``sklearn.metrics.average_precision_score`` and the
                                   step-wise sum over ``precision_recall_curve``
``brier_score``                    ``sklearn.metrics.brier_score_loss``, one call per step
``reliability_bins``               ``sklearn.calibration.calibration_curve`` (uniform bins)
                                   for the per-bin means, ``numpy.histogram`` on the same
                                   edges for the per-bin counts
``expected_calibration_error``     no sklearn function: recomputed from calibration_curve's
                                   bin means and numpy.histogram's bin counts, same edges
=================================  =====================================================

Tolerance: ``ATOL = 1e-12`` absolute (``rtol = 0``) for every float comparison; ranks and bin
counts must be equal exactly.

Bin-edge conventions (why the calibration comparisons keep values off the interior edges):
ours documents bin ``b`` as ``[b/B, (b+1)/B)`` (the last bin also holds 1, like
``numpy.histogram``); ``calibration_curve`` uses ``np.searchsorted(edges[1:-1], p)`` (side
"left"), i.e. ``(b/B, (b+1)/B]`` with the first bin also holding 0. The two conventions differ
only for a value that lies exactly on an interior edge, so the random-input tests assert that
no value is within ``EDGE_GUARD`` of one; values exactly on edges are tested separately
against ``numpy.histogram``, which shares our documented convention.
"""

from __future__ import annotations

import numpy as np
import pytest

from ppl_ood.evaluation.metrics import (
    CRASH_STEP_2S,
    ECE_BINS,
    aupr,
    auroc,
    average_ranks,
    brier_score,
    expected_calibration_error,
    reliability_bins,
)

pytest.importorskip("sklearn")  # this whole file is a cross-check against scikit-learn
skm = pytest.importorskip("sklearn.metrics")
skcal = pytest.importorskip("sklearn.calibration")
rankdata = pytest.importorskip("scipy.stats").rankdata

ATOL = 1e-12  # absolute tolerance of every float comparison (rtol = 0)
EDGE_GUARD = 1e-9  # random probabilities stay at least this far from every interior bin edge


# ----------------------------------------------------------------------------- inputs
# (kind, seed, N): continuous scores, few-level scores (many ties), 0/1 scores, all-equal
# scores, tiny sets, and heavy imbalance (a single crash, or a single non-crash).
SCORE_CASES = [
    ("continuous", 0, 50),
    ("continuous", 1, 500),
    ("continuous", 2, 5000),
    ("ties", 3, 40),
    ("ties", 4, 1000),
    ("ties", 5, 5000),
    ("binary_score", 6, 100),
    ("constant", 7, 10),
    ("constant", 8, 1000),
    ("tiny", 9, 2),
    ("tiny", 10, 3),
    ("tiny", 11, 4),
    ("tiny", 12, 5),
    ("one_crash", 13, 2000),
    ("three_crashes", 14, 5000),
    ("one_safe", 15, 1000),
]


def make_scores(kind: str, seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) float scores and (N,) bool labels with both classes present."""
    rng = np.random.default_rng(seed)
    latent = rng.normal(size=n)
    if kind in ("one_crash", "three_crashes", "one_safe"):
        k = {"one_crash": 1, "three_crashes": 3, "one_safe": 1}[kind]
        y = np.zeros(n, dtype=bool)
        # the rare class sits at mildly higher latent scores, but not perfectly separated
        y[rng.choice(n, size=k, replace=False)] = True
        latent = latent + 1.0 * y
        if kind == "one_safe":
            y = ~y
    else:
        y = rng.random(n) < 1.0 / (1.0 + np.exp(-1.5 * latent))
    if kind == "ties":
        score = np.round(latent * 1.5)  # about 9 distinct levels, many ties across the classes
    elif kind == "binary_score":
        score = (latent > 0).astype(np.float64)
    elif kind == "constant":
        score = np.full(n, 0.25)
    elif kind == "tiny":
        score = rng.integers(0, 3, size=n).astype(np.float64)  # ties likely
    else:
        score = latent + 0.5 * rng.normal(size=n)
    # both classes must be present (ours and sklearn raise otherwise)
    if y.all():
        y[rng.integers(n)] = False
    if not y.any():
        y[rng.integers(n)] = True
    return score, y


def make_probs(kind: str, seed: int, n: int, steps: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(N, T) probabilities in [0, 1] and (N, T) 0/1 cumulative ("collided by t") labels."""
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        p = rng.random((n, steps))
    elif kind == "rare":  # most mass near 0, as for crash probabilities: heavy imbalance
        p = rng.beta(0.3, 4.0, size=(n, steps))
    elif kind == "constant":
        p = np.full((n, steps), 0.37)
    elif kind == "with_0_and_1":
        p = rng.random((n, steps))
        p[rng.random((n, steps)) < 0.2] = 0.0
        p[rng.random((n, steps)) < 0.2] = 1.0
    else:  # pragma: no cover
        raise AssertionError(kind)
    p = np.sort(p, axis=1)  # "collided by step t" grows with t
    # miscalibrated on purpose (frequency p**1.5 rather than p), so ECE is far from 0
    event = rng.random((n, steps)) < p**1.5
    y = np.maximum.accumulate(event, axis=1).astype(np.float64)  # cumulative labels
    return p, y


PROB_CASES = [
    ("uniform", 0, 1),
    ("uniform", 1, 7),
    ("uniform", 2, 200),
    ("uniform", 3, 3000),
    ("rare", 4, 50),
    ("rare", 5, 3000),
    ("constant", 6, 20),
    ("with_0_and_1", 7, 500),
]
N_BINS = [1, 2, 5, 10, ECE_BINS, 37]


def assert_off_interior_edges(p: np.ndarray, n_bins: int) -> None:
    """Guard of the random inputs: no value near an interior edge (see the module docstring)."""
    interior = np.linspace(0.0, 1.0, n_bins + 1)[1:-1]
    if interior.size:
        assert np.min(np.abs(p.ravel()[:, None] - interior[None, :])) > EDGE_GUARD


# ----------------------------------------------------------------------------- ranks
RANK_INPUTS = {
    "continuous": np.random.default_rng(0).normal(size=1000),
    "int_ties": np.random.default_rng(1).integers(0, 7, size=500).astype(np.float64),
    "all_equal": np.full(17, 3.5),
    "single": np.array([2.0]),
    "empty": np.array([], dtype=np.float64),
    "pair_tied": np.array([1.0, 1.0]),
    "infinities_and_signed_zero": np.array([np.inf, -0.0, 0.0, -np.inf, 1.0, np.inf, 0.0]),
    "int_dtype": np.random.default_rng(2).integers(-3, 3, size=300),
}


@pytest.mark.parametrize("name", list(RANK_INPUTS))
def test_average_ranks_match_scipy_rankdata(name):
    x = RANK_INPUTS[name]
    ours = average_ranks(x)
    ref = rankdata(x, method="average")
    assert ours.dtype == np.float64
    # average ranks are multiples of 1/2: representable exactly, so compared exactly
    np.testing.assert_array_equal(ours, ref)


def test_average_ranks_nan_like_rankdata():
    x = np.array([np.nan, 1.0, np.nan])
    np.testing.assert_array_equal(average_ranks(x), rankdata(x, method="average"))


# ----------------------------------------------------------------------------- AUROC
@pytest.mark.parametrize(("kind", "seed", "n"), SCORE_CASES)
def test_auroc_matches_roc_auc_score(kind, seed, n):
    score, y = make_scores(kind, seed, n)
    ref = skm.roc_auc_score(y, score)
    assert auroc(score, y) == pytest.approx(ref, abs=ATOL, rel=0)
    # 0/1 integer labels give the same value as bool labels
    assert auroc(score, y.astype(int)) == pytest.approx(ref, abs=ATOL, rel=0)


def test_auroc_uses_the_2s_step_of_2d_labels():
    rng = np.random.default_rng(20)
    n = 400
    collided = rng.random((n, 16)) < 0.3  # independent columns: a wrong column gives another AUC
    score = rng.normal(size=n) + collided[:, CRASH_STEP_2S]
    ref = skm.roc_auc_score(collided[:, CRASH_STEP_2S], score)
    assert auroc(score, collided) == pytest.approx(ref, abs=ATOL, rel=0)
    assert aupr(score, collided) == pytest.approx(
        skm.average_precision_score(collided[:, CRASH_STEP_2S], score), abs=ATOL, rel=0
    )


def test_auroc_extremes_and_constant():
    y = np.array([0, 0, 1, 0, 1, 1])
    s = np.array([0.1, 0.2, 0.9, 0.3, 0.8, 0.7])
    assert auroc(s, y) == 1.0 == skm.roc_auc_score(y, s)
    assert auroc(-s, y) == 0.0 == skm.roc_auc_score(y, -s)
    assert auroc(np.zeros(6), y) == 0.5 == skm.roc_auc_score(y, np.zeros(6))


# ----------------------------------------------------------------------------- AUPR
# Definition (both ours and sklearn's average_precision_score): the step-wise, non-interpolated
# average precision AP = sum_k (R_k - R_{k-1}) P_k over the distinct score thresholds taken from
# the highest down (tied scores enter together), with R_0 = 0. It is NOT the trapezoid
# sklearn.metrics.auc(recall, precision); test_aupr_is_not_the_trapezoid pins that.
def stepwise_ap_from_pr_curve(y: np.ndarray, score: np.ndarray) -> float:
    precision, recall, _ = skm.precision_recall_curve(y, score)
    # sklearn returns recall decreasing to 0 (and precision ending with 1): the step-wise sum
    # takes the precision at the right end (higher recall) of each recall increment
    return float(np.sum((recall[:-1] - recall[1:]) * precision[:-1]))


@pytest.mark.parametrize(("kind", "seed", "n"), SCORE_CASES)
def test_aupr_matches_average_precision_score(kind, seed, n):
    score, y = make_scores(kind, seed, n)
    ours = aupr(score, y)
    assert ours == pytest.approx(skm.average_precision_score(y, score), abs=ATOL, rel=0)
    assert ours == pytest.approx(stepwise_ap_from_pr_curve(y, score), abs=ATOL, rel=0)


def test_aupr_of_constant_score_is_the_crash_rate():
    score, y = make_scores("constant", 8, 1000)
    assert aupr(score, y) == pytest.approx(y.mean(), abs=ATOL, rel=0)


@pytest.mark.parametrize(("kind", "seed", "n"), [("ties", 3, 40), ("constant", 7, 10)])
def test_aupr_is_not_the_trapezoid(kind, seed, n):
    score, y = make_scores(kind, seed, n)
    precision, recall, _ = skm.precision_recall_curve(y, score)
    trapezoid = skm.auc(recall, precision)
    # the trapezoid is optimistic here by far more than any rounding
    assert trapezoid - aupr(score, y) > 1e-3


# ----------------------------------------------------------------------------- Brier
@pytest.mark.parametrize(("kind", "seed", "n"), PROB_CASES)
def test_brier_matches_brier_score_loss_per_step(kind, seed, n):
    p, y = make_probs(kind, seed, n)
    ours = brier_score(p, y)
    assert ours.shape == (16,)
    # cumulative labels: early steps often have a single class (all 0), which sklearn accepts
    ref = np.array([skm.brier_score_loss(y[:, t], p[:, t]) for t in range(16)])
    np.testing.assert_allclose(ours, ref, atol=ATOL, rtol=0)


# ----------------------------------------------------------------------------- calibration
def reference_bins(p_t: np.ndarray, y_t: np.ndarray, n_bins: int):
    """Per-bin counts (numpy.histogram) and calibration_curve's means, same uniform edges."""
    edges = np.linspace(0.0, 1.0, n_bins + 1)  # as calibration_curve(strategy="uniform")
    counts = np.histogram(p_t, bins=edges)[0]
    prob_true, prob_pred = skcal.calibration_curve(y_t, p_t, n_bins=n_bins, strategy="uniform")
    return edges, counts, prob_true, prob_pred


@pytest.mark.parametrize("n_bins", N_BINS)
@pytest.mark.parametrize(("kind", "seed", "n"), PROB_CASES)
def test_reliability_bins_match_calibration_curve(kind, seed, n, n_bins):
    p, y = make_probs(kind, seed, n)
    assert_off_interior_edges(p, n_bins)
    rel = reliability_bins(p, y, n_bins)
    assert rel.counts.shape == rel.confidence.shape == rel.frequency.shape == (16, n_bins)
    for t in range(16):
        edges, counts, prob_true, prob_pred = reference_bins(p[:, t], y[:, t], n_bins)
        np.testing.assert_array_equal(rel.edges, edges)
        np.testing.assert_array_equal(rel.counts[t], counts)
        full = counts > 0  # calibration_curve drops the empty bins
        assert full.sum() == prob_pred.size
        np.testing.assert_allclose(rel.confidence[t, full], prob_pred, atol=ATOL, rtol=0)
        np.testing.assert_allclose(rel.frequency[t, full], prob_true, atol=ATOL, rtol=0)
        assert np.isnan(rel.confidence[t, ~full]).all()
        assert np.isnan(rel.frequency[t, ~full]).all()


def reference_ece(p: np.ndarray, y: np.ndarray, n_bins: int) -> np.ndarray:
    r"""ECE_t = sum_b (n_b / N) |prob_true_b - prob_pred_b| from calibration_curve's bin means
    and numpy.histogram's bin counts on the same edges (sklearn has no ECE function)."""
    out = []
    for t in range(p.shape[1]):
        _, counts, prob_true, prob_pred = reference_bins(p[:, t], y[:, t], n_bins)
        n_full = counts[counts > 0]
        out.append(np.sum(n_full * np.abs(prob_true - prob_pred)) / p.shape[0])
    return np.array(out)


@pytest.mark.parametrize("n_bins", N_BINS)
@pytest.mark.parametrize(("kind", "seed", "n"), PROB_CASES)
def test_ece_matches_calibration_curve(kind, seed, n, n_bins):
    p, y = make_probs(kind, seed, n)
    assert_off_interior_edges(p, n_bins)
    ref = reference_ece(p, y, n_bins)
    np.testing.assert_allclose(expected_calibration_error(p, y, n_bins), ref, atol=ATOL, rtol=0)


def test_ece_default_is_15_bins():
    p, y = make_probs("uniform", 30, 2000)
    assert ECE_BINS == 15
    ref = reference_ece(p, y, 15)
    np.testing.assert_allclose(expected_calibration_error(p, y), ref, atol=ATOL, rtol=0)
    # and it is not the 10-bin value: the number of bins matters on these inputs
    assert np.max(np.abs(reference_ece(p, y, 10) - ref)) > 1e-6


@pytest.mark.parametrize("n_bins", [1, 2, 4, 8, 16])
def test_values_on_dyadic_edges_follow_the_documented_convention(n_bins):
    # k / B with B a power of 2 is exact in binary, as are the np.linspace edges, so there is
    # no rounding: bin b = [b/B, (b+1)/B), last bin closed, exactly as numpy.histogram.
    # (calibration_curve would put k/B, 0 < k < B, one bin lower; see the module docstring.)
    grid = np.arange(n_bins + 1) / n_bins
    p = np.repeat(grid, 3)[:, None] * np.ones((1, 16))
    y = np.zeros_like(p)
    rel = reliability_bins(p, y, n_bins)
    counts = np.histogram(p[:, 0], bins=np.linspace(0.0, 1.0, n_bins + 1))[0]
    np.testing.assert_array_equal(rel.counts, np.broadcast_to(counts, (16, n_bins)))


def test_default_bins_agree_with_edges_on_sample_mean_grids():
    # Means of S draws in {0, 1} are k / S. With the default 15 bins, every k / S for S <= 200
    # lands in the bin numpy.histogram gives on rel.edges (checked with rounding included).
    for s in range(1, 201):
        p = (np.arange(s + 1) / s)[:, None] * np.ones((1, 16))
        rel = reliability_bins(p, np.zeros_like(p))
        np.testing.assert_array_equal(rel.counts[0], np.histogram(p[:, 0], bins=rel.edges)[0])


# Values on a grid point b/B are binned by the returned edges (floor(p * B) was off by one bin
# at B=10, p=0.3 and the like, since linspace's edge is 0.30000000000000004).
@pytest.mark.parametrize(
    ("n_bins", "p_low", "p_edge"), [(10, 0.25, 0.3), (5, 0.5, 0.6), (20, 0.125, 0.15)]
)
def test_grid_values_binned_by_the_returned_edges(n_bins, p_low, p_edge):
    # p_low is well inside bin b-1; p_edge is the float nearest b/B, which lies just below the
    # linspace edge, so both belong to bin b-1 by rel.edges.
    p = np.array([[p_low], [p_edge]]) * np.ones((1, 16))
    y = np.array([[0.0], [1.0]]) * np.ones((1, 16))
    rel = reliability_bins(p, y, n_bins)
    assert rel.edges[round(p_edge * n_bins)] > p_edge  # the returned edge is above p_edge
    np.testing.assert_array_equal(rel.counts[0], np.histogram(p[:, 0], bins=rel.edges)[0])
    prob_true, prob_pred = skcal.calibration_curve(y[:, 0], p[:, 0], n_bins=n_bins)
    full = rel.counts[0] > 0
    np.testing.assert_allclose(rel.confidence[0, full], prob_pred, atol=ATOL, rtol=0)
    np.testing.assert_allclose(rel.frequency[0, full], prob_true, atol=ATOL, rtol=0)
    np.testing.assert_allclose(
        expected_calibration_error(p, y, n_bins), reference_ece(p, y, n_bins), atol=ATOL, rtol=0
    )
