"""Tests of ppl_ood.evaluation.curves and ppl_ood.evaluation.metrics on synthetic scores with known
answers."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from ppl_ood.config import UnknownNameError
from ppl_ood.evaluation.curves import AUTONOMY_LEVELS, THRESHOLD_S, Curve
from ppl_ood.evaluation.metrics import (
    ECE_BINS,
    aupr,
    auroc,
    average_ranks,
    bootstrap_ci,
    brier_score,
    crashed_within_2s,
    expected_calibration_error,
    reliability_bins,
)
from ppl_ood.evaluation.rules import DeterministicNLLRule, evaluate_at, get_rule, sweep
from ppl_ood.evaluation.tables import averted_table, table_csv, table_markdown
from ppl_ood.registry import RULES
from ppl_ood.task import CRASH_STEP_2S, HORIZON


def synthetic(n: int, seed: int, crash_rate: float = 0.3, ties: bool = False):
    """Crash labels and informative inputs for every rule (optionally with many ties)."""
    rng = np.random.default_rng(seed)
    y = rng.random(n) < crash_rate
    mu = np.where(y, 1.5, 3.0) + rng.normal(0.0, 1.0, n)
    sd = np.abs(rng.normal(0.5, 0.3, n))
    nll = rng.normal(0.0, 1.0, n) + 0.7 * y
    if ties:
        mu, sd, nll = np.round(mu * 2) / 2, np.round(sd, 1), np.round(nll)
    return y, {"ttc_mean": mu, "ttc_std": sd, "nll": nll}


def inputs_for(rule: str, x: dict) -> dict:
    return {k: x[k] for k in RULES.get(rule).consumes}


# ----------------------------------------------------------------------------- sweep
@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("name", RULES.names())
def test_every_curve_spans_autonomy_0_to_1_and_betas_reproduce_it(name, ties):
    y, x = synthetic(300, seed=1, ties=ties)
    curve = sweep(name, y, **inputs_for(name, x))
    k = len(curve.autonomy)
    assert curve.autonomy.shape == curve.averted.shape == (k,)
    assert curve.betas.shape == (k, len(RULES.get(name).beta_names))
    assert (curve.autonomy[0], curve.averted[0]) == (0.0, 1.0)
    assert (curve.autonomy[-1], curve.averted[-1]) == (1.0, 0.0)
    assert np.all(np.diff(curve.autonomy) > 0)
    assert np.all(np.diff(curve.averted) <= 0)
    again = evaluate_at(name, curve.betas, y, **inputs_for(name, x))
    np.testing.assert_array_equal(again.autonomy, curve.autonomy)
    np.testing.assert_array_equal(again.averted, curve.averted)


@pytest.mark.parametrize("name", ["uncertainty", "deterministic", "nll"])
def test_scalar_sweep_finds_every_distinct_operating_point(name):
    y, x = synthetic(200, seed=2, ties=True)
    curve = sweep(name, y, **inputs_for(name, x))
    b = get_rule(name).break_even(**inputs_for(name, x))
    distinct = len(np.unique(np.round(b, 9)))  # exact ties that (mu - 2) / sigma rounds apart
    assert len(curve.autonomy) == distinct + 1
    # A dense grid of betas finds no operating point the sweep lacks.
    grid = np.r_[-np.inf, np.linspace(-60, 60, 20001), np.inf]
    dense = evaluate_at(name, grid, y, **inputs_for(name, x))
    assert set(dense.autonomy.tolist()) <= set(curve.autonomy.tolist())


def test_hand_made_deterministic_curve_and_betas():
    mu = np.array([1.0, 2.0, 3.0, 3.0])
    y = np.array([1, 0, 1, 0])
    c = sweep("deterministic", y, ttc_mean=mu)
    np.testing.assert_array_equal(c.autonomy, [0.0, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(c.averted, [1.0, 0.5, 0.5, 0.0])
    np.testing.assert_array_equal(c.betas[:, 0], [2.0, 0.5, -0.5, -2.0])  # mu - beta < 2
    assert c.beta_names == ("beta_mu",) and (c.n_motions, c.n_crashes) == (4, 2)


def test_uncertainty_rule_with_zero_std_has_only_the_fixed_point_and_the_trivial_rules():
    mu = np.array([1.0, 3.0, 1.5, 4.0])
    y = np.array([1, 0, 0, 1])
    c = sweep("uncertainty", y, ttc_mean=mu, ttc_std=np.zeros(4))
    np.testing.assert_array_equal(c.autonomy, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(c.averted, [1.0, 0.5, 0.0])
    np.testing.assert_array_equal(c.betas[:, 0], [np.inf, 0.0, -np.inf])


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("name", ["uncertainty", "deterministic"])
def test_perfect_predictor_averts_every_crash_up_to_the_non_crash_fraction(name, ties):
    """With crash rate c: averted = 1 for autonomy <= 1 - c, then linear down to 0 at 1."""
    rng = np.random.default_rng(3)
    n = 400
    y = np.zeros(n, dtype=bool)
    y[rng.permutation(n)[:100]] = True  # c = 0.25
    mu = np.where(y, 1.0, 3.0) if ties else np.where(y, rng.uniform(0, 2, n), rng.uniform(2, 4, n))
    x = {"ttc_mean": mu, "ttc_std": np.full(n, 0.3)}
    curve = sweep(name, y, **inputs_for(name, x))
    expected = np.minimum(1.0, (1.0 - np.asarray(AUTONOMY_LEVELS)) / 0.25)  # 1, 1, 1, .8, .4
    np.testing.assert_allclose(curve.averted_at(), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(curve.averted, np.minimum(1.0, (1.0 - curve.autonomy) / 0.25))


def test_random_score_lies_on_the_diagonal():
    """Sup-norm tolerance 0.03: the gap is a hypergeometric bridge with scale
    sqrt((1 - c) / C) = 0.011 for C = 6,000 crashes, so 0.03 is ~2.8 Kolmogorov units (P ~ 1e-6)."""
    rng = np.random.default_rng(4)
    n = 20000
    y = rng.random(n) < 0.3
    curve = sweep("nll", y, nll=rng.random(n))
    assert np.max(np.abs(curve.averted - (1.0 - curve.autonomy))) < 0.03
    np.testing.assert_allclose(curve.averted_at(), 1.0 - np.asarray(AUTONOMY_LEVELS), atol=0.03)


def test_interpolation_is_linear_between_operating_points():
    c = Curve(
        "x",
        np.array([0.0, 0.4, 1.0]),
        np.array([1.0, 0.8, 0.0]),
        np.zeros((3, 1)),
        ("beta",),
        10,
        5,
    )
    np.testing.assert_allclose(
        c.averted_at([0.0, 0.2, 0.4, 0.5, 0.9, 1.0]),
        [1.0, 0.9, 0.8, 0.8 * 5 / 6, 0.8 / 6, 0.0],
        atol=1e-15,
    )
    assert c.averted_at(0.7).shape == ()


# ----------------------------------------------------------------------------- envelope
def test_hand_made_envelope_beats_either_threshold_alone():
    # A: caught by mu; B: a crash only the NLL sees; C, D: safe.
    mu = np.array([1.0, 3.0, 3.0, 2.5])
    nll = np.array([0.0, 9.0, 0.0, 0.0])
    y = np.array([1, 1, 0, 0])
    env = sweep("deterministic+nll", y, ttc_mean=mu, nll=nll)
    np.testing.assert_array_equal(env.autonomy, [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(env.averted, [1.0, 1.0, 1.0, 0.5, 0.0])
    assert sweep("deterministic", y, ttc_mean=mu).averted_at(0.5) == 0.5
    again = evaluate_at("deterministic+nll", env.betas, y, ttc_mean=mu, nll=nll)
    np.testing.assert_array_equal(again.averted, env.averted)


def brute_force_envelope(y, mu, nll):
    """All threshold pairs from an independent grid (mu in halves, nll integers), then the front."""
    bm = np.r_[
        -np.inf, np.unique(mu - THRESHOLD_S) + 0.25, np.unique(mu - THRESHOLD_S) - 0.25, np.inf
    ]
    bn = np.r_[-np.inf, np.unique(nll) + 0.5, np.unique(nll) - 0.5, np.inf]
    pairs = np.array(list(itertools.product(bm, bn)))
    pts = evaluate_at("deterministic+nll", pairs, y, ttc_mean=mu, nll=nll)  # max per autonomy
    after = np.r_[np.maximum.accumulate(pts.averted[::-1])[::-1][1:], -np.inf]
    keep = pts.averted >= after
    return pts.autonomy[keep], pts.averted[keep]


@pytest.mark.parametrize("seed", range(6))
def test_envelope_equals_brute_force_over_all_threshold_pairs(seed):
    rng = np.random.default_rng(seed)
    n = 14
    y = rng.random(n) < 0.4
    y[:2] = [True, False]
    mu = np.round(rng.uniform(0, 4, n) * 2) / 2  # ties on purpose
    nll = np.round(rng.normal(0, 2, n))
    env = sweep("deterministic+nll", y, ttc_mean=mu, nll=nll)
    aut, av = brute_force_envelope(y, mu, nll)
    np.testing.assert_array_equal(env.autonomy, aut)
    np.testing.assert_array_equal(env.averted, av)


def test_envelope_dominates_both_of_its_one_threshold_rules():
    y, x = synthetic(400, seed=5, ties=True)
    env = sweep("deterministic+nll", y, ttc_mean=x["ttc_mean"], nll=x["nll"])
    for sub in (sweep("deterministic", y, ttc_mean=x["ttc_mean"]), sweep("nll", y, nll=x["nll"])):
        for a, v in zip(sub.autonomy, sub.averted):
            assert np.any((env.autonomy >= a) & (env.averted >= v))


def test_envelope_with_a_bounded_number_of_nll_thresholds():
    y, x = synthetic(300, seed=6)
    rule = DeterministicNLLRule(max_nll_thresholds=20)
    c = rule.sweep(y, ttc_mean=x["ttc_mean"], nll=x["nll"])
    exact = sweep("deterministic+nll", y, ttc_mean=x["ttc_mean"], nll=x["nll"])
    assert (c.autonomy[0], c.autonomy[-1]) == (0.0, 1.0)
    assert np.all(c.averted_at() <= exact.averted_at() + 1e-12)
    assert len(np.unique(c.betas[:, 1])) <= 20


def test_thresholds_chosen_on_one_set_transfer_to_another():
    """The paper's reading: record the envelope's thresholds, rerun those rules on test data."""
    y_sel, x_sel = synthetic(300, seed=15)
    y_test, x_test = synthetic(300, seed=16)
    chosen = sweep("deterministic+nll", y_sel, ttc_mean=x_sel["ttc_mean"], nll=x_sel["nll"])
    moved = evaluate_at(
        "deterministic+nll", chosen.betas, y_test, ttc_mean=x_test["ttc_mean"], nll=x_test["nll"]
    )
    env = sweep("deterministic+nll", y_test, ttc_mean=x_test["ttc_mean"], nll=x_test["nll"])
    assert np.all(np.diff(moved.autonomy) > 0) and moved.betas.shape[1] == 2
    for a, v in zip(moved.autonomy, moved.averted):  # never above the test set's own envelope
        assert np.any((env.autonomy >= a) & (env.averted >= v))


# ----------------------------------------------------------------------------- the formulas
def test_rules_apply_the_papers_formulas_literally():
    y, x = synthetic(200, seed=7)
    betas = np.array([-3.0, -0.5, 0.0, 0.7, 2.0])
    m, sd, nll = x["ttc_mean"][None], x["ttc_std"][None], x["nll"][None]
    b = betas[:, None]
    pairs = [
        ("uncertainty", m - b * sd < THRESHOLD_S),
        ("deterministic", m - b < THRESHOLD_S),
        ("nll", nll > b),
    ]
    for name, ref in pairs:
        mine = get_rule(name).intervene(betas, **inputs_for(name, x))
        np.testing.assert_array_equal(mine, ref)


def test_intervene_shapes():
    _, x = synthetic(50, seed=8)
    rule = get_rule("uncertainty")
    assert rule.intervene(1.0, ttc_mean=x["ttc_mean"], ttc_std=x["ttc_std"]).shape == (50,)
    assert rule.intervene([0.0, 1.0, 2.0], ttc_mean=x["ttc_mean"], ttc_std=x["ttc_std"]).shape == (
        3,
        50,
    )
    both = get_rule("deterministic+nll")
    assert both.intervene([0.0, 1.0], ttc_mean=x["ttc_mean"], nll=x["nll"]).shape == (50,)
    assert both.intervene(np.zeros((4, 2)), ttc_mean=x["ttc_mean"], nll=x["nll"]).shape == (4, 50)
    assert rule.intervene(np.inf, ttc_mean=x["ttc_mean"], ttc_std=0 * x["ttc_std"]).all()


# ----------------------------------------------------------------------------- metrics
def test_auroc_and_aupr_known_values():
    y = np.array([0, 0, 1, 1])
    s = np.array([0.1, 0.4, 0.35, 0.8])  # the classic example: AUROC 0.75, AP 0.8333
    assert auroc(s, y) == pytest.approx(0.75)
    assert aupr(s, y) == pytest.approx(5 / 6)
    assert auroc(y.astype(float), y) == 1.0 and aupr(y.astype(float), y) == 1.0
    assert auroc(-y.astype(float), y) == 0.0
    assert auroc(np.ones(4), y) == 0.5
    assert aupr(np.ones(4), y) == pytest.approx(0.5)  # the crash rate


def test_auroc_with_ties_equals_the_pairwise_count():
    rng = np.random.default_rng(9)
    y = rng.random(300) < 0.3
    s = rng.integers(0, 5, 300).astype(float) + y  # informative, heavily tied
    pos, neg = s[y][:, None], s[~y][None, :]
    ref = np.mean((pos > neg) + 0.5 * (pos == neg))
    assert auroc(s, y) == pytest.approx(ref, abs=1e-12)
    np.testing.assert_allclose(average_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1.0, 3.5, 2.0])


def test_brier_known_values():
    y = np.tile(np.array([[0.0], [1.0]]), (1, HORIZON))  # (2, 16)
    p = np.tile(np.array([[0.2], [0.9]]), (1, HORIZON))
    np.testing.assert_allclose(brier_score(p, y), np.full(HORIZON, 0.025))
    np.testing.assert_allclose(brier_score(np.full_like(y, 0.5), y), np.full(HORIZON, 0.25))
    assert brier_score(y, y).shape == (HORIZON,) and np.all(brier_score(y, y) == 0)


def test_ece_of_a_calibrated_predictor_is_near_zero_and_of_a_biased_one_is_the_bias():
    rng = np.random.default_rng(10)
    p = rng.random((60000, HORIZON))
    y = (rng.random(p.shape) < p).astype(float)
    ece = expected_calibration_error(p, y)
    assert ece.shape == (HORIZON,) and np.all(ece < 0.015)  # ~0.006 expected from noise
    y_half = np.zeros((100, HORIZON))
    y_half[:50] = 1
    np.testing.assert_allclose(
        expected_calibration_error(np.full((100, HORIZON), 0.9), y_half), 0.4
    )
    rel = reliability_bins(np.ones((5, HORIZON)), np.ones((5, HORIZON)))  # p = 1 is in the last bin
    assert rel.counts.shape == (HORIZON, ECE_BINS) and np.all(rel.counts[:, -1] == 5)
    json.dumps(rel.to_dict(), allow_nan=False)


def test_bootstrap_ci_covers_the_true_mean_and_is_seeded():
    rng = np.random.default_rng(11)
    data = rng.normal(3.0, 1.0, 200)
    ci = bootstrap_ci(np.mean, data, n_boot=2000, seed=0)
    assert ci.low < 3.0 < ci.high and ci.low < ci.estimate < ci.high
    assert ci == bootstrap_ci(np.mean, data, n_boot=2000, seed=0)
    # Coverage over 200 data sets of 40 (percentile bootstrap slightly under-covers at n = 40).
    hits = [bootstrap_ci(np.mean, rng.normal(3.0, 1.0, 40), n_boot=300, seed=i) for i in range(200)]
    coverage = np.mean([c.low < 3.0 < c.high for c in hits])
    assert 0.88 <= coverage <= 0.99
    # Over motions, resampling several arrays jointly.
    y, x = synthetic(300, seed=12)
    ci2 = bootstrap_ci(lambda yy, s: auroc(s, yy), y, -x["ttc_mean"], n_boot=200)
    assert ci2.low <= ci2.estimate <= ci2.high and ci2.n == 300


# ----------------------------------------------------------------------------- tables
def test_table_markdown_and_csv_like_table_one():
    a = Curve(
        "deterministic",
        np.array([0.0, 1.0]),
        np.array([1.0, 0.0]),
        np.zeros((2, 1)),
        ("beta_mu",),
        10,
        3,
    )
    b = Curve(
        "nll",
        np.array([0.0, 0.5, 1.0]),
        np.array([1.0, 0.2, 0.0]),
        np.zeros((3, 1)),
        ("beta_nll",),
        10,
        3,
    )
    table = averted_table({"Deterministic": a, "NLL": b})
    md = table_markdown(table)
    assert md.splitlines()[0] == "| Method | 50% | 60% | 70% | 80% | 90% |"
    assert (
        md.splitlines()[2]
        == "| Deterministic | **50.0** | **40.0** | **30.0** | **20.0** | **10.0** |"
    )
    assert md.splitlines()[3] == "| NLL | 20.0 | 16.0 | 12.0 | 8.0 | 4.0 |"
    csv_text = table_csv(table)
    assert csv_text.splitlines()[0].startswith("method,n_seeds,50%,50% low,50% high")
    json.dumps(table, allow_nan=False)
    seeds = averted_table({"Deterministic": [a, b, a]}, n_boot=200)
    row = seeds["rows"][0]
    assert row["n_seeds"] == 3 and row["averted"][0] == pytest.approx(40.0)
    assert row["low"][0] <= 40.0 <= row["high"][0]
    assert "[" in table_markdown(seeds)


def test_curve_to_dict_is_strict_json_and_round_trips():
    y, x = synthetic(100, seed=13)
    c = sweep("uncertainty", y, ttc_mean=x["ttc_mean"], ttc_std=x["ttc_std"])
    d = json.loads(json.dumps(c.to_dict(), allow_nan=False))
    back = Curve.from_dict(d)
    np.testing.assert_array_equal(back.betas, c.betas)
    np.testing.assert_array_equal(back.averted, c.averted)
    assert back.beta_names == c.beta_names and back.n_crashes == c.n_crashes


# ----------------------------------------------------------------------------- errors
def test_bad_inputs_name_the_argument():
    y, x = synthetic(50, seed=14)
    mu, sd = x["ttc_mean"], x["ttc_std"]
    with pytest.raises(ValueError, match="ttc_mean: length 49 does not match the 50"):
        sweep("deterministic", y, ttc_mean=mu[:-1])
    with pytest.raises(ValueError, match="ttc_std: contains 1 NaN"):
        sweep("uncertainty", y, ttc_mean=mu, ttc_std=np.r_[sd[:-1], np.nan])
    with pytest.raises(ValueError, match="ttc_std: standard deviations must be >= 0"):
        sweep("uncertainty", y, ttc_mean=mu, ttc_std=-sd)
    with pytest.raises(ValueError, match=r"missing \['ttc_std'\]"):
        sweep("uncertainty", y, ttc_mean=mu)
    with pytest.raises(ValueError, match=r"unexpected \['nll'\]"):
        sweep("deterministic", y, ttc_mean=mu, nll=mu)
    with pytest.raises(ValueError, match=r"collided: expected \(N, 16\) or \(N,\)"):
        sweep("deterministic", y[:, None, None], ttc_mean=mu)
    with pytest.raises(ValueError, match="collided: labels must be 0 or 1"):
        sweep("deterministic", np.r_[y[:-1], np.nan], ttc_mean=mu)
    with pytest.raises(ValueError, match="collided: no motion crashes"):
        sweep("deterministic", np.zeros(50), ttc_mean=mu)
    with pytest.raises(UnknownNameError, match="rule: unknown name 'bayes'.*deterministic"):
        sweep("bayes", y, ttc_mean=mu)
    with pytest.raises(ValueError, match=r"beta: rule 'deterministic\+nll' takes"):
        evaluate_at("deterministic+nll", [1.0, 2.0, 3.0], y, ttc_mean=mu, nll=mu)
    with pytest.raises(ValueError, match="levels: .* must lie inside"):
        sweep("deterministic", y, ttc_mean=mu).averted_at(80)
    with pytest.raises(ValueError, match="crashed: needs both classes"):
        auroc(mu, np.ones(50))
    with pytest.raises(ValueError, match="score: length"):
        aupr(mu[:-1], y)
    with pytest.raises(ValueError, match=r"probs: expected \(N, 16\)"):
        brier_score(np.zeros((2, 3, 16)), np.zeros((2, 3, 16)))
    with pytest.raises(ValueError, match="collided: shape"):
        brier_score(np.zeros((2, 16)), np.zeros((3, 16)))
    with pytest.raises(ValueError, match=r"probs: values must lie in \[0, 1\]"):
        expected_calibration_error(np.full((2, 16), 1.5), np.zeros((2, 16)))
    with pytest.raises(ValueError, match="n_bins: must be a positive integer"):
        expected_calibration_error(np.zeros((2, 16)), np.zeros((2, 16)), n_bins=0)
    with pytest.raises(ValueError, match=r"arrays\[1\]: first axis"):
        bootstrap_ci(lambda a, b: 0.0, np.zeros(5), np.zeros(4))
    with pytest.raises(ValueError, match="max_nll_thresholds: must be >= 2"):
        DeterministicNLLRule(max_nll_thresholds=1)
    with pytest.raises(ValueError, match="level: must lie in"):
        bootstrap_ci(np.mean, np.zeros(5), level=95)


def test_crash_label_is_step_seven_of_collided():
    collided = np.zeros((3, HORIZON))
    collided[0, CRASH_STEP_2S:] = 1  # crash at 2 s
    collided[1, CRASH_STEP_2S + 1 :] = 1  # crash just after 2 s
    np.testing.assert_array_equal(crashed_within_2s(collided), [True, False, False])


def test_evaluate_at_mean_ties_do_not_let_the_labels_choose():
    # Two thresholds give the same autonomy on this data but avert different crashes: "best"
    # keeps the better one (chosen by these labels), "mean" their average.
    y = np.zeros((4, 16))
    y[[0, 1], 7:] = 1
    nll = np.array([5.0, 1.0, 3.0, 0.0])
    mu = np.array([4.0, 1.0, 4.0, 4.0])  # only motion 1 trips the deterministic rule at beta_mu=0
    betas = np.array([[0.0, np.inf], [-np.inf, 4.0]])  # each intervenes on exactly one motion
    best = evaluate_at("deterministic+nll", betas, y, ttc_mean=mu, nll=nll)
    mean = evaluate_at("deterministic+nll", betas, y, ties="mean", ttc_mean=mu, nll=nll)
    assert best.autonomy.tolist() == mean.autonomy.tolist() == [0.75]
    assert best.averted.tolist() == [0.5] and mean.averted.tolist() == [0.5]
    betas = np.array([[0.0, np.inf], [-np.inf, 2.0]])  # motion 1 (crash) or motion 2 (no crash)
    nll2 = np.array([0.0, 0.0, 3.0, 0.0])
    best = evaluate_at("deterministic+nll", betas, y, ttc_mean=mu, nll=nll2)
    mean = evaluate_at("deterministic+nll", betas, y, ties="mean", ttc_mean=mu, nll=nll2)
    assert best.averted.tolist() == [0.5] and mean.averted.tolist() == [0.25]
    with pytest.raises(ValueError, match="ties"):
        evaluate_at("deterministic+nll", betas, y, ties="worst", ttc_mean=mu, nll=nll2)


# ----------------------------------------------------------------------------- beta < 0 (issue 21)
@pytest.mark.parametrize("name", ["uncertainty", "deterministic", "deterministic+nll"])
def test_neutral_point_is_the_rule_at_beta_zero_and_levels_beyond_it_need_beta_below_zero(name):
    y, x = synthetic(400, seed=21, crash_rate=0.15)
    rule = get_rule(name)
    curve = sweep(name, y, **inputs_for(name, x))
    mask = rule.intervene(rule.neutral, **inputs_for(name, x))  # the rule applied at beta = 0
    assert curve.neutral == pytest.approx((1 - mask.mean(), (mask & y).sum() / y.sum()))
    assert curve.neutral[0] == pytest.approx(np.mean(x["ttc_mean"] >= THRESHOLD_S))
    levels = np.linspace(0.05, 0.95, 19)
    beta = curve.thresholds_at(levels)[:, rule.risk_column]
    far = np.abs(levels - curve.neutral[0]) > 0.02  # away from the point itself
    assert np.all((beta[far] < 0) == (levels[far] > curve.neutral[0]))
    # at an operating point the thresholds are its own, and applying them gives its point back
    k = len(curve.autonomy) // 2
    at = curve.thresholds_at(curve.autonomy[k])
    np.testing.assert_array_equal(at[0], curve.betas[k])
    assert sweep("nll", y, nll=x["nll"]).neutral is None  # no risk reading for the NLL


def test_footnote_autonomy_is_the_share_of_interventions_that_were_needed():
    y, x = synthetic(300, seed=4, crash_rate=0.2)
    curve = sweep("uncertainty", y, ttc_mean=x["ttc_mean"], ttc_std=x["ttc_std"])
    k = len(curve.autonomy) // 3
    mask = get_rule("uncertainty").intervene(curve.betas[k, 0], ttc_mean=x["ttc_mean"],
                                             ttc_std=x["ttc_std"])  # fmt: skip
    tp, fp = (mask & y).sum(), (mask & ~y).sum()
    assert curve.footnote_autonomy()[k] == pytest.approx(1 - fp / (fp + tp))
    assert curve.footnote_autonomy()[-1] == 1.0  # never intervening: nothing unnecessary
    assert curve.footnote_autonomy()[0] == pytest.approx(y.mean())  # always: the crash rate


def test_table_marks_cells_reached_below_zero_and_ends_with_the_random_rule():
    from ppl_ood.evaluation.tables import BELOW_ZERO_ALL, RANDOM_ROW, thresholds_markdown

    y, x = synthetic(500, seed=8, crash_rate=0.15)
    curve = sweep("uncertainty", y, ttc_mean=x["ttc_mean"], ttc_std=x["ttc_std"])
    table = averted_table({"BBB": curve})
    row = table["rows"][0]
    below = [lv > curve.neutral[0] for lv in AUTONOMY_LEVELS]
    assert [bool(k) for k in row["below_zero"]] == below and any(below) and not all(below)
    md = table_markdown(table).splitlines()
    cells = md[2].split(" | ")[1:]
    assert [BELOW_ZERO_ALL in c for c in cells] == below
    assert md[3] == f"| *{RANDOM_ROW}* | *50.0* | *40.0* | *30.0* | *20.0* | *10.0* |"
    th = thresholds_markdown(table).splitlines()
    assert th[0].endswith("| beta = 0 point |") and "% autonomy" in th[2]
    assert table_csv(table).splitlines()[-1].startswith(RANDOM_ROW)
    json.dumps(table, allow_nan=False)
