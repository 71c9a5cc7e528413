r"""Write docs/generative.md, the generative-model study, from its study folders.

Section 1 reads each swap study's ``swap.json`` (``scripts/swap_models.py``; sealed) and the
reconstruction figures of its pairings: per experiment, which side of the training length (the
VAE or the predictors) moves what the VAE adds, in tables written by
:func:`ppl_ood.experiment.swap.swap_markdown`, and each VAE's reconstructions. Section 2 reads
each variant study's ``variants.json`` (``scripts/vae_variants.py``; sealed): the variants'
selection columns with the chosen one marked, what the VAE adds per test set, the TTC-std
ratios (:func:`ppl_ood.experiment.variants.variants_markdown`), and the reconstructions.
Figures are copied under the page's folder (``generative/<experiment>/``).

Usage::

    python scripts/generative_page.py runs/swap/textures runs/swap/building \
        --variants runs/variants/textures \
        --ensemble docs/generative/records/textures_ensemble.json --out docs/generative.md
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from ppl_ood.experiment import variants as var
from ppl_ood.experiment.swap import effects, read_study, swap_markdown

INTRO = """\
# The generative model

The method rests on one premise (paper Sec. III-B): for an unfamiliar input x* the analogues
x ~ p(x | z), z ~ q(z | x*) spread, so the predictions spread and a risk-averse rule stops. This
page measures where that holds in this implementation. It is written by
`scripts/generative_page.py` from the study folders named below; rerun the commands to
regenerate it.
"""

SWAP_INTRO = """\
## 1. Which side flips it: the VAE's training or the predictors'?

The `quick` and `converged` presets differ only in epoch caps (VAE 10 against 60, predictors 8
against 40; same motions, seed and settings). Each study pairs every VAE with every set of
predictors, prediction only, through the experiment's own prediction stage and report
(`scripts/swap_models.py`, `ppl_ood/experiment/swap.py`; the runs are `ppl-ood reproduce EXP
--preset quick` and `--preset converged`), on the encoders `none` and
`amortized`; the rows trained on reconstructions are left out (their predictors were trained on
one VAE's reconstructions). The diagonal pairings recompute each run's own predictions (equal to
the run's, by test). A cell is the + VAE row: crashes averted (%) averaged over the autonomy
levels 50-90 %, in brackets the average over the levels it reaches with beta >= 0 (where the
rule is risk-averse), then the AUROC of "crash within 2 s" and the mean TTC std. Each pairing's
full table, with betas, the random rule and intervals, is `table.md` in its folder.
"""


VARIANTS_INTRO = """\
## 2. Which generative model? Variants of the VAE, measured through the experiment

Each variant changes only the `[vae]` table of one finished run (the base run): the pixel
likelihood (discretized logistic with a per-pixel or per-channel scale, Gaussian with a learned
or a fixed per-channel scale, continuous Bernoulli), the KL weight (1, 2, 4), the latent size
(32, 16), decoding by sample or by mean (`scripts/vae_variants.py`,
`ppl_ood/experiment/variants.py`); two more keep the base run's VAE and change how its row
trained on reconstructions is trained: on one frozen sampled reconstruction per image
(`recon-frozen`, the presets' way) or on a fresh one of each minibatch image at every step
(`recon-fresh`). The base run's predictors are copied, never retrained (they
read raw images); each variant's VAE is trained by the run's own training stage (one whose
training settings equal another's, such as `decode = "mean"`, is reused), then the run's own
prediction stage and report on the encoders `none` and `amortized`. The selection rule was fixed
in code before any study ran and reads validation motions of the training environments only:
its columns come first, the chosen variant in bold. Then, per test set and family, what the
VAE adds (+ VAE minus without, points of crashes averted) at the operating points both rows
reach with beta >= 0 and, in brackets, over the whole curve, and the + VAE row's TTC-std ratio
(unfamiliar set / training environments). Each variant's folder holds its full `table.md`.
"""


ENSEMBLE_INTRO = """\
## 3. A generative model with its own uncertainty: an ensemble of VAEs

The predictor's epistemic uncertainty comes from an ensemble or a weight posterior; one VAE has
none, so an image it has never seen still decodes to one confident analogue. The encoder
`ensemble` (`ppl_ood/inference/encoders.py`, `VAEEnsemble` in `models/vae.py`) joins the VAEs
of a run's seeds: in the joint Pyro model each Monte Carlo particle draws a member m uniformly
(the site `member`), then z from member m's encoder and x from its decoder; the particles are
given to the members in turn (S/K each). Members are weighted equally, as in a deep ensemble.
This is not in the paper. A run gains the rows with `--encoders ...,ensemble` on its own folder
(only the new predictions run); `scripts/vae_ensemble.py` writes the record. Each seed's
ensemble row reads that seed's predictors and the same K VAEs (the seed's own first), so the
interval over seeds covers the predictors, not the members. Per set and family: crashes averted
(%, mean over the autonomy levels 50-90 %) without the VAE, with the seed's VAE and with the
ensemble; the ensemble minus the one VAE at the levels both reach with beta >= 0 and over the
whole curve; the AUROC of "crash within 2 s"; the TTC-std ratio (set / training environments).
The members' disagreement says whether familiar images decode alike in every member and
unfamiliar ones do not.
"""


def _ensemble_section(record_file: Path, out: Path) -> list[str]:
    """The part of section 3 of one record: command, tables, figure."""
    from ppl_ood.atomic import read_sealed_json
    from ppl_ood.experiment.vae_ensemble import ensemble_markdown

    record, problem = read_sealed_json(record_file)
    if record is None:
        raise ValueError(f"ensemble: {record_file} {problem}; rerun scripts/vae_ensemble.py")
    m = record["machine"]
    parts = [
        f"### {record['experiment']} ({record['preset']}, seeds {record['seeds']})\n",
        f"`python scripts/vae_ensemble.py --run {record['run']} --out {record_file}` at "
        f"commit {record.get('commit', 'unknown')[:7]} on {m['cpu']} ({m['cpus']} CPUs; torch "
        f"{m['torch']}); the run's other rows were made on "
        f"{(record.get('run_machine') or {}).get('cpu', 'an unrecorded CPU')}.\n",
        "\n".join(ensemble_markdown(record)),
    ]
    if record.get("figure"):
        fig = (record_file.parent / record["figure"]).resolve()
        rel = Path(os.path.relpath(fig, out.parent.resolve())).as_posix()
        parts.append(f"Each member's mean decoding of one draw of its q(z | x*), the same "
                     f"images ({record['experiment']}):\n")
        parts.append(f"![{record['experiment']} ensemble members' reconstructions]({rel})\n")
    return parts


def _variants_section(folder: Path, out: Path) -> list[str]:
    """The part of section 2 of one variant study: command, tables, figures."""
    study = var.read_study(folder)
    m = study["machine"]
    names = ",".join(var.order(study))
    parts = [
        f"`python scripts/vae_variants.py --base {study['base_run']} --out {folder} --seed "
        f"{study['seed']} --variants {names}` at commit {study.get('commit', 'unknown')[:7]} on "
        f"{m['cpu']} ({m['cpus']} CPUs; torch {m['torch']}).\n",
        "\n".join(var.variants_markdown(study)),
    ]
    dest = out.parent / "generative" / study["experiment"] / "variants"
    dest.mkdir(parents=True, exist_ok=True)
    if (folder / "reconstructions.png").is_file():
        shutil.copyfile(folder / "reconstructions.png", dest / "reconstructions.png")
        rel = (dest / "reconstructions.png").relative_to(out.parent).as_posix()
        parts.append(f"Every variant's reconstruction of the same images, one draw each, decoded "
                     f"as the variant decodes ({study['experiment']}):\n")
        parts.append(f"![{study['experiment']} variants' reconstructions]({rel})\n")
    for name in var.order(study):
        r = study["variants"][name]
        if set(r.get("options", {})) & set(var.PREDICTOR_OPTIONS):
            continue  # the base run's VAE: its reconstructions are the default's
        src = folder / r["figure"] if "figure" in r else None
        if src is not None and src.is_file():
            target = dest / f"reconstructions_{r['folder']}.png"
            shutil.copyfile(src, target)
            rel = target.relative_to(out.parent).as_posix()
            parts.append(f"- {name}: [two reconstructions per image]({rel})")
    parts.append("")
    return parts


def _verdict(study: dict) -> list[str]:
    """One line per set: which side moves + VAE's mean crashes averted more (computed)."""
    out = []
    for eval_set in study["sets"]:
        e = effects(study, eval_set)
        side = "VAE" if abs(e["vae"]) > abs(e["predictors"]) else "predictors"
        out.append(
            f"- `{eval_set}`: VAE {study['labels'][0]} -> {study['labels'][-1]} "
            f"{e['vae']:+.1f} points, predictors {e['predictors']:+.1f}: the {side}."
        )
    return out


def build_page(
    folders: list[Path], out: Path, notes: Path | None = None, variants: list[Path] = (),
    ensembles: list[Path] = (),
) -> str:  # fmt: skip
    """Write the page to ``out`` (figures under ``out``'s folder ``generative/``); return it.

    ``folders``: swap studies (section 1); ``variants``: variant studies (section 2);
    ``ensembles``: records of ``scripts/vae_ensemble.py`` (section 3); a section without studies
    is left out. ``notes``: an optional Markdown file (how the runs were made,
    what the numbers show) put after the tables.
    """
    parts = [INTRO] + ([SWAP_INTRO] if folders else [])
    for folder in folders:
        study = read_study(folder)
        m = study["machine"]
        runs = " ".join(f"--run {lab}={study['runs'][lab]}" for lab in study["labels"])
        parts.append(
            f"`python scripts/swap_models.py {runs} --seed {study['seed']} --out {folder}` at "
            f"commit {study.get('commit', 'unknown')[:7]} on {m['cpu']} ({m['cpus']} CPUs; "
            f"torch {m['torch']}"
            + (f", oneDNN {m['onednn']}" if m.get("onednn") else "")
            + ").\n"
        )
        parts.append("\n".join(swap_markdown(study)))
        parts.append("Which side moves + VAE more (mean over families and the other side):\n")
        parts.append("\n".join(_verdict(study)) + "\n")
        dest = out.parent / "generative" / study["experiment"]
        dest.mkdir(parents=True, exist_ok=True)
        for lab in study["labels"]:
            pair = folder / f"vae-{lab}+predictors-{lab}" / "figures" / "reconstructions.png"
            if pair.is_file():
                name = f"reconstructions_vae_{lab}.png"
                shutil.copyfile(pair, dest / name)
                rel = (dest / name).relative_to(out.parent).as_posix()
                parts.append(f"The {lab} VAE's reconstructions ({study['experiment']}):\n")
                parts.append(f"![{study['experiment']} {lab} VAE reconstructions]({rel})\n")
    if variants:
        parts.append(VARIANTS_INTRO)
    for folder in variants:
        parts += _variants_section(Path(folder), out)
    if ensembles:
        parts.append(ENSEMBLE_INTRO)
    for record in ensembles:
        parts += _ensemble_section(Path(record), out)
    if notes is not None:
        parts.append(notes.read_text())
    page = "\n".join(parts)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page)
    return page


def main(argv: list[str] | None = None) -> int:
    """The command line (``--help``); returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", type=Path, nargs="*", help="swap study folders (swap.json)")
    ap.add_argument("--out", type=Path, default=Path("docs/generative.md"), help="the page")
    ap.add_argument("--variants", type=Path, action="append", default=[],
                    help="a variant study folder (variants.json; repeatable): section 2")
    ap.add_argument("--ensemble", type=Path, action="append", default=[],
                    help="a record of scripts/vae_ensemble.py (repeatable): section 3")
    ap.add_argument("--notes", type=Path, default=None, help="Markdown to include (optional)")
    ap.add_argument("--tiny", action="store_true",
                    help="tiny studies first (scripts/swap_models.py --tiny, then "
                    "scripts/vae_variants.py on its longer run; the smoke test)")
    args = ap.parse_args(argv)
    if args.tiny:
        import subprocess

        study = args.out.parent / "tiny-study"
        subprocess.run(
            [sys.executable, str(Path(__file__).with_name("swap_models.py")), "--tiny",
             "--no-progress", "--workers", "1", "--out", str(study)],
            check=True, capture_output=True,
        )  # fmt: skip
        args.folders.append(study)
        variants = args.out.parent / "tiny-variants"
        subprocess.run(
            [sys.executable, str(Path(__file__).with_name("vae_variants.py")), "--base",
             str(study / "tiny" / "long"), "--variants", "default,decode-mean", "--no-progress",
             "--workers", "1", "--out", str(variants)],
            check=True, capture_output=True,
        )  # fmt: skip
        args.variants.append(variants)
    if not args.folders and not args.variants and not args.ensemble:
        ap.error("pass swap study folders (scripts/swap_models.py), --variants STUDY "
                 "(scripts/vae_variants.py), --ensemble RECORD (scripts/vae_ensemble.py), "
                 "or --tiny")
    try:
        build_page(args.folders, args.out, args.notes, args.variants, args.ensemble)
    except ValueError as err:
        print(f"generative_page.py: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
