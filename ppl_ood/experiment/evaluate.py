"""The evaluation of a run folder: curves, Table-I tables and scores per set, row and seed.

Reads only the files the stages wrote (:mod:`ppl_ood.experiment.run`), so it can be rerun on any
finished or partial run; :mod:`ppl_ood.experiment.report` writes what it returns.

**Methods** (the rows of each table), per evaluated set:

- ``<Family>``: the predictor alone, x* fed directly. Rule: the deterministic family has no
  spread, so it uses ``mu - beta < 2`` (the paper's Deterministic row); the Bayesian families use
  ``mu - beta * sigma < 2``.
- ``<Family> + VAE``: the paper's method, x ~ p(x | z), z ~ q(z | x*), rule ``mu - beta * sigma``.
- ``<Family> (recon-trained) + VAE``: the same with a predictor trained on VAE reconstructions
  (issue item 4: which input the predictor should be trained on).
- ``NLL``: the VAE's NLL of x* above a threshold.
- ``Deterministic + NLL``: both rules ORed. The thresholds are the envelope of the sweep on the
  ``train`` set (held-out motions of the training environments), applied unchanged to each test
  set (choosing them on the test set would tune on the data reported).
- ``<Family> + VAE (<ENCODER>)``: any other encoder posterior (``mcmc``: HMC); when its
  ``[encoders.<name>]`` table sets ``motions``, on the first that many motions of each set only,
  reported under the table beside the amortized row on the same motions.

Every row's rule is :meth:`Row.rule <ppl_ood.experiment.layout.Row.rule>` (a registered rule);
rows are :class:`~ppl_ood.experiment.layout.Row` values, never parsed from strings.
"""

from __future__ import annotations

import numpy as np

from ppl_ood.evaluation.curves import AUTONOMY_LEVELS, Curve
from ppl_ood.evaluation.metrics import (
    aupr,
    auroc,
    brier_score,
    crashed_within_2s,
    expected_calibration_error,
)
from ppl_ood.evaluation.rules import evaluate_at, get_rule, sweep
from ppl_ood.evaluation.tables import averted_table
from ppl_ood.experiment.config import TRAIN_SET
from ppl_ood.experiment.layout import DET_NLL, NLL_ENCODER_PREFIX, NLL_ROW, Row, display_name
from ppl_ood.experiment.run import Run
from ppl_ood.task import CRASH_STEP_2S


def row_rules(run: Run) -> dict[str, str]:
    """The decision rule of every row key (``nll`` included)."""
    out = {k: row.rule(run.cfg.family_options) for k, row in run.row_map().items()}
    return out | {NLL_ROW: "nll"}


def row_curve(row: str, r: dict, rules: dict[str, str]) -> Curve:
    """The crashes-averted curve of row key ``row`` from its predictions ``r`` (its rule's sweep).

    Args:
        row: A row key (``bbb+vae``, ``nll``, ...).
        r: The row's stored arrays (:func:`~ppl_ood.experiment.tasks.read_result`).
        rules: Row key -> rule name (:func:`row_rules`).
    """
    rule = get_rule(rules[row])
    return rule.sweep(r["collided"], **{k: r[k] for k in rule.consumes})


def _scores(row: str, r: dict) -> dict:
    y = crashed_within_2s(r["collided"])
    is_nll = row == NLL_ROW or row.startswith(NLL_ENCODER_PREFIX)
    score = r["nll"] if is_nll else r["mean_probs"][:, CRASH_STEP_2S]
    out = {"n_motions": int(len(y)), "n_crashes_2s": int(y.sum())}
    if 0 < y.sum() < len(y):
        out["auroc_2s"], out["aupr_2s"] = auroc(score, y), aupr(score, y)
    if not is_nll:
        brier = brier_score(r["mean_probs"], r["collided"])
        ece = expected_calibration_error(r["mean_probs"], r["collided"])
        out |= {
            "brier_mean": float(brier.mean()),
            "brier_per_step": brier.tolist(),
            "ece_mean": float(ece.mean()),
            "ece_per_step": ece.tolist(),
            "ttc_std_mean": float(np.mean(r["ttc_std"])),
            "seconds_per_motion": r["seconds"] / len(y),
        }
    return out


def read_prediction(run: Run, seed: int, path) -> dict:
    """A prediction file of seed ``seed`` (sound: :func:`~ppl_ood.experiment.tasks.read_result`).

    Raises:
        ValueError: When the file was made for another seed than the folder it lies in says.
    """
    from ppl_ood.experiment.tasks import read_result, stored_request

    r = read_result(path)
    made = (stored_request(path) or {}).get("seed")
    if made != seed:
        raise ValueError(
            f"{path}: holds predictions of seed {made}, but lies in the folder of seed {seed}; "
            "remove it and rerun `ppl-ood reproduce` with the same settings to predict it again"
        )
    return r


def _load_all(run: Run, seed: int, eval_set: str) -> dict[str, dict]:
    rows = {}
    for row in [*(r.key for r in run.rows()), NLL_ROW]:
        path = run.prediction(seed, eval_set, row)
        if path.is_file():
            rows[row] = read_prediction(run, seed, path)
    return rows


def check_seeds(run: Run, seeds: list[int], loaded: dict[int, int]) -> None:
    """Refuse seeds that ``config.json`` lists as finished but no prediction file backs.

    Args:
        run: The run.
        seeds: The seeds ``config.json`` claims.
        loaded: seed -> the number of its prediction files there.

    Raises:
        ValueError: Naming ``config.json``, the seed and the fix.
    """
    empty = [s for s in seeds if not loaded.get(s)]
    if empty:
        raise ValueError(
            f"{run.config_file}: lists seed(s) {empty} as finished, but "
            f"{run.root}/seed_{empty[0]}/predictions holds none of their prediction files; "
            "rerun `ppl-ood reproduce` with the same settings (without --report-only) to "
            "predict them"
        )


def _det_nll_betas(run: Run, seed: int) -> np.ndarray | None:
    rows = _load_all(run, seed, TRAIN_SET)
    if "deterministic" not in rows or NLL_ROW not in rows:
        return None
    d, n = _aligned(rows["deterministic"], rows[NLL_ROW])
    try:
        curve = sweep(DET_NLL, d["collided"], ttc_mean=d["ttc_mean"], nll=n["nll"])
    except ValueError:  # no crash among the held-out motions: no thresholds to choose
        return None
    # The envelope's end points have finite thresholds fitted to these NLLs; on a test set with
    # higher NLLs they would still fire. Add the trivial rules so every test curve spans 0-1.
    trivial = np.array([[-np.inf, np.inf], [np.inf, np.inf]])  # never / always intervene
    return np.vstack([curve.betas, trivial])


def _aligned(a: dict, b: dict) -> tuple[dict, dict]:
    if not np.array_equal(a["index"], b["index"]):
        raise ValueError(
            "predictions: the deterministic and NLL files cover other motions; "
            "delete the run's predictions folder and rerun"
        )
    return a, b


#: Bootstrap replicates of the intervals over motions (single-seed runs).
N_BOOT_MOTIONS = 200


def _curve_of(
    row: str, rows: dict[str, dict], betas: np.ndarray | None, rules: dict[str, str]
) -> Curve | None:
    """The curve of a row from the loaded files (``deterministic+nll`` from two of them)."""
    if row != DET_NLL:
        return row_curve(row, rows[row], rules) if row in rows else None
    if betas is None or "deterministic" not in rows or NLL_ROW not in rows:
        return None
    d, n = _aligned(rows["deterministic"], rows[NLL_ROW])
    return evaluate_at(
        DET_NLL, betas, d["collided"], ties="mean", ttc_mean=d["ttc_mean"], nll=n["nll"]
    )


def resample_motions(rows: dict[str, dict], idx: np.ndarray) -> dict[str, dict]:
    """The rows on the motions ``idx`` (a bootstrap draw): every per-motion array indexed alike.

    The one resampling of the project's paired bootstraps over test motions
    (:func:`motion_intervals`, :func:`ppl_ood.tutorial.band_gain_intervals`): the same motions
    for every row, since the rows were evaluated on the same motions.
    """
    out = {}
    for row, r in rows.items():
        m = len(r["index"])
        out[row] = {k: v[idx] for k, v in r.items() if isinstance(v, np.ndarray) and len(v) == m}
    return out


def motion_intervals(
    row: str,
    rows: dict[str, dict],
    betas: np.ndarray | None,
    rules: dict[str, str],
    seed: int = 0,
    n_boot: int = N_BOOT_MOTIONS,
    level: float = 0.95,
) -> tuple[list[float], list[float]] | None:
    """Percentile-bootstrap interval (%) of crashes averted at each level, resampling motions.

    For single-seed runs: it says how much the table's numbers would move with other test
    motions from the same environment (not with other training seeds). Replicates whose curve
    does not cover the levels (e.g. no crash drawn) are dropped.
    """
    n = len(next(iter(rows.values()))["index"])
    rng = np.random.default_rng(seed)
    vals = []
    need = ("deterministic", NLL_ROW) if row == DET_NLL else (row,)
    used = {k: rows[k] for k in need if k in rows}  # resample only what the curve reads
    for _ in range(n_boot):
        sub = resample_motions(used, rng.integers(0, n, n))
        try:
            cv = _curve_of(row, sub, betas, rules)
        except ValueError:
            continue
        if cv is not None and covers([cv]):
            vals.append(100 * cv.averted_at())
    if len(vals) < 2:
        return None
    a = (1 - level) / 2
    v = np.stack(vals)
    return np.quantile(v, a, axis=0).tolist(), np.quantile(v, 1 - a, axis=0).tolist()


def _table_of(run, loaded, betas, rules, names, seeds, with_scores=True, order=None) -> dict:
    """Curves, the Table-I table and scores of one evaluated set (``loaded``: seed -> rows).

    ``order``: the row keys of the table, in order (default the run's rows, NLL, Det + NLL).
    """
    curves: dict[str, list[Curve]] = {}
    scores: dict[str, list[dict]] = {}
    problems: list[str] = []
    for s in seeds:
        rows = loaded[s]
        for row in [*rows, DET_NLL]:
            try:
                cv = _curve_of(row, rows, betas[s], rules)
            except ValueError as e:  # e.g. no crash within 2 s among these motions
                problems.append(f"seed {s}, {display_name(row, names)}: {e}")
                continue
            if cv is not None:
                curves.setdefault(row, []).append(cv)
            if row in rows and with_scores:
                scores.setdefault(row, []).append(_scores(row, rows[row]))
    if order is None:
        order = [*(w.key for w in run.rows()), NLL_ROW, DET_NLL]
    order = [r for r in order if r in curves]
    usable = {r: curves[r] for r in order if covers(curves[r])}
    labels = {r: display_name(r, names) for r in usable}
    table = averted_table({labels[r]: usable[r] for r in usable}) if usable else None
    if table is not None and len(seeds) == 1:  # no spread over seeds: say so over motions
        table["ci_over"] = "motions"
        for r, trow in zip(usable, table["rows"]):
            ci = motion_intervals(r, loaded[seeds[0]], betas[seeds[0]], rules)
            if ci is not None:
                trow["low"], trow["high"] = ci
    elif table is not None:
        table["ci_over"] = "seeds"
    left_out = [
        f"{display_name(r, names)}: its curve does not span 50-90 % autonomy; left out"
        for r in order
        if r not in usable
    ]
    return {
        "table": table,
        "curves": {r: [cv.to_dict() for cv in curves[r]] for r in order},
        "scores": scores,
        "problems": problems + left_out,
    }


#: Causes of a crash the tables are also restricted to: an unfamiliar object, or anything else.
CAUSES = ("unfamiliar", "other")


def unfamiliar_objects(run: Run, eval_set: str) -> list[int]:
    """Indices of the objects of ``eval_set``'s environment unseen in the training environments."""
    from ppl_ood.sim.familiarity import unfamiliar_objects as find
    from ppl_ood.sim.scenarios import get_env

    if eval_set == TRAIN_SET:
        return []
    c = run.cfg
    dirs = list(c.scenarios_dirs) or None
    train = [get_env(c.scenario, e, dirs).config for e in c.train_envs]
    return find(get_env(c.scenario, eval_set, dirs).config, train)


def _by_cause(rows: dict[str, dict], unfamiliar: list[int]) -> dict[str, dict[str, dict]] | None:
    """The rows with their labels restricted to each cause (None without attribution).

    A motion counts as a crash of cause C when it crashes within 2 s and what it hit first is C;
    every other motion counts as safe. Autonomy stays the share of *all* motions let through,
    so the curves answer: of the crashes caused by C, how many does the rule avert?
    """
    if not rows or not all("hit_index" in r for r in rows.values()):
        return None
    out: dict[str, dict[str, dict]] = {c: {} for c in CAUSES}
    for key, r in rows.items():
        crashed = r["collided"][:, CRASH_STEP_2S].astype(bool)  # (N,)
        hit_unfamiliar = np.isin(r["hit_index"], unfamiliar)  # (N,)
        for cause, mask in (("unfamiliar", hit_unfamiliar), ("other", ~hit_unfamiliar)):
            keep = (crashed & mask).astype(np.uint8)[:, None]  # (N, 1)
            out[cause][key] = {**r, "collided": r["collided"] * keep}  # (N, 16)
    return out


def evaluate_run(run: Run) -> dict:
    """Curves, tables and scores of every set, row and seed of a run.

    Each set also gets ``by_cause``: the same curves and tables on the crashes caused by the
    environment's unfamiliar objects (unseen in training: :func:`unfamiliar_objects`) and on
    the other crashes, when the data has crash attribution and the environment has such objects.

    The seeds are those ``config.json`` lists as finished, checked against the files read: a
    listed seed without any prediction file, or a file made for another seed, is refused
    (:func:`check_seeds`, :func:`read_prediction`), so the report never claims a seed it did
    not read.
    """
    c = run.cfg
    seeds = run.all_seeds()
    keys = [*(r.key for r in [*run.rows(), *run.subset_rows()]), NLL_ROW]
    there = {s: sum(run.prediction(s, e, k).is_file() for e in c.eval_sets for k in keys)
             for s in seeds}  # fmt: skip
    check_seeds(run, seeds, there)
    rules, names = row_rules(run), run.row_map()
    betas = {s: _det_nll_betas(run, s) for s in seeds}
    sets: dict[str, dict] = {}
    for eval_set in c.eval_sets:
        loaded = {s: _load_all(run, s, eval_set) for s in seeds}
        sets[eval_set] = _table_of(run, loaded, betas, rules, names, seeds)
        unfamiliar = unfamiliar_objects(run, eval_set)
        by_cause = _cause_tables(run, loaded, betas, rules, names, seeds, unfamiliar)
        if by_cause is not None:
            sets[eval_set]["by_cause"] = by_cause
            sets[eval_set]["unfamiliar_objects"] = unfamiliar
        elif unfamiliar:
            sets[eval_set]["problems"].append(
                "no crash attribution in these predictions (data of schema_version 1): the "
                "tables by cause are left out; regenerate the data to get them"
            )
        found = {s: _load_subset_rows(run, s, eval_set) for s in seeds}
        sub = _subsets(run, seeds, loaded, found)
        if sub:
            sets[eval_set]["subsets"] = sub
        tables = _subset_tables(run, seeds, loaded, found, betas, rules, names, unfamiliar)
        if tables:
            sets[eval_set]["subset_tables"] = tables
    return sets


def _cause_tables(run, loaded, betas, rules, names, seeds, unfamiliar, order=None) -> dict | None:
    """Per cause (:data:`CAUSES`), the tables of ``loaded`` restricted to its crashes.

    None without unfamiliar objects or crash attribution.
    """
    if not unfamiliar:
        return None
    causes = {s: _by_cause(loaded[s], unfamiliar) for s in seeds}
    if not all(v is not None for v in causes.values()):
        return None
    first = next(iter(loaded[seeds[0]].values()))
    crashed = first["collided"][:, CRASH_STEP_2S].astype(bool)
    n_unf = int((crashed & np.isin(first["hit_index"], unfamiliar)).sum())
    return {
        cause: {
            **_table_of(
                run, {s: causes[s][cause] for s in seeds}, betas, rules, names, seeds,
                with_scores=False, order=order,
            ),  # fmt: skip
            "crashes_2s": n_unf if cause == "unfamiliar" else int(crashed.sum()) - n_unf,
        }
        for cause in CAUSES
    }


#: Fewest motions for which a subset encoder's rows get their own table (below: one line each).
MIN_SUBSET_TABLE = 100


def _restrict(r: dict, keep: np.ndarray) -> dict:
    m = len(keep)
    return {k: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == (m,) else v)
            for k, v in r.items()}  # fmt: skip


def _load_subset_rows(run: Run, seed: int, eval_set: str) -> dict[str, dict]:
    """The stored predictions of the subset rows (encoders on the first motions only)."""
    paths = {r.key: run.prediction(seed, eval_set, r) for r in run.subset_rows()}
    return {k: read_prediction(run, seed, p) for k, p in paths.items() if p.is_file()}


def _subset_tables(run, seeds, loaded, subset, betas, rules, names, unfamiliar) -> list[dict]:
    """Tables of the encoders evaluated on the first ``motions`` motions (>= MIN_SUBSET_TABLE).

    Per such ``motions`` value: every family's rows without VAE, with the amortized VAE and
    with each subset encoder, NLL and Det + NLL, all restricted to the same motions (curves,
    the Table-I table, scores; by cause where the set has unfamiliar objects).
    """
    by_n: dict[int, list[Row]] = {}
    for row in run.subset_rows():
        n = run.cfg.encoder_setting(row.encoder)["motions"]
        if n >= MIN_SUBSET_TABLE:
            by_n.setdefault(n, []).append(row)
    out = []
    for n, rows in sorted(by_n.items()):
        sub_loaded = {}
        for s in seeds:
            found = {r.key: subset[s][r.key] for r in rows if r.key in subset[s]}
            if not found:
                continue
            index = next(iter(found.values()))["index"]
            sub_loaded[s] = {
                k: _restrict(r, np.isin(r["index"], index)) for k, r in loaded[s].items()
            } | found
        if set(sub_loaded) != set(seeds):
            continue
        order = []
        for fam in run.cfg.families:
            order += [Row(fam).key, Row(fam, "amortized").key]
            order += [r.key for r in rows if r.family == fam]
        order += [NLL_ROW]
        # An encoder that estimates log p(x*) (smc) gives the NLL rule a sharper score.
        rules = dict(rules)
        for r in rows:
            key = NLL_ENCODER_PREFIX + r.encoder
            if key in order or not all("log_evidence" in sub_loaded[s][r.key] for s in seeds):
                continue
            for s in seeds:
                own = sub_loaded[s][r.key]
                sub_loaded[s][key] = {**own, "nll": -own["log_evidence"]}
            rules[key] = "nll"
            order.append(key)
        order.append(DET_NLL)
        table = _table_of(run, sub_loaded, betas, rules, names, seeds, order=order)
        table |= {"motions": n, "encoders": sorted({r.encoder for r in rows})}
        by_cause = _cause_tables(run, sub_loaded, betas, rules, names, seeds, unfamiliar, order)
        if by_cause is not None:
            table["by_cause"] = by_cause
        out.append(table)
    return out


def covers(cs: list[Curve]) -> bool:
    """Whether every curve spans the table's autonomy levels (50-90 %)."""
    lo, hi = min(AUTONOMY_LEVELS), max(AUTONOMY_LEVELS)
    return all(cv.autonomy[0] <= lo and cv.autonomy[-1] >= hi for cv in cs)


def _subset_record(m: dict, a: dict, nll: dict | None = None) -> dict:
    """Scores of a subset row beside the amortized row restricted to the same motions.

    For an encoder that estimates log p(x*), also its NLL beside the IWAE one of ``nll``.
    """
    keep = np.isin(a["index"], m["index"])
    a = _restrict(a, keep)
    a["seconds"] = a["seconds"] * keep.mean()
    out = {
        "motions": int(len(m["index"])),
        "scores": _scores("", m),
        "amortized_same_motions": _scores("", a),
        "seconds_per_image": m["seconds"] / max(1, len(m["index"])),
    }
    if "r_hat" in m:
        out["r_hat_median"] = float(np.median(m["r_hat"]))
        out["r_hat_max"] = float(np.max(m["r_hat"]))
    if "ess" in m:
        out["ess_min"] = float(np.min(m["ess"]))
    if "divergences" in m:
        out["divergences"] = int(np.sum(m["divergences"]))
    for key in ("num_temperatures", "accept_rate", "ess_min", "unique"):  # smc
        if key in m:
            out[f"{key}_median"] = float(np.median(m[key]))
    if "log_evidence" in m:
        out["nll_median"] = float(np.median(-m["log_evidence"]))  # nats per image
        if nll is not None:
            keep = np.isin(nll["index"], m["index"])
            out["iwae_nll_median"] = float(np.median(nll["nll"][keep]))
    return out


def _subsets(run: Run, seeds: list[int], loaded: dict, subset: dict) -> dict | None:
    """Per subset row (an encoder evaluated on the first motions only) and seed, its record.

    ``loaded`` and ``subset``: seed -> row key -> the predictions already read.
    """
    out: dict[str, dict] = {}
    for row in run.subset_rows():
        amortized = Row(row.family, "amortized", row.recon).key
        for s in seeds:
            if row.key in subset[s] and amortized in loaded[s]:
                rec = _subset_record(subset[s][row.key], loaded[s][amortized],
                                     loaded[s].get(NLL_ROW))  # fmt: skip
                out.setdefault(row.key, {"label": row.label})[f"seed_{s}"] = rec
    return out or None
