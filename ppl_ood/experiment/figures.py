"""The figures of a run folder (the paper's Figs. 3-9), from the stages' files and seed 0's VAE.

- ``curves_<set>.png``: crashes averted against autonomy, every family dashed without and solid
  with the VAE, NLL in grey (Figs. 4 and 6); ``curves_<set>_unfamiliar.png`` and
  ``curves_<set>_other.png`` on the crashes by cause, where the set has unfamiliar objects.
- ``reconstructions.png``: training and test images, each with two sampled reconstructions
  (Figs. 3 and 7).
- ``nll_histogram.png``: the VAE's NLL of the evaluated training-environment and test images
  (Fig. 8).
- ``latent_map.png``: t-SNE of 10 latent samples per image for training images, further
  in-distribution (held-out) images and each test environment's images (Fig. 9).
- ``drives.png``: top-down maps of drives coloured by the predicted TTC std, with the VAE (top)
  and without (bottom) (Fig. 5; only for experiments with ``drive_envs``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ppl_ood.evaluation.curves import Curve
from ppl_ood.experiment.config import TRAIN_SET
from ppl_ood.experiment.layout import NLL_ROW, Row, display_name
from ppl_ood.experiment.run import Run


def read_images(files: list[str], indices: list[int]) -> np.ndarray:
    """uint8 (N, 36, 64, 3) images at (increasing) ``indices`` of the concatenated ``files``."""
    from ppl_ood.workflow import read_rows

    return read_rows(files, sorted(indices))["images"]


def _reconstructions(run: Run, vae) -> np.ndarray:
    """Figs. 3/7 panel: ``recon_images`` training and test images, two samples each."""
    import torch

    from ppl_ood.figures import reconstructions_figure
    from ppl_ood.inference.predictive import images_from_uint8

    k = run.cfg.recon_images
    groups = [(TRAIN_SET, run.eval_indices(TRAIN_SET, 0))]
    groups += [(e, run.eval_indices(e, 0)) for e in run.cfg.test_envs]
    imgs, labels = [], []
    for name, (files, idx) in groups:
        imgs.append(read_images(files, idx[:k]))
        labels += [f"{name} {i + 1}" for i in range(min(k, len(idx)))]
    x = np.concatenate(imgs)  # (N, 36, 64, 3)
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        xt = images_from_uint8(x)
        mu, sd = vae.encode(xt)
        z = mu[:, None] + sd[:, None] * torch.randn(len(x), 2, mu.shape[1])  # (N, 2, D)
        rec = vae.sample_x(z.reshape(-1, mu.shape[1])).clamp(0, 1)  # (2N, 3, 36, 64)
    rec = rec.reshape(len(x), 2, *rec.shape[1:]).permute(0, 1, 3, 4, 2).numpy()
    groups_of = [lb.rsplit(" ", 1)[0] for lb in labels]
    return reconstructions_figure(
        x,
        rec,
        labels,
        groups=groups_of,
        title=f"{run.cfg.name}: images and two VAE reconstructions",
    )


def _latents(run: Run, vae):
    import torch

    from ppl_ood.data.loader import split_indices
    from ppl_ood.figures import latent_map_figure
    from ppl_ood.inference.predictive import images_from_uint8

    c = run.cfg
    files, held_out = run.eval_indices(TRAIN_SET, 0)
    from ppl_ood.data.storage import num_motions

    n = sum(num_motions(Path(f)) for f in files)
    fit_idx, _ = split_indices(n, c.val_fraction, 0)
    rng = np.random.default_rng(c.data_seed)
    groups = {"train (fitted)": (files, np.sort(rng.choice(fit_idx, c.latent_images, False)))}
    groups["in-distribution (held out)"] = (files, held_out[: c.latent_images])
    for e in c.test_envs:
        f, idx = run.eval_indices(e, 0)
        groups[f"OOD: {e}"] = (f, idx[: c.latent_images])
    latents = {}
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        for name, (f, idx) in groups.items():
            mu, sd = vae.encode(images_from_uint8(read_images(f, list(idx))))
            latents[name] = (
                mu[:, None] + sd[:, None] * torch.randn(len(mu), c.latent_samples, mu.shape[1])
            ).numpy()
    title = f"{c.name}: t-SNE of sampled latents"
    where = c.encoder_setting("smc") if "smc" in c.encoders else {"families": ()}
    if where["families"]:
        # The same unfamiliar images, their z drawn by SMC from p(z | x*) instead of from q: the
        # draws of the prediction batches (batch k of seed 0 has seed k), read from the cache.
        from ppl_ood.inference.encoders import get_encoder

        enc = get_encoder("smc", **run.encoder_options(0, "smc"))
        size = where["batch"]
        for e in c.test_envs:
            f, idx = run.eval_indices(e, 0)
            subset = idx[: where["motions"]] if where["motions"] else idx
            n = min(c.latent_images, len(subset))
            zs = []
            for k, start in enumerate(range(0, n, size)):  # whole batches, as predicted
                x = images_from_uint8(read_images(f, subset[start : start + size]))
                zs.append(enc.draw(vae, x, c.samples, seed=k).z)  # (S, b, D)
            z = torch.cat(zs, 1)[: c.latent_samples, :n]  # (latent_samples, n, D)
            latents[f"OOD: {e} (SMC)"] = z.transpose(0, 1).numpy()
        title += " (q draws, and SMC draws of p(z | x*) for the same test images)"
    return latent_map_figure(latents, title=title)


def _teaching(run: Run, vae) -> dict:
    """The rule scatter over every set, and TTC samples and curves of two motions.

    One familiar and one unfamiliar motion; the drive figure's family with the VAE, seed 0.
    """
    import torch

    from ppl_ood.experiment.tasks import read_result
    from ppl_ood.figures import curve_fan_figure, rule_scatter_figure, ttc_histogram_figure
    from ppl_ood.inference.predictive import images_from_uint8, posterior_predictive
    from ppl_ood.models.io import load_family
    from ppl_ood.workflow import read_rows

    c = run.cfg
    fam_name = run.drive_row()
    row = Row(fam_name, "amortized")
    groups = {}
    for eval_set in (TRAIN_SET, *c.test_envs):
        path = run.prediction(0, eval_set, row)
        if path.is_file():
            r = read_result(path)
            groups[eval_set] = (r["ttc_mean"], r["ttc_std"])
    out = {}
    if groups:
        out["rule_scatter"] = rule_scatter_figure(
            groups, title=f"{c.name}: {row.label}, mean vs std of the time to collision"
        )
    fam = load_family(run.checkpoint(0, fam_name))
    picks = {"familiar (train env)": run.eval_indices(TRAIN_SET, 0)}
    picks[f"unfamiliar ({c.test_envs[0]})"] = run.eval_indices(c.test_envs[0], 0)
    samples, fans = {}, {}
    for name, (files, idx) in picks.items():
        r = read_rows(files, idx[:1])
        res = posterior_predictive(
            vae, fam, images_from_uint8(r["images"]), torch.as_tensor(r["actions"]),
            num_samples=c.samples, ttc=c.ttc, seed=0,
        )  # fmt: skip
        samples[name] = res.ttc[:, 0].numpy()
        fans[name] = res.probs[:, 0].numpy()
    out["ttc_histograms"] = ttc_histogram_figure(
        samples, title=f"{c.name}: {row.label}, the S time-to-collision samples of one motion"
    )
    for k, (name, p) in enumerate(fans.items()):
        out[f"curve_fan_{'familiar' if k == 0 else 'unfamiliar'}"] = curve_fan_figure(
            p, title=f"{c.name}, {name}: {len(p)} sampled curves ({row.label})"
        )
    return out


def _drives(run: Run):
    from ppl_ood.experiment.tasks import read_result
    from ppl_ood.figures import Drive, drive_uncertainty_panels

    drives = []
    for which, label in (("vae", "with VAE"), ("none", "without VAE")):
        for env in run.cfg.drive_envs:
            d = read_result(run.drive_file(env))
            drives.append(
                Drive(
                    d["top_down"],
                    tuple(d["extent"]),
                    d["poses"],
                    d[f"ttc_std_{which}"],
                    f"{env}, {run.drive_row()} {label}",
                )
            )
    return drive_uncertainty_panels(
        drives,
        label="std of time to collision (s)",
        title=f"{run.cfg.name}: drives coloured by uncertainty",
    )


def latent_map_file(run: Run) -> str | None:
    """Compute and write ``figures/latent_map.png`` (t-SNE, the report's longest figure).

    A top-level function, so that the report runs it in a worker process while it evaluates
    the run (:class:`ppl_ood.parallel.Background`). Returns the path, or None without a VAE.
    """
    from ppl_ood.figures import save_figure
    from ppl_ood.models.io import load_vae
    from ppl_ood.registry import load_plugins

    load_plugins(list(run.cfg.plugins), "plugins")
    vae_dir = run.checkpoint(0, "vae")
    if not (vae_dir / "meta.json").is_file():
        return None
    fig = _latents(run, load_vae(vae_dir))
    return str(save_figure(fig, run.root / "figures" / "latent_map.png"))


def _training_curves(run: Run) -> dict[str, dict]:
    """``seed_<s>/<model>`` -> the training record of every checkpoint with a learning curve."""
    metas = run.checkpoint_metadata().items()
    return {k: m["record"] for k, m in metas if (m.get("record") or {}).get("val_losses")}


def write_figures(run: Run, sets: dict, latent_map: Any = None) -> dict[str, str]:
    """Write every figure the run's files allow; return figure name -> path.

    ``latent_map``: a :class:`~ppl_ood.parallel.Background` job of :func:`latent_map_file`
    already under way, None to compute the latent map here, or False to leave it out.
    """
    from ppl_ood.experiment.tasks import read_result
    from ppl_ood.figures import (
        curves_figure,
        learning_curves_figure,
        nll_histogram_figure,
        save_figure,
    )
    from ppl_ood.models.io import load_vae

    out_dir = run.root / "figures"
    written: dict[str, str] = {}

    def save(name: str, fig) -> None:
        written[name] = str(save_figure(fig, out_dir / f"{name}.png"))

    names = run.row_map()
    for eval_set, d in sets.items():
        parts = [(eval_set, d, eval_set)]
        for cause, bc in (d.get("by_cause") or {}).items():
            parts.append((f"{eval_set}_{cause}", bc, f"{eval_set}, {cause}-object crashes"))
        for name, part, title in parts:
            curves = {
                display_name(r, names): Curve.from_dict(cds[0])
                for r, cds in part["curves"].items()
            }
            if curves:
                fig = curves_figure(curves, title=f"{run.cfg.name}: {title}")
                save(f"curves_{name}", fig)
                if name == eval_set:  # the footnote's reading, per set (issue 21, item 4)
                    fig = curves_figure(
                        curves, title=f"{run.cfg.name}: {title} (footnote)", x_axis="footnote"
                    )
                    save(f"curves_footnote_{name}", fig)
    records = _training_curves(run)
    if records:
        save(
            "learning_curves",
            learning_curves_figure(records, title=f"{run.cfg.name}: training per checkpoint"),
        )
    nll = {}
    for eval_set in run.cfg.eval_sets:
        path = run.prediction(0, eval_set, NLL_ROW)
        if path.is_file():
            nll[eval_set] = read_result(path)["nll"]
    if nll:
        save(
            "nll_histogram",
            nll_histogram_figure(nll, unit="bits/dim", title=f"{run.cfg.name}: VAE NLL of x*"),
        )
    vae_dir = run.checkpoint(0, "vae")
    if (vae_dir / "meta.json").is_file():
        vae = load_vae(vae_dir)
        save("reconstructions", _reconstructions(run, vae))
        if (run.checkpoint(0, run.drive_row()) / "meta.json").is_file():
            for name, fig in _teaching(run, vae).items():
                save(name, fig)
        if latent_map is not False:
            path = latent_map.result() if latent_map is not None else latent_map_file(run)
            if path is not None:
                written["latent_map"] = path
    if run.cfg.drive_envs and all(run.drive_file(e).is_file() for e in run.cfg.drive_envs):
        save("drives", _drives(run))
    return written
