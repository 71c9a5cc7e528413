"""Cross-checks of the hand-written t-SNE and PCA (``ppl_ood.figures.embed``) against scikit-learn.

=====================================  ==========================================================
ours                                   reference
=====================================  ==========================================================
``embed(x, "pca").points``             ``sklearn.decomposition.PCA(2).fit_transform``, equal up
                                       to the sign of each column (``PCA_RTOL`` of the data's
                                       scale); ``components`` and ``explained_variance`` against
                                       ``components_`` / ``explained_variance_``
``joint_probabilities``                ``sklearn.manifold._t_sne._joint_probabilities_nn`` on the
                                       same ``3 * perplexity + 1`` nearest neighbours (private
                                       sklearn helper: skipped if it is gone)
``embed(x, "tsne")``                   ``sklearn.manifold.TSNE`` (same perplexity, init, 1,000
                                       steps, fixed ``random_state``; the default
                                       ``"barnes_hut"`` on three blob sets, ``method="exact"`` on
                                       one): trustworthiness (``n_neighbors=10``) of ours >=
                                       sklearn's - ``TRUST_MARGIN`` and both > ``TRUST_MIN``;
                                       10-NN label purity in 2-D of ours >= ``PURITY_MIN``; final
                                       KL within ``KL_FACTOR`` (+ ``KL_ATOL``) of sklearn's
=====================================  ==========================================================

t-SNE embeddings are not comparable point by point (different random streams, float32 vs
float64, Barnes-Hut approximation), so the t-SNE checks compare quality on seeded, well
separated Gaussian blobs. The KL checks also evaluate one objective, KL(P || Q(Y)) with our P
(recomputed here in float64 from :func:`joint_probabilities`), at both our and sklearn's
embeddings, so ours is judged on the objective it optimises.

Every sklearn call runs under ``threadpool_limits(1)``: on a loaded 2-core machine sklearn's
OpenMP Barnes-Hut took 25-40 s per fit with the default thread count and 0.5 s with one thread.
The whole file takes about 7-11 s there (of which ~4 s importing torch, via conftest, and sklearn).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from ppl_ood.figures.embed import Embedding, EmbedMethod, embed, joint_probabilities

pytest.importorskip("sklearn")  # this whole file is a cross-check against scikit-learn
skdec = pytest.importorskip("sklearn.decomposition")
skman = pytest.importorskip("sklearn.manifold")
threadpool_limits = pytest.importorskip("threadpoolctl").threadpool_limits

PCA_RTOL = 1e-8  # PCA: max |ours - sklearn| <= PCA_RTOL * max |sklearn| (per column, up to sign)
# Below the blob sizes (25-50 points): at perplexity 30 a 30-point blob gets a uniform P, any
# embedding that separates the blobs has KL ~ 0, and the KL comparison says nothing.
PERPLEXITY = 15.0
N_ITER = 1000  # ours' default and sklearn's default max_iter
TRUST_K = 10  # n_neighbors of sklearn.manifold.trustworthiness
# Ours may be at most this much less trustworthy than sklearn's TSNE. Measured gaps are <= 0.0035;
# 0.03 would let a crippled run of ours (260 steps, learning rate 1: gaps 0.012-0.032) through.
TRUST_MARGIN = 0.01
TRUST_MIN = 0.9  # both embeddings of the blobs must be at least this trustworthy
PURITY_K = 10  # neighbours of the 2-D k-NN label agreement
PURITY_MIN = 0.95
KL_FACTOR = 1.2  # final KL of ours within this factor of sklearn's (measured: within 2%) ...
KL_ATOL = 0.01  # ... plus this absolute slack (blobs can have KL close to 0)


# ----------------------------------------------------------------------------- PCA

# (seed, N, D, rank): rank None = full rank. Covers D = 2, N < D, rank-deficient data (rank 3
# in 12 dimensions, rank 1 in 6: its second component is arbitrary and its scores are ~0) and
# a large offset (centring).
PCA_CASES = [
    (0, 50, 2, None),
    (1, 100, 10, None),
    (2, 8, 30, None),
    (3, 60, 12, 3),
    (4, 40, 6, 1),
    (5, 200, 50, None),
    (6, 3, 2, None),
]


def _pca_data(seed: int, n: int, d: int, rank: int | None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = min(n, d) if rank is None else rank
    # Distinct, well separated spreads so that the top two directions are unique.
    z = rng.normal(size=(n, r)) * np.geomspace(10.0, 1.0, r)
    basis = np.linalg.qr(rng.normal(size=(d, r)))[0].T  # (r, d) orthonormal rows
    return z @ basis + rng.normal(scale=100.0, size=d)  # offset: the mean must be removed


def _match_signs(ours: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Flip each column of ``ours`` (n, k) to agree in sign with the same column of ``ref``."""
    s = np.sign(np.sum(ours * ref, axis=0))
    s[s == 0] = 1.0
    return ours * s


@pytest.mark.parametrize("seed,n,d,rank", PCA_CASES)
def test_pca_matches_sklearn_up_to_sign(seed, n, d, rank):
    x = _pca_data(seed, n, d, rank)
    ours = embed(x, EmbedMethod.PCA)
    with threadpool_limits(1):
        ref = skdec.PCA(n_components=2)
        y_ref = ref.fit_transform(x)
    assert isinstance(ours, Embedding)
    assert ours.method == "pca" and ours.kl is None and ours.n_iter == 0
    assert ours.points.shape == (n, 2)
    scale = np.abs(y_ref).max()
    np.testing.assert_allclose(
        _match_signs(ours.points, y_ref), y_ref, rtol=0, atol=PCA_RTOL * scale
    )
    # Variance along each direction: no whitening, n - 1 denominator, like sklearn.
    np.testing.assert_allclose(
        ours.explained_variance, ref.explained_variance_, rtol=0, atol=PCA_RTOL * scale**2
    )
    np.testing.assert_allclose(
        ours.points.var(0, ddof=1), ours.explained_variance, rtol=1e-10, atol=PCA_RTOL * scale**2
    )
    # Directions are defined only where the variance is not ~0 (rank 1: only the first).
    defined = ref.explained_variance_ > 1e-12 * ref.explained_variance_[0]
    comp = _match_signs(ours.components.T, ref.components_.T).T
    np.testing.assert_allclose(comp[defined], ref.components_[defined], rtol=0, atol=1e-8)


@pytest.mark.parametrize("seed,n,d,rank", PCA_CASES)
def test_pca_documented_conventions(seed, n, d, rank):
    """Centred projection on unit directions; each direction's largest |loading| is positive."""
    x = _pca_data(seed, n, d, rank)
    ours = embed(x, "pca")
    comp = ours.components
    assert comp.shape == (2, d)
    np.testing.assert_allclose(np.linalg.norm(comp, axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(comp @ comp.T, np.eye(2), rtol=0, atol=1e-10)
    big = np.argmax(np.abs(comp), axis=1)
    assert np.all(comp[np.arange(2), big] > 0)
    scale = np.abs(ours.points).max()
    np.testing.assert_allclose(ours.points.mean(0), 0.0, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(ours.points, (x - x.mean(0)) @ comp.T, rtol=0, atol=1e-10 * scale)
    assert ours.explained_variance[0] >= ours.explained_variance[1] >= 0
    # seed is accepted and ignored; the output is deterministic.
    np.testing.assert_array_equal(embed(x, "pca", seed=7).points, ours.points)


# ----------------------------------------------------------------------------- t-SNE inputs

# name -> (seed, N, D, clusters, init)
BLOBS = {
    "5blobs-20d-pca": (0, 150, 20, 5, "pca"),
    "4blobs-30d-random": (1, 200, 30, 4, "random"),
    "6blobs-12d-random": (3, 150, 12, 6, "random"),
}
# (blob set, sklearn method) pairs: sklearn's default Barnes-Hut on every set (its P is ours,
# see test_joint_probabilities_match_sklearn_nn), its exact t-SNE (ours' gradient) on one set
# only, to stay within the time budget (sklearn's exact t-SNE is the slowest fit here).
SK_PAIRS = [(name, "barnes_hut") for name in BLOBS] + [("5blobs-20d-pca", "exact")]


def _blobs(seed: int, n: int, d: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``k`` unit-variance Gaussian blobs whose centres have spread 8 per coordinate."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(scale=8.0, size=(k, d))
    labels = np.arange(n) % k
    return centres[labels] + rng.normal(size=(n, d)), labels


@functools.cache
def _fits(name: str) -> dict:
    """Our embedding of one blob set (cached: several tests share it)."""
    seed, n, d, k, init = BLOBS[name]
    x, labels = _blobs(seed, n, d, k)
    ours = embed(x, EmbedMethod.TSNE, perplexity=PERPLEXITY, n_iter=N_ITER, seed=seed, init=init)
    return {"x": x, "labels": labels, "ours": ours}


@functools.cache
def _sk_fit(name: str, method: str) -> tuple[np.ndarray, float]:
    """sklearn's TSNE of one blob set: ``(points (n, 2), kl_divergence_)`` (cached)."""
    seed, _, _, _, init = BLOBS[name]
    with threadpool_limits(1):
        ts = skman.TSNE(
            n_components=2,
            perplexity=PERPLEXITY,
            init=init,
            max_iter=N_ITER,
            learning_rate="auto",
            early_exaggeration=12.0,
            method=method,
            random_state=seed,
        )
        return ts.fit_transform(_fits(name)["x"]), float(ts.kl_divergence_)


def _trust(x: np.ndarray, y: np.ndarray) -> float:
    with threadpool_limits(1):
        return float(skman.trustworthiness(x, y, n_neighbors=TRUST_K))


def _purity(y: np.ndarray, labels: np.ndarray, k: int = PURITY_K) -> float:
    """Fraction of each point's ``k`` nearest 2-D neighbours that share its label."""
    d = np.sum((y[:, None, :] - y[None, :, :]) ** 2, axis=-1)
    np.fill_diagonal(d, np.inf)
    nbr = np.argsort(d, axis=1)[:, :k]
    return float(np.mean(labels[nbr] == labels[:, None]))


def _kl_objective(p: np.ndarray, y: np.ndarray) -> float:
    """KL(P || Q) with Student-t Q of positions ``y``, float64, full matrices."""
    d = np.sum((y[:, None, :] - y[None, :, :]) ** 2, axis=-1)
    w = 1.0 / (1.0 + d)
    np.fill_diagonal(w, 0.0)
    q = w / w.sum()
    pos = p > 0
    return float(np.sum(p[pos] * np.log(p[pos] / q[pos])))


# ----------------------------------------------------------------------------- t-SNE tests


def test_joint_probabilities_match_sklearn_nn():
    """Our P equals sklearn's Barnes-Hut P (same 3 * perplexity + 1 neighbours per row)."""
    t_sne = pytest.importorskip("sklearn.manifold._t_sne")
    jp_nn = getattr(t_sne, "_joint_probabilities_nn", None)
    if jp_nn is None:
        pytest.skip("sklearn.manifold._t_sne._joint_probabilities_nn is gone (private API)")
    nbrs = pytest.importorskip("sklearn.neighbors")
    for seed, n, d, perp in [(0, 150, 8, 20.0), (1, 120, 30, 30.0), (2, 60, 3, 5.0)]:
        x = np.random.default_rng(seed).normal(size=(n, d))
        k = int(min(n - 1, 3 * perp + 1))
        with threadpool_limits(1):
            g = nbrs.NearestNeighbors(n_neighbors=k).fit(x).kneighbors_graph(mode="distance")
            g.data **= 2
            ref = jp_nn(g, perp, 0).toarray()
        ours = joint_probabilities(x, perp)
        assert ours.shape == (n, n)
        np.testing.assert_allclose(ours, ours.T, rtol=0, atol=1e-15)
        assert np.all(np.diag(ours) == 0) and abs(ours.sum() - 1.0) < 1e-12
        # sklearn calibrates in float32: agreement to ~1e-5 of the largest entry.
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-4 * ref.max())


@pytest.mark.parametrize("name,method", SK_PAIRS)
def test_tsne_trustworthiness_vs_sklearn(name, method):
    f = _fits(name)
    t_ours = _trust(f["x"], f["ours"].points)
    t_ref = _trust(f["x"], _sk_fit(name, method)[0])
    assert t_ref > TRUST_MIN, f"sklearn {method}: trustworthiness {t_ref:.4f}"
    assert t_ours > TRUST_MIN, f"ours: trustworthiness {t_ours:.4f}"
    assert t_ours >= t_ref - TRUST_MARGIN, (
        f"{name}: ours {t_ours:.4f} < sklearn {method} {t_ref:.4f} - {TRUST_MARGIN}"
    )


@pytest.mark.parametrize("name", list(BLOBS))
def test_tsne_cluster_purity(name):
    f = _fits(name)
    ours = f["ours"]
    assert ours.method == "tsne" and ours.n_iter == N_ITER and ours.points.shape == (len(f["x"]), 2)
    assert np.all(np.isfinite(ours.points))
    np.testing.assert_allclose(ours.points.mean(0), 0.0, atol=1e-9 * np.abs(ours.points).max())
    pur = _purity(ours.points, f["labels"])
    assert pur >= PURITY_MIN, f"{name}: ours {PURITY_K}-NN purity {pur:.4f}"


@pytest.mark.parametrize("name,method", SK_PAIRS)
def test_tsne_kl_vs_sklearn(name, method):
    f = _fits(name)
    ours = f["ours"]
    y_ref, kl_ref = _sk_fit(name, method)
    # The reported kl is KL(P || Q) of the returned points (P is kept in float32 inside).
    p = joint_probabilities(f["x"], PERPLEXITY)
    kl_ours_here = _kl_objective(p, ours.points)
    assert ours.kl == pytest.approx(kl_ours_here, rel=1e-4, abs=1e-6)
    # Within a factor of sklearn's own reported kl_divergence_ (its P differs for "exact").
    assert ours.kl <= KL_FACTOR * kl_ref + KL_ATOL, f"ours {ours.kl:.4f} vs sklearn {kl_ref:.4f}"
    assert kl_ref <= KL_FACTOR * ours.kl + KL_ATOL, f"ours {ours.kl:.4f} vs sklearn {kl_ref:.4f}"
    # Same objective (our P) at both embeddings: ours optimises it at least as well, up to slack.
    kl_ref_here = _kl_objective(p, y_ref)
    assert kl_ours_here <= KL_FACTOR * kl_ref_here + KL_ATOL, (
        f"our objective at ours {kl_ours_here:.4f}, at sklearn's {kl_ref_here:.4f}"
    )


def test_tsne_seed_reproducibility():
    x, _ = _blobs(7, 90, 10, 3)
    opts = {"perplexity": 15.0, "n_iter": 400}
    a = embed(x, "tsne", seed=0, init="random", **opts).points
    b = embed(x, "tsne", seed=0, init="random", **opts).points
    c = embed(x, "tsne", seed=1, init="random", **opts).points
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-2 * np.abs(a).max(), "another seed gave the same embedding"
    # init="pca" is documented deterministic: the seed does not matter.
    p0 = embed(x, "tsne", seed=0, init="pca", **opts).points
    p1 = embed(x, "tsne", seed=1, init="pca", **opts).points
    np.testing.assert_array_equal(p0, p1)
    np.testing.assert_array_equal(p0, embed(x, "tsne", seed=0, init="pca", **opts).points)
