"""The report of a run folder: ``metrics.json``, ``metrics.csv``, ``table.md`` and the figures.

:func:`write_report` evaluates the run (:func:`~ppl_ood.experiment.evaluate.evaluate_run`) and
writes the outputs; it reads only the files the stages wrote, so it can be rerun on any finished
or partial run.
"""

from __future__ import annotations

import csv
import io
import json
import time

from ppl_ood.evaluation.curves import AUTONOMY_LEVELS, Curve
from ppl_ood.evaluation.tables import table_markdown, thresholds_markdown
from ppl_ood.experiment.config import TRAIN_SET
from ppl_ood.experiment.evaluate import N_BOOT_MOTIONS, covers, evaluate_run
from ppl_ood.experiment.layout import Row, display_name
from ppl_ood.experiment.run import Run


def _csv(sets: dict, seeds: list[int], names: dict[str, Row]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    lv = [f"averted@{100 * v:g}%" for v in AUTONOMY_LEVELS]
    keys = ["auroc_2s", "aupr_2s", "brier_mean", "ece_mean", "ttc_std_mean", "n_motions"]
    w.writerow(["set", "method", "seed", *lv, *keys])
    for eval_set, d in sets.items():
        for row, cds in d["curves"].items():
            for s, cd in enumerate(cds):
                cv = Curve.from_dict(cd)
                vals = cv.averted_at() * 100 if covers([cv]) else [float("nan")] * len(lv)
                sc = (d["scores"].get(row) or [{}] * len(cds))[s]
                w.writerow(
                    [
                        eval_set,
                        display_name(row, names),
                        seeds[s],
                        *[f"{v:.4f}" for v in vals],
                        *[sc.get(k, "") for k in keys],
                    ]
                )
    return buf.getvalue()


#: What the marks and the thresholds tables of table.md mean.
BETA_LEGEND = (
    "The rule `mu - beta * sigma < 2 s` is risk-averse only at beta >= 0; at beta < 0 more "
    "spread makes the car drive on. A cell marked † is reached with beta < 0 in every seed, ‡ in "
    "some (for Deterministic, beta_mu of `mu - beta_mu < 2 s`; for Deterministic + NLL, its "
    "beta_mu). Under each table, the thresholds of its cells (median over seeds) and each row's "
    "beta = 0 point: the autonomy and crashes averted where the rule trusts the predicted mean "
    "alone. The last row of each table is the random rule (interventions at random avert "
    "1 - autonomy of the crashes).\n"
)


def _markdown(run: Run, sets: dict, wall: dict) -> str:
    c = run.cfg
    names = run.row_map()
    lines = [f"# {c.name} ({c.preset} preset)\n", c.description + "\n"]
    lines.append(
        f"Seeds: {run.all_seeds()}; {c.motions} motions per environment; S = "
        f"{c.samples} Monte Carlo samples; crashes averted (%) at each autonomy level.\n"
    )
    lines.append(BETA_LEGEND)
    for eval_set, d in sets.items():
        kind = "held-out motions of the training environments" if eval_set == TRAIN_SET else "test"
        n = d["scores"].get("deterministic", [{}])[0]
        lines.append(
            f"## {eval_set} ({kind}; {n.get('n_motions')} motions, "
            f"{n.get('n_crashes_2s')} crash within 2 s)\n"
        )
        if d["table"] is not None:
            lines.append(table_markdown(d["table"]))
            over = d["table"].get("ci_over")
            lines.append(
                f"[low, high]: 95 % percentile-bootstrap interval over {over}"
                + (
                    f" ({N_BOOT_MOTIONS} resamples of the evaluated motions)"
                    if over == "motions"
                    else " (mean over seeds)"
                )
                + ".\n"
            )
            lines.append(thresholds_markdown(d["table"]))
        for cause, bc in (d.get("by_cause") or {}).items():
            what = (
                "crashes caused by unfamiliar objects (unseen in training)"
                if cause == "unfamiliar"
                else "all other crashes"
            )
            lines.append(f"### {eval_set}: {what}, {bc['crashes_2s']} within 2 s\n")
            if bc["table"] is not None:
                lines.append(table_markdown(bc["table"]))
            lines += [f"Note: {p}" for p in bc.get("problems", [])]
            lines.append("")
        sc = {display_name(r, names): v[0] for r, v in d["scores"].items()}
        lines.append("| Method | AUROC (2 s) | AUPR (2 s) | Brier | ECE | mean TTC std (s) |")
        lines.append("|:--|--:|--:|--:|--:|--:|")
        for name, v in sc.items():
            cells = [
                v.get(k) for k in ("auroc_2s", "aupr_2s", "brier_mean", "ece_mean", "ttc_std_mean")
            ]
            lines.append(
                f"| {name} (seed {run.all_seeds()[0]}) | "
                + " | ".join("" if x is None else f"{x:.3f}" for x in cells)
                + " |"
            )
        lines.append("")
        lines += [f"Note: {p}" for p in d.get("problems", [])]
        for st in d.get("subset_tables") or []:
            lines += _subset_table_markdown(eval_set, st)
        for sub in (d.get("subsets") or {}).values():
            for s, m in sub.items():
                if s == "label":
                    continue
                lines.append(_subset_line(sub["label"], s, m))
    lines.append("Wall time per stage (s): " + ", ".join(f"{k} {v:.0f}" for k, v in wall.items()))
    return "\n".join(lines) + "\n"


def _subset_table_markdown(eval_set: str, st: dict) -> list[str]:
    """The table of the encoders evaluated on the first ``motions`` motions of a set."""
    encs = ", ".join(e.upper() for e in st["encoders"])
    lines = [f"### {eval_set}: the first {st['motions']} motions, with {encs}\n"]
    if st["table"] is not None:
        lines.append(table_markdown(st["table"]))
    for cause, bc in (st.get("by_cause") or {}).items():
        what = "unfamiliar-object crashes" if cause == "unfamiliar" else "all other crashes"
        lines.append(f"#### the same motions, {what}: {bc['crashes_2s']} within 2 s\n")
        if bc["table"] is not None:
            lines.append(table_markdown(bc["table"]))
    lines += [f"Note: {p}" for p in st.get("problems", [])]
    return [*lines, ""]


def _subset_line(label: str, seed: str, m: dict) -> str:
    sc, am = m["scores"], m["amortized_same_motions"]
    text = (
        f"{label} ({seed}, first {m['motions']} motions): AUROC "
        f"{sc.get('auroc_2s', float('nan')):.3f} vs amortized "
        f"{am.get('auroc_2s', float('nan')):.3f}; mean TTC std "
        f"{sc['ttc_std_mean']:.3f} vs {am['ttc_std_mean']:.3f} s; "
    )
    if "r_hat_median" in m:
        text += f"R-hat median {m['r_hat_median']:.2f} (max {m['r_hat_max']:.2f}), "
    if "num_temperatures_median" in m:
        text += (
            f"temperatures median {m['num_temperatures_median']:.0f}, acceptance "
            f"{m['accept_rate_median']:.2f}, smallest ESS {m['ess_min_median']:.2f} N, "
        )
    if "nll_median" in m:
        text += f"NLL of x* median {m['nll_median']:.0f} nats"
        if "iwae_nll_median" in m:
            text += f" (IWAE {m['iwae_nll_median']:.0f})"
        text += ", "
    if "divergences" in m:
        text += f"{m['divergences']} divergences, "
    return text + f"{m['seconds_per_image']:.1f} s per image.\n"


def training_records(run: Run) -> dict[str, dict]:
    """How each model's training went, from its checkpoint (``seed_<s>/<model>``).

    Per model: ``seconds`` (wall time of training), ``epochs_run``, ``epochs`` (the cap),
    ``best_epoch`` (1-based: the epoch whose weights were kept) and ``stopped_early`` (early
    stopping, not the cap, ended training; a bootstrap ensemble only when every member stopped).
    A model whose checkpoint is missing or unreadable is left out.
    """
    out = {}
    for key, meta in run.checkpoint_metadata().items():
        rec = meta.get("record") or {}
        if rec.get("seconds") is None:
            continue
        run_epochs = int(rec.get("epochs_run", 0))
        best = int(rec.get("best_epoch", -1)) + 1
        out[key] = {
            "seconds": float(rec["seconds"]),
            "epochs_run": run_epochs,
            "epochs": (meta.get("train_config") or {}).get("epochs"),
            "best_epoch": best,
            "stopped_early": bool(rec.get("stopped_early", False)),
            # what early stopping threw away: the epochs after the kept one
            "epochs_after_best": max(0, run_epochs - best),
            "seconds_after_best": float(rec["seconds"]) * max(0, run_epochs - best)
            / max(1, run_epochs),
            "patience_keeps_epoch": patience_keeps_epoch(rec),
        }
    return out


def kept_epoch(val_losses: list[float], patience: int) -> tuple[int, int]:
    """``(kept epoch, epochs run)`` (1-based) of early stopping with ``patience`` on a curve.

    The rule of :func:`ppl_ood.inference.fit.fit_svi`: stop after ``patience`` epochs without a
    new best; keep the best. Replayed on a recorded validation curve, it says what a smaller
    patience would have kept, without training again.
    """
    best, best_at, bad = float("inf"), 0, 0
    for epoch, v in enumerate(val_losses):
        if v < best:
            best, best_at, bad = v, epoch, 0
        else:
            bad += 1
        if bad >= patience and epoch + 1 < len(val_losses):
            return best_at + 1, epoch + 1
    return best_at + 1, len(val_losses)


def patience_keeps_epoch(record: dict, most: int = 5) -> dict[str, bool]:
    """``{patience: whether it keeps the recorded epoch}`` for patience 1..``most``.

    An ensemble keeps its epochs only if every member does (each member stops on its own
    curve); any other model, on its own curve.
    """
    parts = record.get("members") or [record]
    curves = [(m.get("val_losses") or [], int(m.get("best_epoch", -1)) + 1) for m in parts]
    return {
        str(p): all(kept_epoch(c, p)[0] == best for c, best in curves if c)
        for p in range(1, most + 1)
    }


def _training_lines(training: dict[str, dict]) -> str:
    seconds = ", ".join(f"{k} {v['seconds']:.0f}" for k, v in training.items())
    epochs = ", ".join(
        f"{k} {v['epochs_run']}/{v['epochs']} (best {v['best_epoch']}"
        + (", stopped early)" if v["stopped_early"] else ")")
        for k, v in training.items()
    )
    after = sum(v["epochs_after_best"] for v in training.values())
    after_s = sum(v["seconds_after_best"] for v in training.values())
    total_s = sum(v["seconds"] for v in training.values())
    same = {  # the smallest patience that keeps every model's kept epoch (on these curves)
        p: all(v["patience_keeps_epoch"].get(str(p), False) for v in training.values())
        for p in range(1, 6)
    }
    smallest = min((p for p, ok in same.items() if ok), default=None)
    waste = (
        f"\n\nEpochs after the kept one (what early stopping threw away): {after} in all, about "
        f"{after_s:.0f} s of the {total_s:.0f} s of training; replayed on the recorded "
        "validation curves (an ensemble's, member by member), the smallest patience that keeps "
        f"every model's epoch is {smallest}."
    )
    return (
        "Training time recorded in each checkpoint (s; also when trained by `ppl-ood train`): "
        + seconds
        + "\n\nEpochs run of the cap per checkpoint (best: the epoch whose weights were kept; "
        + "stopped early: patience ran out before the cap): "
        + epochs
        + waste
        + "\n"
    )


def write_report(run: Run, latent_map: bool = True) -> dict:
    """Evaluate the run and write ``metrics.json``, ``metrics.csv``, ``table.md`` and figures.

    ``latent_map``: also the latent map (its t-SNE is the report's longest figure, about 1 min;
    the swap study's pairings, whose VAEs have their own run's map, leave it out).
    """
    from ppl_ood.atomic import write_json_atomic, write_text_atomic
    from ppl_ood.experiment.figures import latent_map_file, write_figures
    from ppl_ood.parallel import Background

    t0 = time.perf_counter()
    # The latent map's t-SNE (about 1 min) needs no evaluation: it runs on the other core.
    with Background(latent_map_file, run, enabled=run.workers > 1 and latent_map) as job:
        sets = evaluate_run(run)
        training = training_records(run)
        figures = write_figures(run, sets, job if latent_map else False)
    run.record_time("report", time.perf_counter() - t0)
    wall = run.timings()
    report = {
        "experiment": run.cfg.to_dict(),
        "seeds": run.all_seeds(),
        "wall_seconds": wall | {"total": sum(wall.values())},
        "training_seconds": {k: v["seconds"] for k, v in training.items()},
        "training": training,
        "sets": sets,
        "figures": figures,
    }
    write_json_atomic(run.root / "metrics.json", report)
    write_text_atomic(run.root / "metrics.csv", _csv(sets, run.all_seeds(), run.row_map()))
    write_text_atomic(
        run.root / "table.md",
        _markdown(run, sets, report["wall_seconds"]) + _training_lines(training),
    )
    # metrics.json holds the same, its non-finite floats as strict JSON has them (json_safe)
    return json.loads(json.dumps(report))
