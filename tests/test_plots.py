"""The figure library (ppl_ood/figures/) and the 2-D embeddings (ppl_ood/figures/embed.py)."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from ppl_ood import figures as plots
from ppl_ood.config import UnknownNameError
from ppl_ood.evaluation.rules import sweep
from ppl_ood.figures.embed import conditional_probabilities, embed, joint_probabilities, pca, tsne

RNG = np.random.default_rng(0)


def png_size(path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", head[16:24])


def check_png(fig, path, min_bytes=5_000):
    """Save, then check the file is a non-empty PNG of the figure's size (+-2 px)."""
    out = plots.save_figure(fig, path)
    assert out == path and path.stat().st_size > min_bytes
    w, h = png_size(path)
    fw, fh = fig.get_size_inches() * plots.DPI
    assert abs(w - fw) <= 2 and abs(h - fh) <= 2, ((w, h), (fw, fh))
    assert [p.name for p in path.parent.iterdir() if p.name.endswith(".tmp")] == []
    return w, h


# ----------------------------------------------------------------------------- curves
@pytest.fixture(scope="module")
def curves():
    rng = np.random.default_rng(1)
    n = 300
    crash = rng.random(n) < 0.3
    collided = np.zeros((n, 16), np.uint8)
    collided[crash, 7:] = 1
    out = {}
    for fam in ("Deterministic", "BBB"):
        for vae in ("", " + VAE"):
            mu = np.where(crash, 1.5, 3.0) + rng.normal(0, 1, n)
            sd = np.abs(rng.normal(0.5, 0.2, n))
            out[fam + vae] = sweep("uncertainty", collided, ttc_mean=mu, ttc_std=sd)
    out["NLL"] = sweep("nll", collided, nll=rng.normal(0, 1, n))
    return out


def test_curves_figure_png(curves, tmp_path):
    w, h = check_png(plots.curves_figure(curves, None, "synthetic"), tmp_path / "c.png")
    assert (w, h) == (720, 552)
    # to_dict() records, the paper's axis and explicit with_vae flags work too
    dicts = {k: c.to_dict() for k, c in curves.items()}
    flags = {k: "VAE" in k for k in curves}
    fig = plots.curves_figure(dicts, flags, x_axis="intervention", band=None)
    check_png(fig, tmp_path / "c2.png")


def test_curves_figure_styles(curves):
    fig = plots.curves_figure(curves)
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    assert lines["BBB"].get_linestyle() == "--" and lines["BBB + VAE"].get_linestyle() == "-"
    assert lines["BBB"].get_color() == lines["BBB + VAE"].get_color() == plots.FAMILY_COLOURS["bbb"]
    assert lines["NLL"].get_color() == plots.NLL_COLOUR
    assert lines["Deterministic"].get_color() != lines["BBB"].get_color()
    np.testing.assert_allclose(lines["BBB"].get_xdata(), curves["BBB"].autonomy)
    assert "autonomy" in fig.axes[0].get_xlabel()
    assert fig.axes[0].get_xlim() == (0.0, 1.0)


def test_curves_figure_marks_beta_zero_and_draws_the_footnote_reading(curves, tmp_path):
    fig = plots.curves_figure(curves)
    lines = fig.axes[0].get_lines()
    dots = [ln for ln in lines if ln.get_marker() == "o"]
    assert len(dots) == len(curves) - 1  # every curve but the NLL's has a beta = 0 point
    assert any(ln.get_label().startswith("beta = 0") for ln in dots)
    bbb = curves["BBB"]
    assert any(np.allclose(ln.get_xdata(), [bbb.neutral[0]]) for ln in dots)
    dicts = {k: c.to_dict() for k, c in curves.items()}
    foot = plots.curves_figure(dicts, x_axis="footnote")
    check_png(foot, tmp_path / "f.png")
    byname = {ln.get_label(): ln for ln in foot.axes[0].get_lines()}
    np.testing.assert_allclose(byname["BBB"].get_xdata(), bbb.footnote_autonomy())
    rnd = byname["random (C / N)"].get_xdata()
    assert np.allclose(rnd, bbb.n_crashes / bbb.n_motions)
    assert "FP / (FP + TP)" in foot.axes[0].get_xlabel()


def test_learning_curves_figure_marks_the_kept_epoch(tmp_path):
    recs = {
        "vae": {"losses": [5.0, 4.0, 3.5], "val_losses": [5.2, 4.1, 4.3], "best_epoch": 1,
                "stopped_early": True},
        "bbb": {"losses": [9e4, 8e4], "val_losses": [10.2, 10.1], "best_epoch": 1},
    }  # fmt: skip
    fig = plots.learning_curves_figure(recs, title="t")
    check_png(fig, tmp_path / "lc.png")
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["vae: kept 2 of 3 (stopped early)", "bbb: kept 2 of 2 (ran to its cap)"]
    kept = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_label() == "kept epoch"]
    assert [tuple(ln.get_ydata()) for ln in kept] == [(4.1,), (10.1,)]
    with pytest.raises(ValueError, match="records"):
        plots.learning_curves_figure({})


def test_family_key():
    assert plots.family_key("BBB + VAE") == plots.family_key("bbb_vae") == "bbb"
    assert plots.family_key("Concrete Dropout + VAE") == "concrete_dropout"
    assert plots.family_key("Deterministic + NLL") == "deterministic+nll"


def test_curves_figure_errors(curves):
    with pytest.raises(ValueError, match=r"with_vae: no entry for \['NLL'\]"):
        plots.curves_figure(curves, {k: False for k in curves if k != "NLL"})
    with pytest.raises(UnknownNameError, match="x_axis: unknown name 'time'"):
        plots.curves_figure(curves, x_axis="time")
    bad = {"a": {"rule": "uncertainty", "autonomy": [0, 0.5, 1], "averted": [1, 0]}}
    with pytest.raises(ValueError, match=r"curves\['a'\]: autonomy \(3,\) and averted \(2,\)"):
        plots.curves_figure(bad)
    with pytest.raises(ValueError, match=r"curves\['a'\]: expected a Curve"):
        plots.curves_figure({"a": 3})
    with pytest.raises(ValueError, match="curves: pass a non-empty dict"):
        plots.curves_figure({})


# ----------------------------------------------------------------------------- reconstructions
def test_reconstructions_figure(tmp_path):
    imgs = RNG.integers(0, 256, (4, 36, 64, 3), dtype=np.uint8)
    rec = RNG.integers(0, 256, (4, 2, 36, 64, 3), dtype=np.uint8)
    fig = plots.reconstructions_figure(imgs, rec, ["Train 1", "Train 2", "Test 1", "Test 2"])
    check_png(fig, tmp_path / "r.png")
    assert len(fig.axes) == 4 * 3  # one column per image, input + 2 reconstructions
    assert fig.axes[0].get_ylabel() == "input"
    # the spacer between the train and the test block: a wider figure than without groups
    flat = plots.reconstructions_figure(imgs, rec, list("abcd"), groups=["g"] * 4)
    assert fig.get_size_inches()[0] > flat.get_size_inches()[0]


def test_reconstructions_figure_errors():
    imgs = np.zeros((2, 36, 64, 3), np.uint8)
    with pytest.raises(ValueError, match=r"recon: shape \(3, 2, 36, 64, 3\) must be"):
        plots.reconstructions_figure(imgs, np.zeros((3, 2, 36, 64, 3), np.uint8), ["a", "b"])
    with pytest.raises(ValueError, match=r"images: expected shape \(N, H, W, 3\)"):
        plots.reconstructions_figure(imgs[..., 0], np.zeros((2, 2, 36, 64, 3), np.uint8), "ab")
    with pytest.raises(ValueError, match="labels: 1 labels for 2 images"):
        plots.reconstructions_figure(imgs, np.zeros((2, 2, 36, 64, 3), np.uint8), ["a"])
    with pytest.raises(ValueError, match=r"recon: float images must lie in \[0, 1\]"):
        plots.reconstructions_figure(imgs, np.full((2, 2, 36, 64, 3), 2.0), ["a", "b"])


# ----------------------------------------------------------------------------- NLL
def test_nll_histogram_figure(tmp_path):
    nll = {"train": RNG.normal(-9000, 300, 500), "test": RNG.normal(-8500, 500, 300)}
    fig = plots.nll_histogram_figure(nll, bins=30)
    check_png(fig, tmp_path / "n.png")
    assert "nats" in fig.axes[0].get_xlabel()
    fig = plots.nll_histogram_figure(nll, unit="bits/dim")
    assert "bits per dimension" in fig.axes[0].get_xlabel()
    lo = fig.axes[0].get_xlim()[0]
    assert -3.0 < lo < -1.5  # -9000 nats / (6912 ln 2) = -1.88 bits/dim


def test_nll_histogram_figure_errors():
    with pytest.raises(ValueError, match=r"nll_by_split\['test'\]: 1 NaN or infinite"):
        plots.nll_histogram_figure({"train": np.ones(5), "test": np.r_[1.0, np.nan]})
    with pytest.raises(ValueError, match=r"nll_by_split\['x'\]: expected a non-empty \(n,\)"):
        plots.nll_histogram_figure({"x": np.ones((2, 2))})
    with pytest.raises(UnknownNameError, match="unit: unknown name 'bits'"):
        plots.nll_histogram_figure({"x": np.ones(3)}, unit="bits")


# ----------------------------------------------------------------------------- latent map
def latents(n_img=30, d=6):
    rng = np.random.default_rng(2)
    return {
        "train": rng.normal(0, 1, (n_img, 10, d)),
        "in-dist.": rng.normal(0, 1, (n_img, 10, d)),
        "OOD": rng.normal(3, 0.5, (n_img, 10, d)),
    }


def test_latent_map_figure_pca(tmp_path):
    fig = plots.latent_map_figure(latents(), "pca", title="latents")
    check_png(fig, tmp_path / "l.png")
    # 3 scatter panels, 2 difference panels, the legend panel, the colour bar
    assert len(fig.axes) == 7
    xl = {ax.get_xlim() for ax in fig.axes[:3]}
    assert len(xl) == 1  # shared axes


def test_latent_map_figure_tsne(tmp_path):
    fig = plots.latent_map_figure(latents(20), "tsne", perplexity=10, n_iter=300, max_points=400)
    check_png(fig, tmp_path / "t.png")
    assert fig.axes[0].get_title() == "train (130 samples)"  # 400 of 600 kept: 13 of 20 images


def test_latent_map_figure_errors():
    lat = latents()
    with pytest.raises(ValueError, match=r"latents_by_group\['OOD'\]: latent size 4 differs"):
        plots.latent_map_figure({**lat, "OOD": np.zeros((3, 10, 4))}, "pca")
    with pytest.raises(ValueError, match=r"latents_by_group\['x'\]: expected \(n, S, D\)"):
        plots.latent_map_figure({"x": np.zeros(5)}, "pca")
    with pytest.raises(ValueError, match="reference: 'val' is not a group"):
        plots.latent_map_figure(lat, "pca", reference="val")
    with pytest.raises(UnknownNameError, match="method: unknown name 'umap'"):
        plots.latent_map_figure(lat, "umap")
    lat["train"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"latents_by_group\['train'\]: 1 NaN"):
        plots.latent_map_figure(lat, "pca")


# ----------------------------------------------------------------------------- drives
def drive(n=40, title="drive"):
    img = np.full((60, 80, 3), 245, np.uint8)
    img[20:30, 30:40] = 60
    t = np.linspace(0, 1, n)
    traj = np.c_[0.5 + 3 * t, 0.5 + 2 * t**2, np.zeros(n)]  # (T, 3)
    return plots.Drive(img, (0.0, 4.0, 0.0, 3.0), traj, t**2, title)


def test_drive_uncertainty_figure(tmp_path):
    d = drive()
    fig = plots.drive_uncertainty_figure(d.top_down, d.extent, d.trajectory[:, :2], d.uncertainty)
    check_png(fig, tmp_path / "d.png")
    fig = plots.drive_uncertainty_panels([drive(title="no cones"), drive(30, "cones")])
    check_png(fig, tmp_path / "d2.png")
    assert [ax.get_title() for ax in fig.axes[:2]] == ["no cones", "cones"]
    texts = [t.get_text() for t in fig.axes[2].texts]  # the colour bar
    assert texts == ["certain", "uncertain"]


def test_drive_uncertainty_errors():
    d = drive()
    u = d.uncertainty.copy()
    u[3] = np.nan
    with pytest.raises(ValueError, match="^uncertainty: 1 NaN or infinite"):
        plots.drive_uncertainty_figure(d.top_down, d.extent, d.trajectory, u)
    with pytest.raises(ValueError, match=r"^uncertainty: shape \(39,\) must be \(T,\) = \(40,\)"):
        plots.drive_uncertainty_figure(d.top_down, d.extent, d.trajectory, d.uncertainty[1:])
    with pytest.raises(ValueError, match=r"^trajectory: expected \(T, 2\) or \(T, 3\)"):
        plots.drive_uncertainty_figure(d.top_down, d.extent, d.trajectory[:, :1], d.uncertainty)
    with pytest.raises(ValueError, match="^extent: expected"):
        plots.drive_uncertainty_figure(d.top_down, (0, 0, 0, 1), d.trajectory, d.uncertainty)
    bad = plots.Drive(d.top_down, d.extent, d.trajectory, u)
    with pytest.raises(ValueError, match=r"drives\[1\]\.uncertainty: 1 NaN"):
        plots.drive_uncertainty_panels([d, bad])


# ----------------------------------------------------------------------------- save_figure
def test_save_figure_atomic(tmp_path):
    fig = plots.nll_histogram_figure({"a": np.arange(10.0)})
    path = tmp_path / "sub" / "x.png"
    plots.save_figure(fig, path)
    first = path.read_bytes()
    plots.save_figure(fig, path)  # overwrite in place
    assert path.read_bytes() == first and sorted(p.name for p in path.parent.iterdir()) == ["x.png"]
    with pytest.raises(ValueError, match=r"path: '.*x\.pdf' must end in \.png"):
        plots.save_figure(fig, tmp_path / "x.pdf")


def test_no_pyplot_no_torch():
    code = (
        "import sys, ppl_ood.figures; "
        "bad = [m for m in ('matplotlib.pyplot', 'torch', 'pyro', 'pybullet') if m in sys.modules];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- embeddings
def test_perplexity_calibration():
    x = np.random.default_rng(3).normal(size=(120, 5))
    nbr, p = conditional_probabilities(x, 15.0)
    assert nbr.shape == (120, 46)
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-12)
    h = -(p * np.log(np.maximum(p, 1e-300))).sum(1)
    np.testing.assert_allclose(np.exp(h), 15.0, rtol=1e-4)
    pj = joint_probabilities(x, 15.0)
    np.testing.assert_allclose(pj, pj.T)
    assert abs(pj.sum() - 1.0) < 1e-12 and np.all(np.diag(pj) == 0)


def test_tsne_separates_two_clusters():
    """Two Gaussian clusters 8 sd apart in 10-D: 1-NN in the embedding is > 95 % accurate."""
    rng = np.random.default_rng(4)
    x = np.r_[rng.normal(0, 1, (80, 10)), rng.normal(0, 1, (80, 10)) + 8 / np.sqrt(10)]
    y = np.r_[np.zeros(80), np.ones(80)]
    e = tsne(x, perplexity=20, n_iter=400, seed=0)
    d = ((e.points[:, None] - e.points[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    assert (y[d.argmin(1)] == y).mean() > 0.95
    assert e.points.shape == (160, 2) and np.isfinite(e.kl) and e.kl > 0
    # seeded: the same seed gives the same map
    a = tsne(x, perplexity=20, n_iter=50, seed=1, init="random").points
    b = tsne(x, perplexity=20, n_iter=50, seed=1, init="random").points
    np.testing.assert_array_equal(a, b)


def test_pca_recovers_direction():
    rng = np.random.default_rng(5)
    u = rng.normal(size=7)
    u /= np.linalg.norm(u)
    x = rng.normal(0, 3, (300, 1)) * u + rng.normal(0, 0.1, (300, 7)) + 5.0
    e = embed(x, "pca", seed=3)
    assert abs(e.components[0] @ u) > 0.999
    assert e.explained_variance[0] > 50 * e.explained_variance[1]
    assert e.components[0, np.argmax(np.abs(e.components[0]))] > 0  # deterministic sign
    np.testing.assert_allclose(e.points.mean(0), 0.0, atol=1e-9)


def test_embed_errors():
    x = np.zeros((10, 3))
    with pytest.raises(ValueError, match=r"perplexity: 30.0 must lie in \(1, n - 1\)"):
        tsne(np.random.default_rng(0).normal(size=(10, 3)))
    with pytest.raises(ValueError, match="x: contains NaN"):
        pca(np.r_[x, [[np.nan, 0, 0]]])
    with pytest.raises(ValueError, match=r"x: expected an \(n, D\) array"):
        embed(np.zeros(5), "pca")
    with pytest.raises(ValueError, match="options: PCA takes no options"):
        embed(x, "pca", perplexity=5)
    with pytest.raises(UnknownNameError, match="method: unknown name 'mds'"):
        embed(x, "mds")


def test_latent_map_small_run_default_perplexity():
    """A quick run with few images: t-SNE's perplexity is lowered to fit the samples."""
    tiny = {"train": np.random.default_rng(6).normal(size=(2, 5, 3)), "OOD": np.ones((1, 5, 3))}
    tiny["OOD"] += np.random.default_rng(7).normal(size=(1, 5, 3))
    fig = plots.latent_map_figure(tiny, "tsne", n_iter=100)
    assert fig.axes[1].get_title() == "OOD (5 samples)"
