"""The paper's figures from saved numpy arrays (Figs. 3-9), with matplotlib's Agg canvas.

Each function takes numpy arrays (no torch, pyro or pybullet here) and returns a
:class:`matplotlib.figure.Figure`; :func:`save_figure` writes it as a PNG atomically. Figures are
built on :class:`~matplotlib.figure.Figure` with an Agg canvas attached, never through
``pyplot``: no global state, no backend switch for a caller who chose another one, and no
figure kept alive by a pyplot registry.

=====================================  ==========================================================
function                               paper
=====================================  ==========================================================
:func:`curves_figure`                  Figs. 4 and 6: crashes averted against autonomy
:func:`reconstructions_figure`         Figs. 3 and 7: images with sampled VAE reconstructions
:func:`nll_histogram_figure`           Fig. 8: histograms of the VAE's NLL per split
:func:`latent_map_figure`              Fig. 9: 2-D map of sampled latents and density differences
:func:`drive_uncertainty_figure`       Fig. 5: a drive on the top-down map, coloured by uncertainty
:func:`drive_uncertainty_panels`       Fig. 5 (a) and (b) side by side on one colour scale
=====================================  ==========================================================
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from ppl_ood.atomic import atomic_path
from ppl_ood.config import choose
from ppl_ood.figures.embed import EmbedMethod, embed

#: Dots per inch of saved figures.
DPI = 120

#: Fixed colours of the known families (tab10), so a family keeps its colour across figures.
FAMILY_COLOURS = {
    "deterministic": "#1f77b4",
    "bootstrap": "#ff7f0e",
    "concrete_dropout": "#2ca02c",
    "bbb": "#d62728",
    "mcmc": "#9467bd",
    "deterministic+nll": "#8c564b",
}
_SPARE_COLOURS = ("#e377c2", "#bcbd22", "#17becf", "#9467bd", "#8c564b", "#1f77b4")
NLL_COLOUR = "#7f7f7f"


def _figure(width: float, height: float, layout: str | None = None) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout=layout)
    FigureCanvasAgg(fig)  # per-figure canvas: no pyplot, no global backend
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Write ``fig`` as a PNG atomically (temporary file in the same folder, then rename).

    Args:
        fig: The figure.
        path: Destination (``.png``); parent folders are created.
        dpi: Resolution.

    Returns:
        The path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"path: {str(path)!r} must end in .png (figures are written as PNG)")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return path


def _finite(a: np.ndarray, arg: str) -> None:
    if not np.all(np.isfinite(a)):
        bad = int(np.sum(~np.isfinite(a)))
        raise ValueError(f"{arg}: {bad} NaN or infinite value(s); drop or fix them first")


def _images(x: object, arg: str, lead: int) -> np.ndarray:
    """Check an image array of shape (*lead dims, H, W, 3), uint8 (or floats in [0, 1])."""
    a = np.asarray(x)
    if a.ndim != lead + 3 or a.shape[-1] != 3:
        want = "(N, H, W, 3)" if lead == 1 else "(N, K, H, W, 3)"
        raise ValueError(f"{arg}: expected shape {want} (channels last), got {a.shape}")
    if a.dtype != np.uint8:
        a = a.astype(np.float64)
        _finite(a, arg)
        if a.min() < 0 or a.max() > 1:
            raise ValueError(f"{arg}: float images must lie in [0, 1]; or pass uint8")
    return a


# ----------------------------------------------------------------------------- Figs. 4 and 6
class CurveAxis(str, Enum):
    """What the horizontal axis of :func:`curves_figure` shows."""

    AUTONOMY = "autonomy"
    """Fraction of motions without intervention, 0 to 1 (the design; better is top right)."""

    INTERVENTION = "intervention"
    """Fraction of motions with intervention, 1 - autonomy (the paper's text; top left)."""


_VAE_RE = re.compile(r"[\s+_\-]*\(?\bvae\b\)?", re.IGNORECASE)


def family_key(name: str) -> str:
    """The family a curve's name belongs to, without its VAE marker.

    ``"BBB + VAE"``, ``"bbb_vae"`` and ``"bbb"`` give ``"bbb"``; ``"Concrete Dropout"`` gives
    ``"concrete_dropout"``. Curves of one family share a colour.
    """
    s = _VAE_RE.sub("", name.replace("_", " ")).strip().lower()
    s = re.sub(r"\s*\+\s*", "+", s)
    return re.sub(r"[\s\-]+", "_", s)


def _has_vae(name: str) -> bool:
    return _VAE_RE.search(name.replace("_", " ")) is not None


def curves_figure(
    curves: Mapping[str, object],
    with_vae: Mapping[str, bool] | None = None,
    title: str = "",
    x_axis: CurveAxis | str = CurveAxis.AUTONOMY,
    band: tuple[float, float] | None = (0.5, 0.9),
) -> Figure:
    """Crashes averted against autonomy for every method (the paper's Figs. 4 and 6).

    Every family has its own colour, dashed without the VAE and solid with it; the NLL-only
    baseline (``curve.rule == "nll"`` or a name ``"nll"``) is grey; the random rule (averted =
    1 - autonomy) is a thin dotted diagonal; the autonomy levels of Table I are shaded.

    Args:
        curves: Method name -> :class:`ppl_ood.evaluation.curves.Curve` (anything with ``.autonomy``
            (K,), ``.averted`` (K,) and ``.rule``, or its ``to_dict()``).
        with_vae: Method name -> whether it uses the VAE; None to read it from the name
            (a ``vae`` token: ``"BBB + VAE"``, ``"bbb_vae"``).
        title: Axes title.
        x_axis: :class:`CurveAxis` (``"autonomy"`` or ``"intervention"``).
        band: Autonomy range to shade (fractions), None for none.

    Returns:
        The figure (one axes).
    """
    axis = choose(CurveAxis, x_axis, "x_axis")
    if not isinstance(curves, Mapping) or not curves:
        raise ValueError("curves: pass a non-empty dict of method name -> Curve")
    if with_vae is not None:
        missing = sorted(set(curves) - set(with_vae))
        if missing:
            raise ValueError(f"with_vae: no entry for {missing}; give every curve's name or None")
    fig = _figure(6.0, 4.6)
    ax = fig.add_subplot()
    flip = axis is CurveAxis.INTERVENTION
    if band is not None:
        lo, hi = sorted(band)
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"band: {band} must be two fractions in [0, 1]")
        ax.axvspan(
            1 - hi if flip else lo,
            1 - lo if flip else hi,
            color="0.92",
            zorder=0,
            label=f"Table I: {100 * lo:g}-{100 * hi:g} % autonomy",
        )
    ax.plot([0, 1], [1, 0] if not flip else [0, 1], ":", color="0.6", lw=0.8, label="random")
    spare = iter(_SPARE_COLOURS * 4)
    colours: dict[str, str] = {}
    for name, cv in curves.items():
        d = cv if isinstance(cv, Mapping) else None
        try:
            aut = np.asarray(d["autonomy"] if d else cv.autonomy, dtype=np.float64)
            avt = np.asarray(d["averted"] if d else cv.averted, dtype=np.float64)
            rule = str(d.get("rule", "") if d else getattr(cv, "rule", ""))
        except (AttributeError, KeyError, TypeError):
            raise ValueError(
                f"curves[{name!r}]: expected a Curve (with .autonomy, .averted, .rule) "
                f"or its to_dict(), got {type(cv).__name__}"
            ) from None
        if aut.ndim != 1 or aut.shape != avt.shape or aut.size < 1:
            raise ValueError(
                f"curves[{name!r}]: autonomy {aut.shape} and averted {avt.shape} must be "
                "equal-length 1-D arrays"
            )
        _finite(np.r_[aut, avt], f"curves[{name!r}]")
        vae = _has_vae(name) if with_vae is None else bool(with_vae[name])
        fam = family_key(name)
        if rule == "nll" or fam == "nll":
            colour, style = NLL_COLOUR, "-"
        else:
            if fam not in colours:
                colours[fam] = FAMILY_COLOURS.get(fam) or next(spare)
            colour, style = colours[fam], "-" if vae else "--"
        x = 1.0 - aut if flip else aut
        ax.plot(x, avt, style, color=colour, lw=1.8 if vae else 1.5, label=name)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    if flip:
        ax.set_xlabel("fraction of motions with intervention (1 - autonomy)")
    else:
        ax.set_xlabel("autonomy (fraction of motions without intervention)")
    ax.set_ylabel("fraction of crashes (within 2 s) averted")
    ax.grid(alpha=0.3, lw=0.5)
    ax.legend(fontsize=7, loc="lower left" if not flip else "lower right", ncol=2, framealpha=0.9)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- Figs. 3 and 7
def _default_groups(labels: Sequence[str]) -> list[str]:
    """``"Train 1"`` -> ``"train"``: the label without trailing digits, lower-cased."""
    return [re.sub(r"[\s_\-#]*\d+$", "", str(lb)).strip().lower() for lb in labels]


def reconstructions_figure(
    images: np.ndarray,
    recon: np.ndarray,
    labels: Sequence[str],
    groups: Sequence[str] | None = None,
    title: str = "",
) -> Figure:
    """Images with K sampled VAE reconstructions underneath (the paper's Figs. 3 and 7).

    One column per image, the input on top and its K reconstructions below; consecutive
    columns of different groups (for example train and test) are separated by a gap.

    Args:
        images: (N, H, W, 3) uint8 images (or floats in [0, 1]), e.g. (N, 36, 64, 3).
        recon: (N, K, H, W, 3) sampled reconstructions of each image (``vae.sample_x``).
        labels: N column titles, e.g. ``["Train 1", "Train 2", "Test 1", "Test 2"]``.
        groups: N group names; None to read them from ``labels`` without trailing digits.
        title: Figure title.

    Returns:
        The figure.
    """
    img = _images(images, "images", 1)
    rec = _images(recon, "recon", 2)
    n = img.shape[0]
    if rec.shape[0] != n or rec.shape[2:] != img.shape[1:]:
        raise ValueError(
            f"recon: shape {rec.shape} must be (N, K, H, W, 3) matching images {img.shape}"
        )
    labels = list(labels)
    if len(labels) != n:
        raise ValueError(f"labels: {len(labels)} labels for {n} images; give one per image")
    grp = _default_groups(labels) if groups is None else [str(g) for g in groups]
    if len(grp) != n:
        raise ValueError(f"groups: {len(grp)} groups for {n} images; give one per image")
    k = rec.shape[1]
    cols: list[int | None] = []
    for i in range(n):
        if i and grp[i] != grp[i - 1]:
            cols.append(None)  # spacer between blocks
        cols.append(i)
    h, w = img.shape[1:3]
    cw = 1.3  # inches per image column
    widths = [1.0 if c is not None else 0.25 for c in cols]
    fig = _figure(0.9 + cw * sum(widths), 0.35 + (cw * h / w + 0.12) * (k + 1) + 0.3)
    gs = fig.add_gridspec(k + 1, len(cols), width_ratios=widths, wspace=0.05, hspace=0.08)
    first = True
    for j, c in enumerate(cols):
        if c is None:
            continue
        for r in range(k + 1):
            ax = fig.add_subplot(gs[r, j])
            ax.imshow(img[c] if r == 0 else rec[c, r - 1], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(labels[c], fontsize=8)
            if first:
                ax.set_ylabel("input" if r == 0 else f"recon. {r}", fontsize=8)
            if r == 1:
                for s in ax.spines.values():
                    s.set_visible(True)
        first = False
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.02, top=0.86 if title else 0.9)
    return fig


# ----------------------------------------------------------------------------- Fig. 8
class NLLUnit(str, Enum):
    """Unit of :func:`nll_histogram_figure`'s horizontal axis."""

    NATS = "nats"
    """Nats per image (what ``vae.nll`` returns)."""

    BITS_PER_DIM = "bits/dim"
    """Bits per pixel channel: nats / (dims * ln 2), comparable across image sizes."""


def nll_histogram_figure(
    nll_by_split: Mapping[str, np.ndarray],
    bins: int = 50,
    unit: NLLUnit | str = NLLUnit.NATS,
    dims: int = 36 * 64 * 3,
    title: str = "",
    density: bool = True,
) -> Figure:
    """Overlaid histograms of the VAE's negative log-likelihood per split (the paper's Fig. 8).

    Args:
        nll_by_split: Split name (``"train"``, ``"test"``) -> (n,) NLL in nats per image.
        bins: Number of bins, shared by all splits.
        unit: :class:`NLLUnit` (``"nats"`` or ``"bits/dim"``).
        dims: Dimensions per image for bits/dim (36 * 64 * 3 = 6912).
        title: Axes title.
        density: Normalise each histogram (splits of different sizes stay comparable).

    Returns:
        The figure (one axes).
    """
    u = choose(NLLUnit, unit, "unit")
    if not isinstance(nll_by_split, Mapping) or not nll_by_split:
        raise ValueError("nll_by_split: pass a non-empty dict of split name -> (n,) NLL array")
    if int(bins) < 1:
        raise ValueError(f"bins: {bins} must be >= 1")
    vals = {}
    for name, v in nll_by_split.items():
        a = np.asarray(v, dtype=np.float64)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"nll_by_split[{name!r}]: expected a non-empty (n,) array, {a.shape}")
        _finite(a, f"nll_by_split[{name!r}]")
        vals[name] = a / (dims * np.log(2.0)) if u is NLLUnit.BITS_PER_DIM else a
    allv = np.concatenate(list(vals.values()))
    lo, hi = float(allv.min()), float(allv.max())
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    edges = np.linspace(lo, hi, int(bins) + 1)
    fig = _figure(6.0, 4.0)
    ax = fig.add_subplot()
    for i, (name, a) in enumerate(vals.items()):
        c = f"C{i}"
        ax.hist(a, edges, density=density, color=c, alpha=0.35, label=f"{name} (n={a.size})")
        ax.hist(a, edges, density=density, color=c, histtype="step", lw=1.2)
        ax.axvline(np.median(a), color=c, ls="--", lw=0.9)
    ax.set_xlabel("NLL (nats per image)" if u is NLLUnit.NATS else "NLL (bits per dimension)")
    ax.set_ylabel("density" if density else "count")
    ax.legend(fontsize=8, title="dashed: medians", title_fontsize=7)
    ax.grid(alpha=0.3, lw=0.5)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- Fig. 9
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
        _finite(a, f"latents_by_group[{g!r}]")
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
    fig = _figure(3.0 * ncol + 0.8, 3.1 * nrow + 0.4)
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


# ----------------------------------------------------------------------------- Fig. 5
@dataclass(frozen=True)
class Drive:
    """One drive for :func:`drive_uncertainty_panels`.

    Attributes:
        top_down: (H, W, 3) uint8 plan view (``World.top_down``).
        extent: ``(x0, x1, y0, y1)`` in metres, as ``World.top_down`` returns it.
        trajectory: (T, 2) or (T, 3) poses (x, y[, yaw]) in metres.
        uncertainty: (T,) predicted uncertainty at each pose (e.g. the TTC std).
        title: Panel title.
    """

    top_down: np.ndarray
    extent: tuple[float, float, float, float]
    trajectory: np.ndarray
    uncertainty: np.ndarray
    title: str = ""


def _check_drive(d: Drive, arg: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    img = np.asarray(d.top_down)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{arg}top_down: expected an (H, W, 3) image, got shape {img.shape}")
    ext = np.asarray(d.extent, dtype=np.float64)
    if ext.shape != (4,) or not np.all(np.isfinite(ext)) or ext[1] <= ext[0] or ext[3] <= ext[2]:
        raise ValueError(f"{arg}extent: expected (x0, x1, y0, y1) with x0 < x1, y0 < y1: {ext}")
    tr = np.asarray(d.trajectory, dtype=np.float64)
    if tr.ndim != 2 or tr.shape[1] not in (2, 3) or tr.shape[0] < 2:
        raise ValueError(f"{arg}trajectory: expected (T, 2) or (T, 3) with T >= 2, {tr.shape}")
    _finite(tr, f"{arg}trajectory")
    un = np.asarray(d.uncertainty, dtype=np.float64)
    if un.shape != (tr.shape[0],):
        raise ValueError(
            f"{arg}uncertainty: shape {un.shape} must be (T,) = ({tr.shape[0]},), one value per "
            "trajectory pose"
        )
    _finite(un, f"{arg}uncertainty")
    return img, tr[:, :2], un


def drive_uncertainty_panels(
    drives: Sequence[Drive],
    vmin: float | None = None,
    vmax: float | None = None,
    title: str = "",
    label: str = "predicted uncertainty",
) -> Figure:
    """Drives on top-down maps coloured by predicted uncertainty, one colour scale (Fig. 5).

    Blue is low and red high uncertainty (the paper's colouring); the colour bar's ends read
    "certain" and "uncertain" beside the values. Fig. 5 is two panels, without and with cones.

    Args:
        drives: One :class:`Drive` per panel.
        vmin: Bottom of the colour scale; None for the minimum over all drives.
        vmax: Top of the colour scale; None for the maximum over all drives.
        title: Figure title.
        label: Colour bar label (e.g. ``"std of time to collision (s)"``).

    Returns:
        The figure.
    """
    drives = list(drives)
    if not drives or not all(isinstance(d, Drive) for d in drives):
        raise ValueError("drives: pass a non-empty sequence of Drive records")
    checked = [_check_drive(d, f"drives[{i}].") for i, d in enumerate(drives)]
    allu = np.concatenate([c[2] for c in checked])
    lo = float(allu.min()) if vmin is None else float(vmin)
    hi = float(allu.max()) if vmax is None else float(vmax)
    if hi <= lo:
        hi = lo + 1e-9
    norm = Normalize(lo, hi)
    cmap = mpl.colormaps["coolwarm"]
    ratios = [
        (float(d.extent[1]) - float(d.extent[0])) / (float(d.extent[3]) - float(d.extent[2]))
        for d in drives
    ]
    h = 4.2
    width = sum(min(max(r, 0.4), 3.0) * (h - 0.8) + 0.7 for r in ratios) + 1.0
    fig = _figure(width, h + (0.3 if title else 0.0), layout="constrained")
    axes = fig.subplots(1, len(drives), squeeze=False)[0]
    lc = None
    for ax, d, (img, xy, un) in zip(axes, drives, checked):
        ax.imshow(img, extent=tuple(float(v) for v in d.extent), interpolation="nearest")
        segs = np.stack([xy[:-1], xy[1:]], 1)  # (T - 1, 2, 2)
        lc = LineCollection(segs, cmap=cmap, norm=norm, linewidths=3.0, capstyle="round")
        lc.set_array((un[:-1] + un[1:]) / 2.0)  # each segment: mean of its two ends
        ax.add_collection(lc)
        ax.plot(*xy[0], "o", color="k", ms=5, label="start")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(d.title, fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    cb = fig.colorbar(lc, ax=list(axes), shrink=0.85, pad=0.02)
    cb.set_label(label)
    cb.ax.text(1.0, -0.03, "certain", transform=cb.ax.transAxes, ha="center", va="top", fontsize=8)
    cb.ax.text(
        1.0, 1.03, "uncertain", transform=cb.ax.transAxes, ha="center", va="bottom", fontsize=8
    )
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def drive_uncertainty_figure(
    top_down: np.ndarray,
    extent: tuple[float, float, float, float],
    trajectory: np.ndarray,
    uncertainty: np.ndarray,
    title: str = "",
    vmin: float | None = None,
    vmax: float | None = None,
    label: str = "predicted uncertainty",
) -> Figure:
    """One drive on the top-down map coloured by predicted uncertainty (Fig. 5, one panel).

    Args:
        top_down: (H, W, 3) uint8 plan view (``World.top_down``).
        extent: ``(x0, x1, y0, y1)`` in metres.
        trajectory: (T, 2) or (T, 3) poses (x, y[, yaw]).
        uncertainty: (T,) uncertainty at each pose.
        title: Panel title.
        vmin: Bottom of the colour scale (None: the drive's minimum).
        vmax: Top of the colour scale (None: the drive's maximum).
        label: Colour bar label.

    Returns:
        The figure.
    """
    d = Drive(top_down, extent, trajectory, uncertainty, title)
    _check_drive(d, "")  # errors name this function's arguments rather than drives[0]
    return drive_uncertainty_panels([d], vmin=vmin, vmax=vmax, label=label)
