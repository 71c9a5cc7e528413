r"""Build the results page (``docs/results.md``) from finished ``ppl-ood reproduce`` run folders.

For every run folder given it copies the measured tables (``table.md``) and the figures into
the page's folder, and puts the paper's tables beside them for comparison. Nothing is typed in by
hand except the paper's own numbers (``PAPER_TABLES``, transcribed from McAllister et al. 2019,
Table I and the appendix table), which are labelled as such.

Usage::

    python scripts/results_page.py runs/textures-paper runs/textures-quick \
        runs/obstacles-quick runs/building-quick --out docs/results.md
    python scripts/results_page.py --tiny --out /tmp/o.json   # a tiny run, then its page
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

LEVELS = ["50%", "60%", "70%", "80%", "90%"]

#: The paper's Table I (real car, test building, 29,138 motions) and its appendix table (the
#: training building): crashes averted (%) at each autonomy level.
PAPER_TABLES = {
    "Table I (real car, test building)": {
        "NLL": [23.6, 18.2, 13.3, 8.8, 7.6],
        "BBB": [83.2, 79.9, 76.5, 69.1, 56.3],
        "BBB + VAE": [89.1, 85.3, 79.5, 70.9, 56.1],
        "Bootstrap": [89.6, 86.2, 81.7, 75.3, 65.2],
        "Bootstrap + VAE": [91.4, 87.8, 83.0, 76.6, 64.0],
        "Concrete dropout": [82.0, 78.5, 74.9, 69.4, 56.8],
        "Concrete dropout + VAE": [88.9, 84.5, 79.1, 70.9, 56.6],
        "Deterministic": [85.3, 80.0, 73.9, 64.9, 50.7],
        "Deterministic + NLL": [81.3, 73.3, 62.0, 35.5, 7.6],
        "Deterministic + VAE": [87.5, 81.8, 76.1, 66.8, 50.8],
    },
    "Appendix table (real car, training building)": {
        "NLL": [18.3, 13.7, 9.7, 6.1, 2.9],
        "BBB": [95.4, 94.4, 93.5, 92.6, 90.4],
        "BBB + VAE": [99.9, 99.4, 98.5, 97.0, 91.4],
        "Bootstrap": [100.0, 99.9, 99.5, 97.8, 92.5],
        "Bootstrap + VAE": [99.8, 99.4, 98.5, 96.6, 93.0],
        "Concrete dropout": [95.3, 94.3, 93.4, 92.5, 91.1],
        "Concrete dropout + VAE": [100.0, 99.8, 98.6, 97.1, 90.9],
        "Deterministic": [100.0, 100.0, 99.6, 96.0, 88.7],
        "Deterministic + NLL": [100.0, 99.9, 99.5, 96.0, 88.7],
        "Deterministic + VAE": [99.9, 99.5, 97.5, 91.9, 86.0],
    },
}


def _paper_table(title: str) -> str:
    rows = PAPER_TABLES[title]
    lines = [
        f"**The paper's {title}** (crashes averted, %)\n",
        "| Method | " + " | ".join(LEVELS) + " |",
        "|:--" + "|--:" * len(LEVELS) + "|",
    ]
    lines += [f"| {m} | " + " | ".join(f"{v:.1f}" for v in vals) + " |" for m, vals in rows.items()]
    return "\n".join(lines) + "\n"


def _vae_effect(metrics: dict) -> list[str]:
    """Per test set: how many families gain from the VAE at each autonomy level (measured)."""
    out = []
    for eval_set, d in metrics["sets"].items():
        table = d.get("table")
        if not table:
            continue
        by = {r["method"]: r["averted"] for r in table["rows"]}
        gains = []
        for m, vals in by.items():
            if m + " + VAE" in by:
                diff = [b - a for a, b in zip(vals, by[m + " + VAE"])]
                gains.append(f"{m} {'/'.join(f'{x:+.1f}' for x in diff)}")
        if gains:
            out.append(
                f"- `{eval_set}`: + VAE minus without, at 50/60/70/80/90 %: " + "; ".join(gains)
            )
    return out


def _smc_effect(metrics: dict) -> list[str]:
    """Per set and motions subset: SMC rows minus amortized rows, and minus no VAE (measured).

    Means over the 50-90 % autonomy levels of the subset tables (the same motions for every
    row), on all crashes and, where the set has them, on the unfamiliar-object crashes.
    """
    out = []
    for eval_set, d in metrics["sets"].items():
        for st in d.get("subset_tables") or []:
            parts = [("all crashes", st.get("table"))]
            if st.get("by_cause"):
                parts.append(("unfamiliar-object crashes", st["by_cause"]["unfamiliar"]["table"]))
            for what, table in parts:
                m = _means(table)
                fams = [k[: -len(" + VAE (SMC)")] for k in m if k.endswith(" + VAE (SMC)")]
                cells = []
                for f in fams:
                    smc = m[f + " + VAE (SMC)"]
                    vs_q = f"{smc - m[f + ' + VAE']:+.1f}" if f + " + VAE" in m else "n/a"
                    vs_none = f"{smc - m[f]:+.1f}" if f in m else "n/a"
                    cells.append(f"{f} {vs_q} / {vs_none}")
                if cells:
                    out.append(
                        f"- `{eval_set}` (first {st['motions']} motions), {what}: SMC minus "
                        "amortized / minus no VAE: " + "; ".join(cells)
                    )
    return out


#: "Methods alike on the training environments": the largest spread (points, mean over the
#: autonomy levels) between the predictor rows that still counts as alike. Fixed before any run.
ALIKE_POINTS = 5.0


def _means(table: dict | None, keep: list[int] | None = None) -> dict[str, float]:
    """Method -> mean crashes averted over the levels ``keep`` (default all 50-90 %)."""
    if not table:
        return {}
    out = {}
    for r in table["rows"]:
        idx = range(len(r["averted"])) if keep is None else keep
        vals = [r["averted"][i] for i in idx]
        if vals:
            out[r["method"]] = sum(vals) / len(vals)
    return out


def _risk_averse_levels(table: dict, methods: list[str]) -> list[int]:
    """The levels at which every one of ``methods`` is reached with beta >= 0 in every seed.

    A rule without a risk reading (NLL: ``below_zero`` None) does not restrict them.
    """
    rows = {r["method"]: r for r in table["rows"]}
    n = len(table["columns"])
    return [
        i
        for i in range(n)
        if all(not ((rows[m].get("below_zero") or [0] * n)[i]) for m in methods if m in rows)
    ]


def _levels_text(table: dict, keep: list[int]) -> str:
    return "/".join(table["columns"][i].rstrip("%") for i in keep) + " %" if keep else "none"


def _claim_checks(m: dict[str, float], eval_set: str) -> list[tuple[str, str, bool]]:
    """(claim, measured text, holds) for each of the paper's claims these means can judge."""
    out = []
    if eval_set == "train":
        preds = {k: v for k, v in m.items() if "NLL" not in k}
        if len(preds) >= 2:
            spread = max(preds.values()) - min(preds.values())
            out.append(
                (
                    "methods alike on training environments",
                    f"spread {spread:.1f} points",
                    spread <= ALIKE_POINTS,
                )
            )
        return out
    diffs = {f: m[f + " + VAE"] - m[f] for f in m if f + " + VAE" in m}
    if diffs:
        text = ", ".join(f"{f} {v:+.1f}" for f, v in diffs.items())
        out.append(("family + VAE >= family", text, all(v >= 0 for v in diffs.values())))
    vae_rows = [v for k, v in m.items() if k.endswith(" + VAE")]
    if "NLL" in m and vae_rows:
        out.append(
            (
                "NLL alone is poor (below every + VAE row)",
                f"NLL {m['NLL']:.1f}, lowest + VAE {min(vae_rows):.1f}",
                m["NLL"] < min(vae_rows),
            )
        )
    if "Deterministic + NLL" in m and "Deterministic" in m:
        a, b = m["Deterministic + NLL"], m["Deterministic"]
        out.append(("Deterministic + NLL <= Deterministic", f"{a:.1f} vs {b:.1f}", a <= b + 1e-9))
    return out


def _claim_methods(claim: str, table: dict) -> list[str]:
    names = [r["method"] for r in table["rows"]]
    if claim.startswith("methods alike"):
        return [k for k in names if "NLL" not in k]
    if claim.startswith("family + VAE"):
        return [k for k in names if k.endswith(" + VAE") or k + " + VAE" in names]
    if claim.startswith("NLL alone"):
        return [k for k in names if k.endswith(" + VAE")]
    return ["Deterministic + NLL", "Deterministic"]


def _claims(metrics: dict) -> list[str]:
    """The paper's claims, each with what this run measured and whether it holds, two ways.

    Numbers are crashes averted (%), averaged over autonomy levels (and over seeds, as in the
    tables). *Whole curve*: over the 50-90 % levels. *Where beta >= 0*: only over the levels at
    which every row the claim compares is reached with beta >= 0 in every seed (the rule is
    risk-averse there, where the paper makes its claim); "not testable" when there is none.
    The claims [V]: every family + VAE >= itself out of distribution (on the unfamiliar
    textures; on the crashes unfamiliar objects caused); NLL alone is poor (below every family +
    VAE); Deterministic + NLL <= Deterministic; the methods are alike on the training
    environments (spread <= ALIKE_POINTS).
    """
    rows = [
        "| claim | set | whole curve: measured (mean over 50-90 %) | holds | where beta >= 0: "
        "levels, measured | holds |",
        "|:--|:--|:--|:--|:--|:--|",
    ]
    for rec in claim_records(metrics):
        rows.append(
            f"| {rec['claim']} | {rec['where']} | {rec['whole_text']} | "
            f"{'yes' if rec['whole'] else 'no'} | "
            + (f"{rec['levels']}: {rec['averse_text']}" if rec["averse_text"] else rec["levels"])
            + f"{'; ' + rec['testable'] if rec.get('testable') else ''} | "
            f"{_verdict(rec['averse'])} |"
        )
    return rows if len(rows) > 2 else []


def _verdict(v: bool | None) -> str:
    return "not testable" if v is None else ("yes" if v else "no")


def _nll_below_where_averse(table: dict) -> tuple[list[int], list, str | None]:
    """"NLL below every + VAE row", each + VAE row at its own levels with beta >= 0.

    The NLL rule has no risk reading, so only the + VAE row restricts the levels. Returns (the
    union of the levels used, [(claim, text, holds)] or [], "k of n rows testable").
    """
    rows = {r["method"]: r for r in table["rows"]}
    vae = [m for m in rows if m.endswith(" + VAE")]
    if "NLL" not in rows or not vae:
        return [], [], None
    used: set[int] = set()
    gaps = {}
    for v in vae:
        keep = _risk_averse_levels(table, [v])
        if keep:
            used |= set(keep)
            m = _means(table, keep)
            gaps[v] = (m["NLL"] - m[v], keep)
    testable = f"{len(gaps)} of {len(vae)} + VAE rows testable"
    if not gaps:
        return [], [], testable
    text = ", ".join(f"NLL - {v} {d:+.1f} ({_levels_text(table, k)})" for v, (d, k) in gaps.items())
    return sorted(used), [("NLL alone is poor (below every + VAE row)", text,
                           all(d < 0 for d, _ in gaps.values()))], testable  # fmt: skip


def _family_pairs_where_averse(table: dict) -> tuple[list[int], list, str | None]:
    """"family + VAE >= family" judged per family, each at its own levels with beta >= 0.

    A family is testable where both its rows are reached with beta >= 0 in every seed; the
    claim holds if every testable family gains (mean over its levels), and is not testable when
    no family is. Returns (the union of the levels used, [(claim, text, holds)] or [],
    "k of n families testable").
    """
    rows = {r["method"]: r for r in table["rows"]}
    used: set[int] = set()
    diffs, untestable = {}, []
    for f in [m for m in rows if m + " + VAE" in rows]:
        keep = _risk_averse_levels(table, [f, f + " + VAE"])
        if not keep:
            untestable.append(f)
            continue
        used |= set(keep)
        m = _means(table, keep)
        diffs[f] = (m[f + " + VAE"] - m[f], keep)
    testable = f"{len(diffs)} of {len(diffs) + len(untestable)} families testable"
    if not diffs:
        return [], [], testable
    text = ", ".join(
        f"{f} {d:+.1f} ({_levels_text(table, k)})" for f, (d, k) in diffs.items()
    ) + (f"; no level with beta >= 0: {', '.join(untestable)}" if untestable else "")
    holds = all(d >= 0 for d, _ in diffs.values())
    return sorted(used), [("family + VAE >= family", text, holds)], testable


def claim_records(metrics: dict) -> list[dict]:
    """Every claim of :func:`_claims` as a record: claim, set, both readings and verdicts."""
    out = []
    for eval_set, d in metrics["sets"].items():
        parts = [("all crashes", d.get("table"))]
        if d.get("by_cause"):
            parts.append(("unfamiliar-object crashes", d["by_cause"]["unfamiliar"]["table"]))
        for what, table in parts:
            if not table:
                continue
            whole = _claim_checks(_means(table), eval_set)
            for claim, text, holds in whole:
                keep = _risk_averse_levels(table, _claim_methods(claim, table))
                averse = [c for c in _claim_checks(_means(table, keep), eval_set) if c[0] == claim]
                testable = None
                if claim.startswith("family + VAE"):  # each family on its own levels
                    keep, averse, testable = _family_pairs_where_averse(table)
                elif claim.startswith("NLL alone"):  # each + VAE row on its own levels
                    keep, averse, testable = _nll_below_where_averse(table)
                out.append(
                    {
                        "claim": claim,
                        "set": eval_set,
                        "crashes": what,
                        "where": f"`{eval_set}`, {what}",
                        "whole_text": text,
                        "whole": holds,
                        "levels": _levels_text(table, keep),
                        "averse_text": averse[0][1] if keep and averse else "",
                        "averse": (averse[0][2] if averse else None) if keep else None,
                        "testable": testable,
                    }
                )
    return out


def lead_table(named: list[tuple[str, dict]]) -> list[str]:
    """One row per claim, run and set: the verdict where beta >= 0 first, then the whole curve.

    ``named``: (run label, its metrics.json) pairs. The page opens with it.
    """
    lines = [
        "| claim | run | set, crashes | where beta >= 0 (levels) | whole curve (50-90 %) |",
        "|:--|:--|:--|:--|:--|",
    ]
    recs = [(label, r) for label, m in named for r in claim_records(m)]
    for claim in dict.fromkeys(r["claim"] for _, r in recs):
        for label, r in recs:
            if r["claim"] != claim:
                continue
            averse = _verdict(r["averse"])
            if r["averse"] is not None:
                averse += f" ({r['levels']})"
            if r.get("testable"):
                averse += f"; {r['testable']}"
            lines.append(
                f"| {claim} | {label} | {r['where']} | {averse} | {_verdict(r['whole'])} |"
            )
    return lines if len(lines) > 2 else []


#: The claims record a page writes per run (beside its figures): what the README's table reads.
CLAIMS_FILE = "claims.json"


def claims_file(metrics: dict, run: Path) -> dict:
    """The claims record of a run: its claim records, experiment, seeds and machine.

    Small (a few kB, unlike the run's ``metrics.json``), so that it is committed beside the
    page's figures and the README's table can be rebuilt from the repository alone.
    """
    conf_path = run / "config.json"
    conf = json.loads(conf_path.read_text()) if conf_path.is_file() else {}
    exp = metrics["experiment"]
    return {
        "run": run.name,
        "experiment": exp["name"],
        "preset": exp["preset"],
        "seeds": metrics["seeds"],
        "machine": conf.get("machine"),
        "claims": claim_records(metrics),
    }


def compact_table(
    named: list[tuple[str, list[dict]]], headline: dict[str, str] | None = None
) -> list[str]:
    """The README's table: a row per claim and set, a column per run.

    ``named``: (column label, the run's claim records) pairs (:func:`claim_records`, or the
    ``claims`` of a stored :data:`CLAIMS_FILE`). Each cell holds the verdict where beta >= 0
    (with its levels), then on the whole curve; "–" where the run has no such set
    (``python scripts/results_page.py --readme-table CLAIMS.json[:SET] ...`` prints it).
    ``headline``: column label -> the one set of that run the table shows (with ``train`` for
    the claim about the training environments); the rows are then one per claim.
    """
    labels = [label for label, _ in named]
    cells: dict[tuple[str, str], dict[str, str]] = {}  # (claim, set) -> run -> verdicts
    for label, records in named:
        for r in records:
            if r["crashes"] != "all crashes":  # the front page: all crashes; the rest on the page
                continue
            if headline and label in headline and r["set"] not in (headline[label], "train"):
                continue
            averse = _verdict(r["averse"])
            if r["averse"] is not None:
                averse += f" at {r['levels']}"
            if r.get("testable"):  # "1 of 4 families testable" -> "1/4 families"
                short = r["testable"].replace(" of ", "/").replace(" testable", "")
                averse += f" ({short.replace(' + VAE rows', ' rows')})"
            where = "one set" if headline and label in headline else r["where"]
            cells.setdefault((r["claim"], where), {})[label] = (
                f"{averse}; whole curve {_verdict(r['whole'])}"
            )
    if headline:  # a row per claim: the set is in each column's label
        lines = ["| claim (all crashes) | " + " | ".join(labels) + " |",
                 "|:--|" + "|".join(":--" for _ in labels) + "|"]  # fmt: skip
        for (claim, _), by in cells.items():
            lines.append(f"| {claim} | " + " | ".join(by.get(lb, "–") for lb in labels) + " |")
        return lines
    lines = [
        "| claim | set (all crashes) | " + " | ".join(labels) + " |",
        "|:--|:--|" + "|".join(":--" for _ in labels) + "|",
    ]
    claims = list(dict.fromkeys(c for c, _ in cells))
    for (claim, where), by in sorted(cells.items(), key=lambda kv: claims.index(kv[0][0])):
        lines.append(
            f"| {claim} | {where.split(',')[0]} | "
            + " | ".join(by.get(lb, "–") for lb in labels)
            + " |"
        )
    return lines


def build_page(runs: list[Path], out: Path, notes: Path | None = None) -> str:
    """Write the page to ``out`` (figures under ``out``'s folder ``results/``); return it.

    ``notes``: an optional Markdown file (how the runs were made, what the numbers show) put
    after the introduction.
    """
    fig_root = out.parent / "results"
    parts = [
        "# Results\n",
        "Measured by `ppl-ood reproduce` (commands below); this page is written by "
        "`scripts/results_page.py` from the run folders. Crashes averted (%) at each "
        "autonomy level; [low, high] are 95 % bootstrap intervals (see each table's note). "
        "The paper's tables are shown for comparison: they come from its real-car "
        "experiment (our `building` experiment is its simulated stand-in); for the "
        "simulated textures and obstacles experiments the paper gives only curves "
        "(Figs. 4 and 6).\n",
    ]
    named = [(run.name, json.loads((run / "metrics.json").read_text())) for run in runs]
    lead = lead_table(named)
    if lead:
        parts.append("## What holds, per claim\n")
        parts.append(
            "Each of the paper's claims on each run and set, judged first where the rule is "
            "risk-averse (the autonomy levels at which every row the claim compares is reached "
            "with beta >= 0 in every seed: where the paper makes the claim) and then on the "
            "whole 50-90 % range, beta < 0 included. The numbers behind each verdict are in "
            "the run's section below.\n"
        )
        parts.append("\n".join(lead) + "\n")
    if notes is not None:
        parts.append(notes.read_text())
    for run in runs:
        metrics = json.loads((run / "metrics.json").read_text())
        exp = metrics["experiment"]
        wall = metrics["wall_seconds"]
        dest = fig_root / run.name
        dest.mkdir(parents=True, exist_ok=True)
        (dest / CLAIMS_FILE).write_text(json.dumps(claims_file(metrics, run), indent=1) + "\n")
        parts.append(f"## {exp['name']}, preset `{exp['preset']}` (`{run.name}`)\n")
        conf_path = run / "config.json"
        machine = json.loads(conf_path.read_text()).get("machine") if conf_path.is_file() else None
        where = (
            f" on {machine['cpu']} ({machine['cpus']} CPUs; AMX-BF16 "
            f"{'yes' if machine['amx_bf16'] else 'no'}; "
            + (f"kernels {machine['isa']}; " if machine.get("isa") else "")
            + f"torch {machine['torch']}"
            + (f", oneDNN {machine['onednn']})" if machine.get("onednn") else ")")
            if machine
            else " (machine not recorded in this run folder)"
        )
        parts.append(
            f"`ppl-ood reproduce {exp['name']} --preset {exp['preset']} --seeds "
            f"{len(metrics['seeds'])} --out {run}`{where}; wall time {wall['total'] / 60:.1f} "
            "min (" + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items() if k != "total") + ").\n"
        )
        table = (run / "table.md").read_text().split("\n", 1)[1]  # drop its title line
        parts.append(table.replace("\n## ", "\n### "))
        claims = _claims(metrics)
        if claims:
            parts.append("The paper's claims, checked on this run:\n")
            parts.append("\n".join(claims) + "\n")
        effect = _vae_effect(metrics)
        if effect:
            parts.append("What the VAE changes (measured, points of crashes averted):\n")
            parts.append("\n".join(effect) + "\n")
        smc = _smc_effect(metrics)
        if smc:
            parts.append(
                "What sampling p(z | x*) by SMC changes against the amortized q(z | x*) and "
                "against no VAE (points of crashes averted, mean over 50-90 %):\n"
            )
            parts.append("\n".join(smc) + "\n")
        for name, path in sorted(metrics.get("figures", {}).items()):
            src = run / "figures" / Path(path).name  # the run folder may have moved
            shutil.copyfile(src, dest / src.name)
            rel = (dest / src.name).relative_to(out.parent)
            parts.append(f"![{exp['name']} {name}]({rel.as_posix()})\n")
    parts.append("## The paper's tables\n")
    parts += [_paper_table(t) for t in PAPER_TABLES]
    page = "\n".join(parts)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page)
    return page


def _tiny(work: Path) -> Path:
    from ppl_ood.experiment import load_experiment, reproduce

    tiny = {
        "motions": 40,
        "predictor_epochs": 1,
        "samples": 3,
        "test_motions": 16,
        "train_eval_motions": 8,
        "nll_samples": 2,
        "encoders": ["none", "amortized"],
        "vae": {"epochs": 1},
        "families": {"bootstrap": {"num_members": 2}},
        "recon_images": 1,
        "latent_images": 3,
        "latent_samples": 2,
    }
    run = work / "textures-tiny"
    reproduce(load_experiment("textures_dense", "quick", tiny), run, workers=1, progress=False)
    return run


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and write the page."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="*", type=Path, help="finished run folders")
    parser.add_argument("--out", type=Path, default=None, help="the page (e.g. docs/results.md)")
    parser.add_argument("--notes", type=Path, default=None, help="Markdown to include (optional)")
    parser.add_argument("--tiny", action="store_true", help="make a tiny run first (smoke test)")
    parser.add_argument(
        "--readme-table",
        nargs="*",
        type=Path,
        default=None,
        metavar="CLAIMS[:SET]",
        help="print the README's table of claims (where beta >= 0, and on the whole curve) "
        f"from stored {CLAIMS_FILE} files (columns in their order, labelled by experiment; "
        "':SET' shows only that set of the run, and train), or, with none named, from the "
        "runs given",
    )
    ns = parser.parse_args(argv)
    if ns.readme_table and not ns.runs:  # the table alone, from committed claims records
        named, headline = [], {}
        for arg in ns.readme_table:
            path, _, set_name = str(arg).partition(":")
            c = json.loads(Path(path).read_text())
            n = len(c["seeds"])
            seeds = f"{n} {c['preset']} seed" + ("s" if n != 1 else "")
            label = (f"`{c['experiment']}` (`{set_name}`; {seeds})" if set_name
                     else f"`{c['experiment']}`, {seeds}")  # fmt: skip
            sets = {r["set"] for r in c["claims"]}
            if set_name and set_name not in sets:
                parser.error(f"--readme-table {arg}: {path} has no set {set_name!r} "
                             f"(its sets: {sorted(sets)})")
            named.append((label, c["claims"]))
            if set_name:
                headline[label] = set_name
        print("\n".join(compact_table(named, headline or None)))
        return 0
    runs = list(ns.runs)
    out = ns.out
    if out is None:
        parser.error("--out is required (the page to write), except for --readme-table CLAIMS")
    if ns.tiny:
        runs.append(_tiny(ns.out.parent / "results_tiny"))
        out = ns.out.with_suffix(".md") if ns.out.suffix != ".md" else ns.out
    missing = [str(r) for r in runs if not (r / "metrics.json").is_file()]
    if not runs or missing:
        parser.error(f"pass finished run folders (with metrics.json); missing: {missing}")
    build_page(runs, out, ns.notes)
    if ns.readme_table is not None:
        named = [(r.name, claim_records(json.loads((r / "metrics.json").read_text())))
                 for r in runs]  # fmt: skip
        print("\n".join(compact_table(named)))
    if ns.out != out:  # --tiny with a non-.md --out (the test harness): also leave that file
        ns.out.write_text(json.dumps({"page": str(out)}))
    print(f"results_page: wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
