r"""Two-dimensional embeddings of latent samples for the paper's Fig. 9: exact t-SNE and PCA.

numpy only (sklearn is not a dependency). :func:`embed` is the one entry point; both methods
return the same small record, :class:`Embedding`.

**t-SNE** (van der Maaten and Hinton 2008, the paper's [maaten2008visualizing]), exact and
:math:`O(n^2)` in time and memory (fine for a few thousand points; 2,000 points take about
15 s for 1,000 steps on one core of this machine, 3,000 points peak near 200 MB):

1. Input affinities. For each point a Gaussian bandwidth :math:`\beta_i = 1 / (2\sigma_i^2)` is
   found by bisection so that the conditional distribution
   :math:`p_{j|i} \propto \exp(-\beta_i \lVert x_i - x_j \rVert^2)` has perplexity
   :math:`2^{H(P_i)}` equal to ``perplexity``; then :math:`p_{ij} = (p_{j|i} + p_{i|j}) / 2n`.
2. Output affinities :math:`q_{ij} \propto (1 + \lVert y_i - y_j \rVert^2)^{-1}` (Student-t).
3. Gradient descent on :math:`\mathrm{KL}(P \Vert Q)` with gradient
   :math:`4 \sum_j (p_{ij} - q_{ij})(y_i - y_j)(1 + \lVert y_i - y_j \rVert^2)^{-1}`,
   momentum 0.5 then 0.8, per-parameter adaptive gains (delta-bar-delta, as the reference
   implementation), early exaggeration of P (x12) for the first 250 iterations, and the
   learning rate :math:`\max(n / 12 / 4, 50)` (Belkina et al. 2019, sklearn's ``"auto"``).

The start is the PCA projection scaled to standard deviation 1e-4 (deterministic) or, with
``init="random"``, seeded Gaussian noise of that scale.

**PCA**: centre, SVD, project on the first two right singular vectors; each direction's sign is
fixed so that its largest-magnitude loading is positive (deterministic output).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from ppl_ood.config import choose


class EmbedMethod(str, Enum):
    """How :func:`embed` maps points to two dimensions."""

    TSNE = "tsne"
    """Exact t-SNE (non-linear, keeps neighbourhoods; the paper's Fig. 9)."""

    PCA = "pca"
    """Principal component analysis (linear, fast, distances along the top two directions)."""


@dataclass(frozen=True)
class Embedding:
    """The result of :func:`embed`.

    Attributes:
        points: (n, 2) embedded coordinates.
        method: The :class:`EmbedMethod` value used.
        kl: Final KL(P || Q) of t-SNE (None for PCA).
        n_iter: Gradient steps taken (0 for PCA).
        components: (2, D) principal directions (unit rows) for PCA; None for t-SNE.
        explained_variance: (2,) variance along each direction for PCA; None for t-SNE.
    """

    points: np.ndarray
    method: str
    kl: float | None = None
    n_iter: int = 0
    components: np.ndarray | None = None
    explained_variance: np.ndarray | None = None


def _check_points(x: object, arg: str = "x") -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 2 or a.shape[1] < 1:
        raise ValueError(f"{arg}: expected an (n, D) array with n >= 2, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{arg}: contains NaN or infinite values; drop or fix those rows")
    return a


def pca(x: np.ndarray, n_components: int = 2) -> Embedding:
    """Principal component projection.

    Args:
        x: (n, D) points.
        n_components: Output dimensions (2 for the figures; at most min(n, D)).

    Returns:
        An :class:`Embedding` with ``points`` (n, n_components), ``components``
        (n_components, D) and ``explained_variance`` (n_components,).
    """
    a = _check_points(x)
    k = int(n_components)
    if not 1 <= k <= min(a.shape):
        raise ValueError(f"n_components: {n_components} must lie in [1, {min(a.shape)}]")
    c = a - a.mean(0)  # (n, D)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    comp = vt[:k]  # (k, D)
    big = np.argmax(np.abs(comp), axis=1)
    comp = comp * np.sign(comp[np.arange(k), big])[:, None]
    var = s[:k] ** 2 / max(a.shape[0] - 1, 1)
    return Embedding(c @ comp.T, EmbedMethod.PCA.value, components=comp, explained_variance=var)


def _sq_dists(a: np.ndarray) -> np.ndarray:
    sq = np.einsum("ij,ij->i", a, a)
    d = sq[:, None] + sq[None, :] - 2.0 * (a @ a.T)  # (n, n)
    np.maximum(d, 0.0, out=d)
    np.fill_diagonal(d, 0.0)
    return d


#: Rows per block of the gradient: (block, n) float32 scratch stays in cache.
_BLOCK = 256


def _kl_gradient(y: np.ndarray, pe: np.ndarray, bufs: tuple) -> tuple[np.ndarray, float]:
    r"""Gradient of KL(P || Q) in row blocks, one pass over the (n, n) matrices.

    With :math:`w_{ij} = (1 + \lVert y_i - y_j \rVert^2)^{-1}` and :math:`Z = \sum w`:
    :math:`\partial / \partial y_i = 4 \sum_j (p_{ij} - w_{ij} / Z) w_{ij} (y_i - y_j)`, so the
    two sums :math:`\sum_j p_{ij} w_{ij} (y_i - y_j)` and :math:`\sum_j w_{ij}^2 (y_i - y_j)` are
    accumulated block by block and Z is applied at the end.

    Args:
        y: (n, 2) float32 positions.
        pe: (n, n) float32 (exaggerated) P.
        bufs: Two (_BLOCK, n) float32 scratch arrays.

    Returns:
        ``(grad (n, 2) float64, Z)``.
    """
    n = y.shape[0]
    w, t = bufs
    y0, y1 = np.ascontiguousarray(y[:, 0]), np.ascontiguousarray(y[:, 1])  # (n,) each
    a = np.empty((n, 2))
    b = np.empty((n, 2))
    z = 0.0
    for i0 in range(0, n, _BLOCK):
        i1 = min(i0 + _BLOCK, n)
        wb, tb = w[: i1 - i0], t[: i1 - i0]  # (b, n)
        np.subtract(y0[i0:i1, None], y0[None, :], out=wb)
        wb *= wb
        np.subtract(y1[i0:i1, None], y1[None, :], out=tb)
        tb *= tb
        wb += tb
        wb += 1.0
        np.reciprocal(wb, out=wb)
        wb[np.arange(i1 - i0), np.arange(i0, i1)] = 0.0  # no self-affinity
        z += float(wb.sum(dtype=np.float64))
        for out, fac in ((a, pe[i0:i1]), (b, wb)):
            np.multiply(fac, wb, out=tb)  # p w, then w^2
            # sum_j t_ij (y_i - y_j) = y_i sum_j t_ij - t @ y  (einsum, not BLAS: threaded
            # OpenBLAS gemv was 8x slower on a loaded 2-core machine)
            ty = np.stack([np.einsum("ij,j->i", tb, y0), np.einsum("ij,j->i", tb, y1)], 1)
            out[i0:i1] = tb.sum(1)[:, None] * y[i0:i1] - ty
    return 4.0 * (a - b / z), z


def _kl(p: np.ndarray, y: np.ndarray) -> float:
    r"""KL(P || Q) of positions ``y`` (n, 2) against affinities ``p`` (n, n), in row blocks.

    :math:`\mathrm{KL} = \sum p \log p - \sum p \log w + \log Z` since :math:`\sum p = 1`.
    """
    y = y.astype(np.float64)
    n = y.shape[0]
    z, plogw = 0.0, 0.0
    for i0 in range(0, n, _BLOCK):
        i1 = min(i0 + _BLOCK, n)
        d = np.subtract.outer(y[i0:i1, 0], y[:, 0]) ** 2
        d += np.subtract.outer(y[i0:i1, 1], y[:, 1]) ** 2
        w = 1.0 / (1.0 + d)  # (b, n)
        w[np.arange(i1 - i0), np.arange(i0, i1)] = 0.0
        z += w.sum()
        pb = p[i0:i1].astype(np.float64)
        pos = pb > 0
        plogw += float(np.sum(pb[pos] * np.log(w[pos])))
    pp = p[p > 0].astype(np.float64)
    return float(np.sum(pp * np.log(pp)) - plogw + np.log(z))


def conditional_probabilities(
    x: np.ndarray, perplexity: float, tol: float = 1e-5, max_iter: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    r"""Per-point conditionals :math:`p_{j|i}`, each calibrated to ``perplexity`` by bisection.

    As in sklearn's Barnes-Hut variant, each row only spreads its mass over its
    ``k = min(n - 1, 3 * perplexity + 1)`` nearest neighbours (the rest carry negligible mass
    under a kernel of that perplexity); this makes the calibration :math:`O(n k)` per step.

    Args:
        x: (n, D) points.
        perplexity: Effective number of neighbours, in (1, n - 1).
        tol: Tolerance on each row's entropy (nats).
        max_iter: Bisection steps at most.

    Returns:
        ``(neighbours (n, k) int, probabilities (n, k))``; each row sums to 1 and has entropy
        :math:`\log(\mathrm{perplexity})` nats (within ``tol``).
    """
    d = _sq_dists(x)  # (n, n)
    n = d.shape[0]
    k = int(min(n - 1, 3 * perplexity + 1))
    np.fill_diagonal(d, np.inf)
    nbr = np.argpartition(d, k - 1, axis=1)[:, :k]  # (n, k) nearest neighbours
    dk = np.take_along_axis(d, nbr, 1)  # (n, k)
    # Entropy is invariant to a per-row shift of the distances: shift by the nearest neighbour
    # so that exp() never underflows the whole row.
    dk = dk - dk.min(1, keepdims=True)
    target = np.log(perplexity)
    beta = 1.0 / np.maximum(dk.mean(1), 1e-12)  # (n,)
    lo, hi = np.zeros(n), np.full(n, np.inf)
    for _ in range(max_iter):
        pk = np.exp(-dk * beta[:, None])  # (n, k)
        z = pk.sum(1)
        h = np.log(z) + beta * (dk * pk).sum(1) / z  # (n,) entropy in nats
        err = h - target
        if np.all(np.abs(err) < tol):
            break
        up = err > 0  # too flat: narrow the kernel
        lo = np.where(up, beta, lo)
        hi = np.where(up, hi, beta)
        beta = np.where(np.isinf(hi), beta * 2.0, (lo + hi) / 2.0)
    return nbr, pk / z[:, None]


def joint_probabilities(x: np.ndarray, perplexity: float) -> np.ndarray:
    r"""Symmetric t-SNE input affinities :math:`p_{ij} = (p_{j|i} + p_{i|j}) / 2n`.

    Args:
        x: (n, D) points.
        perplexity: Effective number of neighbours, in (1, n - 1).

    Returns:
        (n, n) float64 matrix P, symmetric, zero diagonal, summing to 1.
    """
    nbr, pk = conditional_probabilities(x, perplexity)  # (n, k) each
    n = nbr.shape[0]
    p = np.zeros((n, n))
    np.put_along_axis(p, nbr, pk, 1)
    return (p + p.T) / (2.0 * n)


def tsne(
    x: np.ndarray,
    perplexity: float = 30.0,
    n_iter: int = 1000,
    seed: int = 0,
    init: str = "pca",
    learning_rate: float | None = None,
    early_exaggeration: float = 12.0,
    exaggeration_iters: int = 250,
) -> Embedding:
    """Exact t-SNE to two dimensions (module docstring for the algorithm).

    Args:
        x: (n, D) points.
        perplexity: Effective number of neighbours; must be below n - 1 (typically 5-50).
        n_iter: Gradient steps (including ``exaggeration_iters``).
        seed: Seed of the random start (used with ``init="random"``).
        init: ``"pca"`` (deterministic) or ``"random"``.
        learning_rate: Step size; None for ``max(n / early_exaggeration / 4, 50)``.
        early_exaggeration: Factor on P during the first ``exaggeration_iters`` steps.
        exaggeration_iters: Steps with exaggeration and momentum 0.5.

    Returns:
        An :class:`Embedding` with ``points`` (n, 2) and the final ``kl``.
    """
    a = _check_points(x)
    n = a.shape[0]
    if not 1.0 < float(perplexity) < n - 1:
        raise ValueError(
            f"perplexity: {perplexity} must lie in (1, n - 1) = (1, {n - 1}) for n = {n} points;"
            " lower it or embed more points"
        )
    if init not in ("pca", "random"):
        raise ValueError(f"init: unknown value {init!r}; valid values are: pca, random")
    if int(n_iter) < 1:
        raise ValueError(f"n_iter: {n_iter} must be >= 1")
    p = joint_probabilities(a, float(perplexity)).astype(np.float32)  # (n, n)
    rng = np.random.default_rng(seed)
    if init == "pca":
        y = pca(a, min(2, a.shape[1])).points
        if y.shape[1] < 2:  # 1-D input: pad with noise
            y = np.c_[y, rng.normal(size=(n, 1))]
        y = y / max(y[:, 0].std(), 1e-12) * 1e-4
    else:
        y = rng.normal(scale=1e-4, size=(n, 2))
    y = y.astype(np.float32)  # (n, 2); float32 halves the memory traffic of the (n, n) steps
    lr = max(n / early_exaggeration / 4.0, 50.0) if learning_rate is None else learning_rate
    update = np.zeros((n, 2))
    gains = np.ones((n, 2))
    bufs = (np.empty((min(_BLOCK, n), n), np.float32), np.empty((min(_BLOCK, n), n), np.float32))
    pe = np.empty((n, n), np.float32)  # exaggerated P of the current phase
    for it in range(int(n_iter)):
        if it == 0 or it == exaggeration_iters:
            exag = early_exaggeration if it < exaggeration_iters else 1.0
            np.multiply(p, np.float32(exag), out=pe)
        momentum = 0.5 if it < exaggeration_iters else 0.8
        grad, _ = _kl_gradient(y, pe, bufs)  # (n, 2)
        same = (grad > 0) == (update > 0)
        gains = np.where(same, gains * 0.8, gains + 0.2)
        np.maximum(gains, 0.01, out=gains)
        update = momentum * update - lr * gains * grad
        y = (y + update).astype(np.float32)
    kl = _kl(p, y)
    y = y.astype(np.float64)
    return Embedding(y - y.mean(0), EmbedMethod.TSNE.value, kl=kl, n_iter=int(n_iter))


def embed(x: np.ndarray, method: EmbedMethod | str = EmbedMethod.TSNE, **options) -> Embedding:
    """Embed points in two dimensions.

    Args:
        x: (n, D) points.
        method: An :class:`EmbedMethod` or its name (``"tsne"``, ``"pca"``).
        **options: Passed to :func:`tsne` (perplexity, n_iter, seed, ...); PCA takes none
            (``seed`` is accepted and ignored, so callers can pass it for either method).

    Returns:
        An :class:`Embedding` with ``points`` (n, 2).
    """
    m = choose(EmbedMethod, method, "method")
    if m is EmbedMethod.PCA:
        options.pop("seed", None)
        if options:
            raise ValueError(f"options: PCA takes no options, got {sorted(options)}")
        return pca(x, 2)
    return tsne(x, **options)
