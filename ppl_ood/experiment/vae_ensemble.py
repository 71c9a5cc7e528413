"""A generative model with its own uncertainty: the ensemble-of-VAEs rows of a finished run.

A run of ``ppl-ood reproduce`` with the encoder ``ensemble`` among its encoders (two seeds or
more) holds three rows per family: without the VAE (``none``), with the seed's VAE
(``amortized``: the paper's method) and with the ensemble of the run's VAEs (``ensemble``: the
seed's VAE and those of the other seeds, a member per particle,
:class:`~ppl_ood.models.vae.VAEEnsemble`). Each seed's ensemble row reads that seed's
predictors; the members are the same K VAEs for every seed (the seed's own first), so the
interval over seeds covers the predictors' training, not the choice of members.

:func:`ensemble_record` reads the run's report (``metrics.json``) and the VAEs and returns a
small record: per set and family the three rows' summaries
(:func:`~ppl_ood.experiment.swap.row_summary`: crashes averted, over all levels and over the
beta >= 0 levels; AUROC of "crash within 2 s"; mean TTC std), what each VAE row adds over the
predictor alone and what the ensemble adds over the one VAE
(:func:`~ppl_ood.experiment.variants.vae_gain`), the TTC-std ratio (the set's mean TTC std over
that on ``train``), the same rows on the crashes that unfamiliar objects cause (where the set
has them), and the members' **disagreement**: the standard deviation across members of their
mean decodings of the encoder means, in 8-bit levels, averaged over pixels and the set's first
:data:`DISAGREEMENT_MOTIONS` evaluated motions, and its ratio to that on ``train``: whether
familiar images decode alike in every member and unfamiliar ones do not.
:func:`members_figure` draws each member's mean decoding of the figure images of the variant
study (training, dark ceiling, walls and floor, near a cone); :func:`ensemble_markdown` writes
the tables of ``docs/generative.md``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ppl_ood.experiment.layout import Row

#: The encoder of the ensemble rows.
ENCODER = "ensemble"
#: Evaluated motions per set (seed 0's, in order) of the members' disagreement.
DISAGREEMENT_MOTIONS = 200
#: The rows of a family compared: label in the record -> encoder.
ROWS = {"none": "none", "vae": "amortized", "ensemble": ENCODER}


def _rows(metrics_set: dict, fam: str, train_std: dict[str, float] | None) -> dict:
    """The three rows of a family on a set; ``train_std`` None: a table by cause (no scores)."""
    from ppl_ood.experiment.swap import curve_summary, row_summary
    from ppl_ood.experiment.variants import vae_gain

    m = {"sets": {"s": metrics_set}}
    if train_std is None:
        rows = {name: curve_summary(metrics_set, Row(fam, enc)) for name, enc in ROWS.items()}
    else:
        rows = {name: row_summary(m, "s", Row(fam, enc)) for name, enc in ROWS.items()}
    out: dict[str, Any] = {"rows": rows}
    out["gain_vae"] = vae_gain(rows["vae"], rows["none"])
    out["gain_ensemble"] = vae_gain(rows["ensemble"], rows["none"])
    out["ensemble_minus_vae"] = vae_gain(rows["ensemble"], rows["vae"])
    if train_std is not None:
        out["ttc_std_ratio"] = {
            name: (rows[name]["ttc_std_mean"] / train_std[name] if train_std[name] > 0 else None)
            for name in ("vae", "ensemble")
        }
    return out


def set_summaries(metrics: dict, families: list[str]) -> dict:
    """Per set and family the three rows (and per cause where the set has unfamiliar objects).

    Raises:
        ValueError: If the report has no ``ensemble`` rows (the run was made without it).
    """
    from ppl_ood.experiment.config import TRAIN_SET
    from ppl_ood.experiment.swap import row_summary

    sets = metrics["sets"]
    train = sets[TRAIN_SET]
    labels = {r["method"] for r in train["table"]["rows"]}
    missing = [Row(f, ENCODER).label for f in families if Row(f, ENCODER).label not in labels]
    if missing:
        raise ValueError(
            f"run: its report has no rows {missing}; extend the run with the encoder "
            f"'{ENCODER}' (`ppl-ood reproduce ... --seeds N --encoders none,amortized,{ENCODER}` "
            "on the same --out, N >= 2)"
        )
    ref = {fam: {k: row_summary({"sets": {"t": train}}, "t", Row(fam, enc))["ttc_std_mean"]
                 for k, enc in ROWS.items() if k != "none"}
           for fam in families}  # fmt: skip
    out: dict[str, dict] = {}
    for name, s in sets.items():
        out[name] = {"families": {fam: _rows(s, fam, ref[fam]) for fam in families}}
        unf = (s.get("by_cause") or {}).get("unfamiliar")
        if unf is not None:
            out[name]["unfamiliar"] = {
                "crashes_2s": unf["crashes_2s"],
                "objects": s.get("unfamiliar_objects"),
                "families": {fam: _rows(unf, fam, None) for fam in families},
            }
    return out


def disagreement(run, vaes: list, seed: int = 0, motions: int = DISAGREEMENT_MOTIONS) -> dict:
    """Per evaluated set, the members' disagreement on its first ``motions`` motions.

    Each member encodes an image to its mean and decodes that mean; the disagreement of the
    image is the standard deviation across members of the decoded pixels (population), in
    8-bit levels, averaged over the pixels. Returns ``{set: {"levels": mean over images,
    "ratio": over the same on train}}``.
    """
    import torch

    from ppl_ood.experiment.config import TRAIN_SET
    from ppl_ood.experiment.figures import read_images
    from ppl_ood.inference.predictive import images_from_uint8

    out = {}
    with torch.no_grad():
        for eval_set in run.cfg.eval_sets:
            files, idx = run.eval_indices(eval_set, seed)
            x = images_from_uint8(read_images(files, idx[:motions]))
            dec = torch.stack([v.decode_mean(v.encode(x)[0]) for v in vaes])  # (K, N, 3, H, W)
            per_image = dec.std(0, correction=0).mean((1, 2, 3)) * 255.0  # (N,)
            out[eval_set] = {"levels": float(per_image.mean()), "images": int(len(x))}
    ref = out[TRAIN_SET]["levels"]
    for v in out.values():
        v["ratio"] = v["levels"] / ref if ref > 0 else None
    return out


def members_figure(run, vaes: list, labels: list[str], seed: int, path: Path) -> Path:
    """Each member's mean decoding of one draw of its q(z | x*), of the figure images.

    The mean decoding (not a sampled one) shows where the members disagree about the scene;
    a sampled decoding adds each member's per-pixel noise on top (the variant study's
    figures show those).
    """
    from ppl_ood.experiment.figures import read_images
    from ppl_ood.experiment.variants import decoded_images, figure_images
    from ppl_ood.figures.common import save_figure
    from ppl_ood.figures.vae_settings import settings_reconstructions_figure
    from ppl_ood.inference.predictive import images_from_uint8

    shown = figure_images(run, seed)
    x = np.concatenate([read_images(files, [i]) for _, files, i in shown])  # (N, 36, 64, 3)
    names = [lab for lab, _, _ in shown]
    xt = images_from_uint8(x)
    rows = {lab: decoded_images(v, xt, "mean", 1, seed)[:, 0] for lab, v in zip(labels, vaes)}
    fig = settings_reconstructions_figure(x, rows, names, groups=names)
    return Path(save_figure(fig, path))


def ensemble_record(run_root: Path, figure: Path | None = None) -> dict:
    """The record of a run's ensemble rows (see the module docstring), JSON-able.

    Args:
        run_root: A finished run folder with the ``ensemble`` encoder and two seeds or more.
        figure: Where to draw the members' reconstructions (None: no figure).

    Raises:
        ValueError: If the folder is not such a run.
    """
    from ppl_ood.checkpoint import checkpoint_sha256, package_versions
    from ppl_ood.data.identity import git_commit
    from ppl_ood.experiment.run import Run
    from ppl_ood.experiment.swap import run_layout, stored_config
    from ppl_ood.inference.precision import machine_record
    from ppl_ood.models.io import load_vae

    layout, conf = run_layout(Path(run_root))
    seeds = list(conf.get("seeds", []))
    exp = conf["experiment"]
    if ENCODER not in exp.get("encoders", []) or len(seeds) < 2:
        raise ValueError(
            f"run: {run_root} was not run with the encoder '{ENCODER}' on two seeds or more "
            f"(its encoders: {exp.get('encoders')}, finished seeds: {seeds})"
        )
    try:
        metrics = json.loads((layout.root / "metrics.json").read_text())
    except (OSError, ValueError):
        raise ValueError(
            f"run: {run_root} has no readable metrics.json; rerun its report (`ppl-ood "
            "reproduce ... --report-only` on the same --out)"
        ) from None
    cfg = stored_config(exp)
    run = Run(cfg, layout.root, seeds=len(seeds))
    vaes = [load_vae(run.checkpoint(s, "vae")) for s in seeds]
    labels = [f"member {k} (seed {s})" for k, s in enumerate(seeds)]
    record = {
        "experiment": cfg.name,
        "preset": exp.get("preset"),
        "run": layout.root.name,
        "seeds": seeds,
        "families": list(cfg.families),
        "members": [{"seed": s, "vae_sha256": checkpoint_sha256(run.checkpoint(s, "vae"))}
                    for s in seeds],  # fmt: skip
        "levels": list(metrics["sets"]["train"]["table"]["levels"]),
        "sets": set_summaries(metrics, list(cfg.families)),
        "disagreement": disagreement(run, vaes, seeds[0]),
        "commit": git_commit(),
        "machine": machine_record(),
        "run_machine": conf.get("machine"),
        "versions": package_versions(),
    }
    if figure is not None:
        record["figure"] = str(members_figure(run, vaes, labels, seeds[0], Path(figure)))
    return record


# ----------------------------------------------------------------------------- markdown
def _f(v: float | None, digits: int = 1, signed: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{v:+.{digits}f}" if signed else f"{v:.{digits}f}"


def ensemble_markdown(record: dict, sets: list[str] | None = None) -> list[str]:
    """The tables of one record: per set, the families' three rows and the disagreement."""
    from ppl_ood.experiment.layout import DISPLAY

    lines = []
    order = sets or [s for s in record["sets"] if s != "train"] + ["train"]
    dis = record["disagreement"]
    lines += [
        f"Members' disagreement ({record['experiment']}, the std across the {len(record['seeds'])} "
        "members of their mean decodings, 8-bit levels; first "
        f"{next(iter(dis.values()))['images']} evaluated motions of each set):",
        "",
        "| set | disagreement | ratio to train |",
        "|---|---|---|",
    ]
    lines += [f"| {s} | {_f(dis[s]['levels'], 2)} | {_f(dis[s]['ratio'], 2)} |"
              for s in order if s in dis]  # fmt: skip
    lines.append("")
    head = ("| family | averted: none / VAE / ensemble (mean, all levels) | levels at beta >= 0: "
            "none / VAE / ensemble | ensemble - VAE (beta >= 0; all) | AUROC 2 s: none / VAE / "
            "ensemble | TTC std ratio: VAE / ensemble |")  # fmt: skip
    n = len(record["levels"])
    for s in order:
        entry = record["sets"][s]
        lines += [f"**{s}**", "", head, "|---|---|---|---|---|---|"]
        for fam, e in entry["families"].items():
            r = e["rows"]
            ratio = e.get("ttc_std_ratio") or {}
            averse = " / ".join(f"{sum(r[k]['beta_nonneg'])}/{n}"
                                 for k in ("none", "vae", "ensemble"))
            lines.append(
                f"| {DISPLAY.get(fam, fam)} | {_f(r['none']['mean_averted'])} / "
                f"{_f(r['vae']['mean_averted'])} / {_f(r['ensemble']['mean_averted'])} | "
                f"{averse} | "
                f"{_f(e['ensemble_minus_vae']['beta_nonneg'], signed=True)}; "
                f"{_f(e['ensemble_minus_vae']['all'], signed=True)} | "
                f"{_f(r['none']['auroc_2s'], 3)} / {_f(r['vae']['auroc_2s'], 3)} / "
                f"{_f(r['ensemble']['auroc_2s'], 3)} | {_f(ratio.get('vae'), 2)} / "
                f"{_f(ratio.get('ensemble'), 2)} |"
            )
        unf = entry.get("unfamiliar")
        if unf is not None:
            lines += ["", f"On the {unf['crashes_2s']} crashes within 2 s that unfamiliar "
                      "objects cause (crashes averted, mean over the levels):", "",
                      "| family | none | + VAE | + VAE ensemble | ensemble - VAE |",
                      "|---|---|---|---|---|"]  # fmt: skip
            for fam, e in unf["families"].items():
                r = e["rows"]
                lines.append(
                    f"| {DISPLAY.get(fam, fam)} | {_f(r['none']['mean_averted'])} | "
                    f"{_f(r['vae']['mean_averted'])} | {_f(r['ensemble']['mean_averted'])} | "
                    f"{_f(e['ensemble_minus_vae']['all'], signed=True)} |"
                )
        lines.append("")
    return lines


__all__ = [
    "DISAGREEMENT_MOTIONS",
    "ENCODER",
    "disagreement",
    "ensemble_markdown",
    "ensemble_record",
    "members_figure",
    "set_summaries",
]
