"""Fig. 9: a 2-D map of sampled latents per group and the differences of their densities."""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from ppl_ood.config import choose
from ppl_ood.figures.common import check_finite, new_figure
from ppl_ood.figures.embed import EmbedMethod, embed


def latent_map_figure(
    latents_by_group: Mapping[str, np.ndarray],
    method: EmbedMethod | str = EmbedMethod.TSNE,
    reference: str | None = None,
    max_points: int = 3000,
    bins: int | None = None,
    seed: int = 0,
    title: str = "",
    **embed_options,
) -> Figure:
    """2-D map of sampled latents per group, and density differences (the paper's Fig. 9).

    All samples of all groups are embedded jointly (the embedding does not know the groups,
    as in the paper); row 1 shows each group's points on shared axes (Fig. 9a); row 2 the
    difference of each group's 2-D histogram (probabilities per cell) from the reference
    group's (Fig. 9b: red = more of the group, blue = more of the reference, white = alike,
    black = no samples in either).

    Args:
        latents_by_group: Group name (e.g. ``"train"``, ``"in-distribution"``, ``"OOD"``) ->
            (n, S, D) latent samples, S per image (10 in the paper), or (n, D).
        method: :class:`~ppl_ood.figures.embed.EmbedMethod` (``"tsne"`` or ``"pca"``).
        reference: The group the differences are taken against; None for the first.
        max_points: At most this many samples are embedded in all (t-SNE is O(n^2)); each
            group is subsampled in proportion, whole images first (seeded).
        bins: 2-D histogram cells per side for the difference panels; None for
            ``clip(sqrt(samples) / 2, 10, 50)``.
        seed: Seed of the subsampling and of the embedding.
        title: Figure title.
        **embed_options: Passed to :func:`ppl_ood.figures.embed.embed` (e.g. ``perplexity``,
            ``n_iter``); t-SNE's perplexity defaults to ``min(30, (samples - 2) / 3)`` so
            that small runs work.

    Returns:
        The figure.
    """
    m = choose(EmbedMethod, method, "method")
    if not isinstance(latents_by_group, Mapping) or not latents_by_group:
        raise ValueError("latents_by_group: pass a non-empty dict of group -> (n, S, D) samples")
    names = list(latents_by_group)
    ref = names[0] if reference is None else reference
    if ref not in latents_by_group:
        raise ValueError(f"reference: {ref!r} is not a group; groups are {names}")
    rng = np.random.default_rng(seed)
    arrays, dim = {}, None
    for g in names:
        a = np.asarray(latents_by_group[g], dtype=np.float64)
        if a.ndim == 2:
            a = a[:, None, :]
        if a.ndim != 3 or a.shape[0] == 0 or a.shape[2] == 0:
            raise ValueError(
                f"latents_by_group[{g!r}]: expected (n, S, D) samples, got shape {a.shape}"
            )
        if dim is not None and a.shape[2] != dim:
            raise ValueError(
                f"latents_by_group[{g!r}]: latent size {a.shape[2]} differs from {dim}; "
                "all groups must come from one VAE"
            )
        dim = a.shape[2]
        check_finite(a, f"latents_by_group[{g!r}]")
        arrays[g] = a
    total = sum(a.shape[0] * a.shape[1] for a in arrays.values())
    keep = min(1.0, max_points / total)
    pts, owner = [], []
    for gi, g in enumerate(names):
        a = arrays[g]
        n_img = max(1, int(round(a.shape[0] * keep)))
        idx = np.sort(rng.permutation(a.shape[0])[:n_img])
        flat = a[idx].reshape(-1, dim)  # (n_img * S, D)
        pts.append(flat)
        owner.append(np.full(flat.shape[0], gi))
    x = np.concatenate(pts)  # (M, D)
    owner = np.concatenate(owner)  # (M,)
    if m is EmbedMethod.TSNE and "perplexity" not in embed_options:
        embed_options["perplexity"] = min(30.0, max(2.0, (x.shape[0] - 2) / 3.0))
    emb = embed(x, m, seed=seed, **embed_options).points  # (M, 2)
    pad = 0.03 * (emb.max(0) - emb.min(0)) + 1e-9
    lo, hi = emb.min(0) - pad, emb.max(0) + pad  # (2,) each: shared axes of every panel
    others = [g for g in names if g != ref]
    ncol = len(names)
    nrow = 2 if others else 1
    fig = new_figure(3.0 * ncol + 0.8, 3.1 * nrow + 0.4)
    gs = fig.add_gridspec(nrow, ncol + 1, width_ratios=[1.0] * ncol + [0.06], wspace=0.08)
    nb = int(np.clip(np.sqrt(emb.shape[0]) / 2, 10, 50)) if bins is None else int(bins)
    ex, ey = np.linspace(lo[0], hi[0], nb + 1), np.linspace(lo[1], hi[1], nb + 1)

    def hist(gi: int) -> np.ndarray:
        h, _, _ = np.histogram2d(emb[owner == gi, 0], emb[owner == gi, 1], [ex, ey])
        return h / max(h.sum(), 1.0)  # (nb, nb) probability per cell

    label = "t-SNE" if m is EmbedMethod.TSNE else "PC"
    for gi, g in enumerate(names):
        ax = fig.add_subplot(gs[0, gi])
        e = emb[owner == gi]
        ax.scatter(e[:, 0], e[:, 1], s=2, alpha=0.35, color=f"C{gi}", linewidths=0)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_title(f"{g} ({e.shape[0]} samples)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel(f"{label} 1", fontsize=8)
        if gi == 0:
            ax.set_ylabel(f"{label} 2", fontsize=8)
    if others:
        ri = names.index(ref)
        href = hist(ri)
        hs = {g: hist(names.index(g)) for g in others}
        vmax = max(float(np.abs(h - href).max()) for h in hs.values()) or 1.0
        cmap = mpl.colormaps["bwr"].with_extremes(bad="black")  # black: no samples
        im = None
        for g in others:
            ax = fig.add_subplot(gs[1, names.index(g)])
            d = np.ma.masked_where((href == 0) & (hs[g] == 0), hs[g] - href)  # (nb, nb)
            im = ax.imshow(
                d.T,
                origin="lower",
                extent=(lo[0], hi[0], lo[1], hi[1]),
                aspect="auto",
                cmap=cmap,
                vmin=-vmax,
                vmax=vmax,
                interpolation="nearest",
            )
            ax.set_title(f"{g} minus {ref}", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
        note = fig.add_subplot(gs[1, ri])
        note.axis("off")
        note.text(
            0.5,
            0.5,
            f"{nb} x {nb} cells: probability per cell,\ngroup minus {ref}\n\n"
            f"red: more of the group\nblue: more of {ref}\nwhite: alike\nblack: no samples",
            ha="center",
            va="center",
            fontsize=8,
        )
        fig.colorbar(im, cax=fig.add_subplot(gs[1, ncol]), label="probability difference")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig

