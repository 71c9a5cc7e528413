"""The tutorial's machinery (``tutorials/``): its scale, its cached run, its claims, its runner.

The chapters are jupytext percent scripts (``tutorials/NN_name.py``, ``# %%`` cells) that run
with plain ``python`` and render to notebooks (``make notebooks``). Each one starts with
:func:`chapter`, which gives it a :class:`Tutorial`:

* :meth:`Tutorial.run` is the textures experiment at the tutorial's scale (the ``tutorial``
  preset of ``ppl_ood/experiment/presets/textures.toml``), generated and trained once and cached
  under ``runs/tutorial/`` (every stage skips what is done, so the first chapter that needs it
  pays, and a rerun costs nothing);
* :meth:`Tutorial.say` prints the prose that quotes numbers: every number the text quotes is
  computed by the run, never typed into a markdown cell;
* :meth:`Tutorial.claim` states a claim of the text with the values it rests on. At the
  ``full`` scale a claim that does not hold stops the chapter (:class:`ClaimFailed`); at the
  ``tiny`` scale (the test suite: models trained for one epoch on 96 motions) the claims are
  computed and recorded but not checked, since nothing is learned at that scale;
* :meth:`Tutorial.show` saves a figure under ``runs/tutorial/figures/<chapter>/`` (and shows it
  inline in a notebook);
* :meth:`Tutorial.table` is the experiment's own Table-I table of a set (crashes averted, the
  thresholds beta that reach each autonomy level, the levels reached with beta < 0, the
  random rule's reference), and :meth:`Tutorial.gains` the gain of one row over another on the
  mean over 50-90 % autonomy with a paired bootstrap interval over motions
  (:func:`band_gain_intervals`).

:func:`run_chapters` (``python -m ppl_ood.tutorial``, ``make tutorial``) runs every chapter of
:data:`CHAPTERS` in order, in this process, and writes each chapter's seconds and claims to
``runs/tutorial/tutorial.json``. The environment variables ``PPL_OOD_TUTORIAL_SCALE``
(``full`` or ``tiny``) and ``PPL_OOD_TUTORIAL_DIR`` (the cache folder) let a chapter run alone
at either scale: ``PPL_OOD_TUTORIAL_SCALE=tiny python tutorials/01_task_and_data.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import runpy
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "CHAPTERS",
    "SCALES",
    "SOLUTION_TAG",
    "STUDENT_STUB",
    "TINY",
    "ClaimFailed",
    "band",
    "band_gain_intervals",
    "Tutorial",
    "chapter",
    "chapter_files",
    "notebooks",
    "prepare",
    "run_chapters",
    "run_seeds",
    "seeds_markdown",
    "seeds_record",
    "source_of",
    "student_version",
    "summary_markdown",
]

#: The chapters, in order (file stems under ``tutorials/``). A chapter file that is not listed
#: here is an error of :func:`chapter_files` (and of the test suite).
CHAPTERS = (
    "01_task_and_data",
    "02_overconfident_net",
    "03_bayesian_weights",
    "04_vae",
    "05_joint_model",
    "06_encoder_posterior",
    "07_risk_averse",
    "08_when_it_fails",
    "09_your_own_family",
    "10_exercises",
)

#: ``full``: the tutorial's scale (every claim checked); ``tiny``: the test suite's.
SCALES = ("full", "tiny")

#: The experiment's settings at the tiny scale (over the ``tutorial`` preset): every stage runs,
#: in seconds, and every set still has crashes and non-crashes. With 15 % of motions crashing
#: within 2 s (the paper's regime), 96 motions per environment leave about 29 held-out training
#: motions (val_fraction 0.1) and 48 test motions per set: some crashes in each.
TINY: dict[str, Any] = {
    "motions": 96,
    "predictor_epochs": 1,
    "samples": 3,
    "test_motions": 48,
    "train_eval_motions": 32,
    "nll_samples": 2,
    "vae": {"epochs": 1},
    "families": {"bootstrap": {"num_members": 2}},
}

ENV_SCALE = "PPL_OOD_TUTORIAL_SCALE"
ENV_DIR = "PPL_OOD_TUTORIAL_DIR"
ENV_SEED = "PPL_OOD_TUTORIAL_SEED"
ENV_STRICT = "PPL_OOD_TUTORIAL_STRICT"
#: The training seeds of the claim record (``python -m ppl_ood.tutorial --seeds 0 1 2``): a
#: claim of the text is kept only if it holds on every one (docs/tutorial.md).
RECORD_SEEDS = (0, 1, 2)
#: The experiment and preset the tutorial's run is: textures in the paper's regime (10-20 % of
#: motions crash within 2 s; docs/data.md), the environments of the project's results pages.
#: (Until 2026-12-24 it was ``textures_dense``, 38-50 % crashes.)
EXPERIMENT, PRESET = "textures", "tutorial"


class ClaimFailed(AssertionError):
    """A claim of the tutorial's text did not hold at the full scale."""


@dataclass
class Tutorial:
    """One chapter's handle on the tutorial (made by :func:`chapter`).

    Attributes:
        name: The chapter (its file stem).
        scale: ``full`` or ``tiny``.
        root: The cache folder (``runs/tutorial`` by default).
        seed: The training seed of the models the chapter reads and trains (0 by default;
            ``PPL_OOD_TUTORIAL_SEED``). The cached run holds every seed asked for; a chapter's
            own models and figures of seed K > 0 go under ``root/seed_K/``.
        strict: Whether a claim that does not hold stops the chapter (the full scale's default;
            the claim record over seeds runs with it off, to see every claim on every seed).
        claims: The claims stated so far: text, values, whether they hold.
    """

    name: str
    scale: str
    root: Path
    seed: int = 0
    strict: bool = True
    claims: list[dict] = field(default_factory=list)
    _run: Any = None

    @property
    def full(self) -> bool:
        """Whether this is the full scale (claims are checked)."""
        return self.scale == "full"

    def pick(self, full: Any, tiny: Any) -> Any:
        """``full`` at the full scale, ``tiny`` at the tiny one (sizes of a chapter's own work)."""
        return full if self.full else tiny

    @property
    def work_dir(self) -> Path:
        """Where this seed's own models, figures and record go: ``root`` or ``root/seed_K``."""
        return self.root if self.seed == 0 else self.root / f"seed_{self.seed}"

    def checkpoint(self, model: str) -> Path:
        """The cached run's checkpoint of ``model`` (``vae``, a family) at this seed."""
        return self.run().checkpoint(self.seed, model)

    def eval_indices(self, eval_set: str) -> tuple[list[str], list[int]]:
        """The files and motion indices of an evaluated set at this seed (the run's own)."""
        return self.run().eval_indices(eval_set, self.seed)

    def config(self):
        """The experiment config of the tutorial's run at this scale."""
        from ppl_ood.experiment import load_experiment

        return load_experiment(EXPERIMENT, PRESET, None if self.full else TINY)

    def _run_folder(self):
        """The :class:`ppl_ood.experiment.Run` of this scale's cache (no stage run)."""
        from ppl_ood.experiment import Run

        return Run(self.config(), self.root / EXPERIMENT, workers=2, progress=True)

    def run(self):
        """The tutorial's run folder, generated, trained and predicted (cached; resumes).

        The stages run in a child process (``python -m ppl_ood.tutorial --prepare``): their
        worker processes re-import the main module, which must not be a chapter script.

        Returns:
            The :class:`ppl_ood.experiment.Run`.
        """
        if self._run is not None:
            return self._run
        import subprocess

        run = self._run_folder()
        if not _prepared(run, self.seed):
            cmd = [sys.executable, "-m", "ppl_ood.tutorial", "--prepare", "--scale", self.scale,
                   "--dir", str(self.root), "--seed", str(self.seed)]  # fmt: skip
            subprocess.run(cmd, check=True)
        self._run = run
        return run

    def predictions(self, eval_set: str, family: str, encoder: str = "none") -> dict:
        """The stored predictions of one row on one evaluated set (at this seed).

        Returns:
            ``ttc_mean``, ``ttc_std`` (N,), ``mean_probs``, ``collided`` (N, 16), ``index`` (N,)
            and the crash attribution, as :func:`ppl_ood.experiment.tasks.read_result`.
        """
        from ppl_ood.experiment import Row
        from ppl_ood.experiment.tasks import read_result

        return read_result(self.run().prediction(self.seed, eval_set, Row(family, encoder)))

    def nll(self, eval_set: str) -> dict:
        """The VAE's NLL of every evaluated image of ``eval_set`` (``nll`` (N,), nats per image)."""
        from ppl_ood.experiment.layout import NLL_ROW
        from ppl_ood.experiment.tasks import read_result

        return read_result(self.run().prediction(self.seed, eval_set, NLL_ROW))

    def curves(self, eval_set: str) -> dict:
        """Label -> crashes-averted curve of every row of the run and of NLL on ``eval_set``.

        Each row's rule is the experiment's (:func:`~ppl_ood.experiment.evaluate.row_rules`:
        ``uncertainty``, mean - beta * std < 2 s, for a stochastic family or encoder;
        ``deterministic``, mean - beta < 2 s, otherwise; ``nll`` for the NLL row), swept over
        all its thresholds by :func:`~ppl_ood.experiment.evaluate.row_curve`.
        """
        from ppl_ood.experiment.evaluate import row_curve, row_rules
        from ppl_ood.experiment.layout import NLL_ROW, display_name
        from ppl_ood.experiment.tasks import read_result

        run = self.run()
        rules, rows = row_rules(run), run.row_map()
        return {
            display_name(key, rows): row_curve(
                key, read_result(run.prediction(self.seed, eval_set, key)), rules
            )
            for key in [*(row.key for row in run.rows()), NLL_ROW]
        }  # fmt: skip

    def table(self, eval_set: str) -> dict:
        """The Table-I table of every row and NLL on ``eval_set`` (:meth:`curves`' curves).

        It is :func:`ppl_ood.evaluation.tables.averted_table`'s: per row ``averted`` (%) at
        50-90 % autonomy, the ``thresholds`` that reach each level, ``below_zero`` (1 where the
        level is reached with beta < 0), the ``neutral`` (beta = 0) point, and ``random``, the
        random rule's crashes averted (1 - autonomy) per level.
        """
        from ppl_ood.evaluation.tables import averted_table

        return averted_table(self.curves(eval_set))

    def gains(
        self, eval_set: str, pairs: dict[str, tuple[str, str]], n_boot: int | None = None
    ) -> dict[str, dict]:
        """Each pair's gain on the mean over 50-90 % autonomy, with a bootstrap interval.

        Args:
            eval_set: The evaluated set.
            pairs: Name -> ``(row key, baseline row key)``, e.g. ``{"bbb": ("bbb+vae", "bbb")}``.
            n_boot: Bootstrap replicates (default ``N_BOOT`` at the full scale, 20 at tiny).

        Returns:
            Name -> ``{"gain", "low", "high"}`` in points, as :func:`band_gain_intervals`.
        """
        from ppl_ood.experiment.evaluate import row_rules
        from ppl_ood.experiment.tasks import read_result

        run = self.run()
        keys = sorted({k for pair in pairs.values() for k in pair})
        rows = {k: read_result(run.prediction(self.seed, eval_set, k)) for k in keys}
        n = self.pick(N_BOOT, 20) if n_boot is None else n_boot
        return band_gain_intervals(rows, row_rules(run), pairs, n_boot=n)

    def say(self, text: str) -> None:
        """Print prose that quotes numbers computed by the run."""
        print(text, flush=True)

    def claim(self, text: str, holds: bool, **values: Any) -> bool:
        """State a claim of the text; at the full scale it must hold.

        Args:
            text: The claim, in the words of the text.
            holds: Whether it holds on this run.
            **values: The numbers it rests on (recorded and printed).

        Returns:
            ``holds``.

        Raises:
            ClaimFailed: At the full scale (when :attr:`strict`), when the claim does not hold.
        """
        holds = bool(holds)
        shown = {k: _plain(v) for k, v in values.items()}
        self.claims.append({"claim": text, "holds": holds, "values": shown})
        mark = "holds" if holds else ("DOES NOT HOLD" if self.full else "not met (tiny scale)")
        print(f"[claim {mark}] {text}  {json.dumps(shown)}", flush=True)
        if self.full and self.strict and not holds:
            raise ClaimFailed(f"{self.name}: {text} does not hold: {shown}")
        return holds

    def figure_path(self, name: str) -> Path:
        """Where the figure ``name`` of this chapter is saved (a PNG), under :attr:`work_dir`."""
        return self.work_dir / "figures" / self.name / f"{name}.png"

    def show(self, fig, name: str) -> Path:
        """Save ``fig`` under the chapter's figure folder; show it inline in a notebook."""
        from ppl_ood.figures.common import save_figure

        return self.show_file(save_figure(fig, self.figure_path(name)))

    def show_file(self, path: str | Path) -> Path:
        """Show a PNG already written (inline in a notebook; its path otherwise)."""
        path = Path(path)
        if "ipykernel" in sys.modules:  # a notebook (make notebooks): show the saved image
            from IPython.display import Image, display

            display(Image(filename=str(path)))
        print(f"figure: {path}", flush=True)
        return path


#: Bootstrap replicates of :meth:`Tutorial.gains` at the full scale.
N_BOOT = 400


def band(curve) -> float:
    """Crashes averted (%) of a curve on the mean over the autonomy levels 50-90 % (Table I's)."""
    import numpy as np

    from ppl_ood.evaluation.curves import AUTONOMY_LEVELS

    return 100.0 * float(np.mean(curve.averted_at(AUTONOMY_LEVELS)))


def band_gain_intervals(
    rows: dict[str, dict],
    rules: dict[str, str],
    pairs: dict[str, tuple[str, str]],
    n_boot: int = N_BOOT,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, dict]:
    """Gains in crashes averted (points, mean over 50-90 %) with paired bootstrap intervals.

    Each row's curve is the experiment's (:func:`ppl_ood.experiment.evaluate.row_curve`, its
    rule swept over all its thresholds). A replicate draws N motions with replacement, the
    same ones for every row (the rows were evaluated on the same motions), and recomputes both
    curves of a pair: the interval says how much the gain would move with other test motions
    of the same environment, not with other training seeds. Replicates that draw no crash
    within 2 s are dropped.

    Args:
        rows: Row key -> its stored arrays (``collided`` (N, 16), ``index`` (N,) and what its
            rule consumes), all on the same motions.
        rules: Row key -> rule name (:func:`ppl_ood.experiment.evaluate.row_rules`).
        pairs: Name -> ``(row key, baseline row key)``.
        n_boot: Replicates.
        level: Confidence level of the percentile interval.
        seed: Seed of the resampling.

    Returns:
        Name -> ``{"gain": points, "low": points, "high": points, "replicates": kept}``.

    Raises:
        ValueError: When the rows cover different motions.
    """
    import numpy as np

    from ppl_ood.experiment.evaluate import resample_motions, row_curve

    keys = sorted({k for pair in pairs.values() for k in pair})
    index = rows[keys[0]]["index"]
    for k in keys:
        if not np.array_equal(rows[k]["index"], index):
            raise ValueError(f"rows: {k!r} covers other motions than {keys[0]!r}")
    n = len(index)
    used = {k: rows[k] for k in keys}

    def bands(idx: np.ndarray | None) -> dict[str, float]:
        drawn = used if idx is None else resample_motions(used, idx)
        return {k: band(row_curve(k, drawn[k], rules)) for k in keys}

    full = bands(None)
    rng = np.random.default_rng(seed)
    reps = []
    for _ in range(n_boot):
        try:
            reps.append(bands(rng.integers(0, n, n)))
        except ValueError:  # no crash within 2 s among the drawn motions
            continue
    alpha = (1.0 - level) / 2
    out = {}
    for name, (a, b) in pairs.items():
        d = np.array([r[a] - r[b] for r in reps])
        lo, hi = (np.quantile(d, [alpha, 1 - alpha]) if len(d) >= 2 else (np.nan, np.nan))
        out[name] = {"gain": full[a] - full[b], "low": float(lo), "high": float(hi),
                     "replicates": len(d)}  # fmt: skip
    return out


def source_of(obj: Any) -> str:
    """The source of a function or class, also of a class defined in a notebook cell.

    ``inspect.getsource`` finds a class through its module's file, which a notebook's
    ``__main__`` does not have (Python < 3.13); then the class is found in the source of the
    cell that defined its methods.
    """
    import ast
    import inspect
    import linecache

    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        if not inspect.isclass(obj):
            raise
    for member in vars(obj).values():
        code = getattr(getattr(member, "__func__", member), "__code__", None)
        if code is None:
            continue
        text = "".join(linecache.getlines(code.co_filename))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef) and node.name == obj.__name__:
                start = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                return "\n".join(text.splitlines()[start - 1 : node.end_lineno]) + "\n"
    raise OSError(f"source of {obj!r} not found")


def _plain(v: Any) -> Any:
    """A JSON-able copy of a claim's value (numpy scalars and arrays to Python numbers)."""
    import numpy as np

    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, (np.floating, float)):
        return round(float(v), 4)
    if isinstance(v, (np.integer, np.bool_)):
        return v.item()
    return v


def _prepared(run, seed: int = 0) -> bool:
    """Whether every stage of the tutorial's run is finished for ``seed`` (``config.json``).

    A cache made with other settings (an older tutorial preset) is not prepared: preparing it
    then says to remove it (:func:`prepare`).
    """
    from ppl_ood.experiment.config import RUN_IGNORED

    try:
        conf = run.read_config()
    except (OSError, ValueError):
        return False
    mine = {k: v for k, v in run.cfg.to_dict().items() if k not in RUN_IGNORED}
    return seed in conf.get("seeds", []) and conf.get("experiment") == mine


def prepare(scale: str = "full", root: str | Path | None = None, seed: int = 0) -> Path:
    """Generate, train and predict the tutorial's run for ``seed`` (each stage skips what is done).

    Returns:
        The run folder.
    """
    from ppl_ood.lock import output_lock

    tut = Tutorial("prepare", scale, Path(root) if root is not None else default_root(scale))
    run = tut._run_folder()
    with output_lock(run.root, "--dir", "the tutorial"):
        try:
            run.write_config()
        except ValueError as err:  # a cache of an older tutorial preset
            raise RuntimeError(
                f"the tutorial's cache {tut.root} was made with other settings ({err}); remove "
                f"it (rm -r {tut.root}) and rerun: the tutorial remakes it"
            ) from None
        run.data()
        run.train(seed)
        run.predict(seed)
        run.mark_done(seed)
    return run.root


_CURRENT: dict[str, Tutorial] = {}


@contextmanager
def _environment(**values: str):
    """Set environment variables for the block, then restore them."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _scale_from_env() -> str:
    scale = os.environ.get(ENV_SCALE, "full")
    if scale not in SCALES:
        raise ValueError(f"{ENV_SCALE}={scale!r}: use one of {', '.join(SCALES)}")
    return scale


def _seed_from_env() -> int:
    raw = os.environ.get(ENV_SEED, "0")
    if not raw.isdigit() or int(raw) > 10_000:
        raise ValueError(f"{ENV_SEED}={raw!r}: use a training seed 0..10000 (e.g. 1)")
    return int(raw)


def repository_root() -> Path | None:
    """The checkout this package was installed from (``pip install -e``), or None.

    The tutorial's cache and chapters are anchored there, so a notebook opened from
    ``tutorials/`` or ``runs/tutorial/notebooks/`` reads the same cached run as ``make tutorial``
    started at the top; an installed copy without the checkout falls back to the current folder.
    """
    root = Path(__file__).resolve().parents[1]
    return root if (root / "pyproject.toml").is_file() and (root / "tutorials").is_dir() else None


def _anchored(relative: str) -> Path:
    root = repository_root()
    return root / relative if root is not None else Path(relative)


def default_root(scale: str) -> Path:
    """The cache folder of a scale: ``runs/tutorial`` (full) or ``runs/tutorial-tiny``.

    Under the repository root (:func:`repository_root`) when the package is a checkout's.
    """
    return _anchored("runs/tutorial" if scale == "full" else "runs/tutorial-tiny")


def chapter(name: str) -> Tutorial:
    """The handle of chapter ``name`` (call it first in a chapter).

    The scale, the cache folder and the seed come from ``PPL_OOD_TUTORIAL_SCALE``,
    ``PPL_OOD_TUTORIAL_DIR`` and ``PPL_OOD_TUTORIAL_SEED`` (defaults: ``full``, the checkout's
    ``runs/tutorial``, 0); ``PPL_OOD_TUTORIAL_STRICT=0`` records failed claims without stopping.
    Pyro's parameter store is cleared, so chapters run one after the other in a process do not
    share parameters.
    """
    import pyro

    name = Path(name).stem
    if name not in CHAPTERS:
        raise ValueError(f"chapter: {name!r} is not in ppl_ood.tutorial.CHAPTERS; list it there")
    scale = _scale_from_env()
    root = Path(os.environ.get(ENV_DIR) or default_root(scale))
    strict = os.environ.get(ENV_STRICT, "1") != "0"
    pyro.clear_param_store()
    tut = Tutorial(name, scale, root, seed=_seed_from_env(), strict=strict)
    _CURRENT["last"] = tut
    return tut


def chapter_files(folder: str | Path | None = None) -> list[Path]:
    """The chapter files of ``folder`` in the order of :data:`CHAPTERS`.

    ``folder`` defaults to the checkout's ``tutorials/`` (:func:`repository_root`).

    Raises:
        ValueError: When a chapter file is not listed in :data:`CHAPTERS`, or a listed one is
            missing (the message names them).
    """
    folder = Path(folder) if folder is not None else _anchored("tutorials")
    found = sorted(p.stem for p in folder.glob("[0-9][0-9]_*.py"))
    unlisted = [f for f in found if f not in CHAPTERS]
    missing = [c for c in CHAPTERS if c not in found]
    if unlisted or missing:
        raise ValueError(
            f"{folder}: chapter files not in ppl_ood.tutorial.CHAPTERS: {unlisted}; listed but "
            f"missing: {missing}; list every chapter there, in order"
        )
    return [folder / f"{c}.py" for c in CHAPTERS]


def run_chapters(
    scale: str = "full",
    root: str | Path | None = None,
    folder: str | Path | None = None,
    only: list[str] | None = None,
    seed: int = 0,
    strict: bool = True,
) -> dict:
    """Run the chapters in order in this process; record seconds and claims per chapter.

    Args:
        scale: ``full`` or ``tiny``.
        root: The cache folder (default :func:`default_root`).
        folder: The chapters' folder (default the checkout's ``tutorials/``).
        only: Chapter names (or their number prefixes, ``"05"``) to run; None runs all.
        seed: The training seed of the models (:attr:`Tutorial.seed`).
        strict: Stop at the first claim that fails (at the full scale); else record it and go on.

    Returns:
        The record written to ``tutorial.json`` under the seed's folder
        (:attr:`Tutorial.work_dir`): per chapter its seconds and claims.

    Raises:
        ClaimFailed: When a claim fails at the full scale (the record so far is written).
    """
    from ppl_ood.atomic import write_json_atomic

    if scale not in SCALES:
        raise ValueError(f"scale (--scale): use one of {', '.join(SCALES)}, got {scale!r}")
    files = chapter_files(folder)
    if only:
        unknown = [o for o in only if not any(f.stem.startswith(o) for f in files)]
        if unknown:
            raise ValueError(f"only (--only): no chapter {unknown}; chapters: {list(CHAPTERS)}")
        files = [f for f in files if any(f.stem.startswith(o) for o in only)]
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= 10_000:
        raise ValueError(f"seed (--seed): use a training seed 0..10000, got {seed!r}")
    root = Path(root) if root is not None else default_root(scale)
    record_path = Tutorial("record", scale, root, seed=seed).work_dir / "tutorial.json"
    record: dict = {"scale": scale, "seed": seed, "chapters": {}}
    if record_path.is_file():
        try:
            prev = json.loads(record_path.read_text())
            if prev.get("scale") == scale and prev.get("seed", 0) == seed:
                record["chapters"] = dict(prev.get("chapters", {}))
        except (OSError, json.JSONDecodeError):
            pass  # a damaged record is rewritten
    t_all = time.perf_counter()
    env = {ENV_SCALE: scale, ENV_DIR: str(root), ENV_SEED: str(seed),
           ENV_STRICT: "1" if strict else "0"}  # fmt: skip
    with _environment(**env):
        for path in files:
            print(f"\n=== {path.stem} ===", flush=True)
            _CURRENT.pop("last", None)
            t0 = time.perf_counter()
            failed = None
            try:
                runpy.run_path(str(path), run_name="__main__")
            except ClaimFailed as e:
                failed = e
            seconds = time.perf_counter() - t0
            tut = _CURRENT.get("last")
            record["chapters"][path.stem] = {
                "seconds": round(seconds, 1),
                "claims": tut.claims if tut is not None else [],
                "failed": str(failed) if failed else None,
            }
            record["seconds"] = round(time.perf_counter() - t_all, 1)
            record_path.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(record_path, record)
            print(f"=== {path.stem}: {seconds:.1f} s ===", flush=True)
            if failed is not None:
                raise failed
    return record


#: The tag of a cell that holds an exercise's solution (``# %% tags=["solution"]``).
SOLUTION_TAG = "solution"
#: What a student version puts where solution cells were.
STUDENT_STUB = "# Your solution here. (The chapter's published page has one that runs.)"


def student_version(nb):
    """A copy of notebook ``nb`` without its solutions, for students.

    Every run of consecutive cells tagged :data:`SOLUTION_TAG` becomes one empty code cell
    (:data:`STUDENT_STUB`); outputs are cleared, so nothing of the answer shows.
    """
    import copy

    out = copy.deepcopy(nb)
    stub = {"cell_type": "code", "execution_count": None, "metadata": {}, "outputs": [],
            "source": STUDENT_STUB}  # fmt: skip
    cells, prev_solution = [], False
    for cell in out["cells"]:
        solution = SOLUTION_TAG in cell.get("metadata", {}).get("tags", [])
        if solution and not prev_solution:
            cells.append(type(cell)(copy.deepcopy(stub)))  # a NotebookNode stays one
        elif not solution:
            if cell["cell_type"] == "code":
                cell["outputs"], cell["execution_count"] = [], None
            cells.append(cell)
        prev_solution = solution
    out["cells"] = cells
    return out


#: The stylesheet the published pages share (nbconvert writes the same CSS into every page).
PAGES_CSS = "notebook.css"


def offline_page(html: str, nb: Any) -> str:
    r"""``html`` without the scripts nbconvert loads from the network where the page needs none.

    nbconvert's page loads require.js (for widgets) and MathJax (for TeX) from a CDN. A page
    with no widgets (``widgets`` in the notebook's metadata) and no TeX (``$`` or ``\(``
    in a Markdown cell) renders the same without them, and then opens offline and loads
    nothing from the network; a page that needs either keeps both. A page without a mermaid
    diagram also drops nbconvert's mermaid loader (about 420 lines of script that would look for
    one), which every page would otherwise repeat.

    Args:
        html: The exported page.
        nb: Its notebook (an ``nbformat.NotebookNode`` or the same as a dict).
    """
    import re

    def text(cell) -> str:  # a cell's source: a string, or a list of lines
        src = cell.get("source", "")
        return src if isinstance(src, str) else "".join(src)

    tex = any(c.get("cell_type") == "markdown" and ("$" in text(c) or "\\(" in text(c))
              for c in nb["cells"])  # fmt: skip
    if not any("mermaid" in text(c) for c in nb["cells"]):  # no diagram: no diagram loader
        html = re.sub(r'<script type="module">(?:(?!</script>).)*?\.jp-Mermaid.*?</script>\s*'
                      r"(<!-- End of mermaid configuration -->)?", "", html, flags=re.DOTALL)
    if tex or "widgets" in nb.get("metadata", {}):
        return html
    html = re.sub(r'<script src="https?://[^"]*">\s*</script>\n?', "", html)
    return re.sub(r"(<!-- Load mathjax -->\s*)?(<!-- MathJax configuration -->\s*)?"
                  r'<script type="text/x-mathjax-config">.*?</script>\s*'
                  r"(<!-- End of mathjax configuration -->)?", "", html, flags=re.DOTALL)


def share_stylesheet(html: str, folder: Path) -> str:
    """``html`` with the style blocks of its head moved into ``folder/PAGES_CSS``, linked.

    The first page writes the stylesheet; a page whose styles differ from it keeps its own
    inline, so nothing of a page's look is lost.
    """
    import re

    head, sep, body = html.partition("</head>")
    blocks = re.findall(r"<style[^>]*>.*?</style>", head, flags=re.DOTALL)
    if not sep or not blocks:
        return html
    css = "\n".join(re.sub(r"^<style[^>]*>|</style>$", "", b) for b in blocks)
    path = Path(folder) / PAGES_CSS
    if not path.is_file():
        from ppl_ood.atomic import write_text_atomic

        write_text_atomic(path, css)
    elif path.read_text() != css:
        return html
    for b in blocks:
        head = head.replace(b, "", 1)
    return head + f'<link rel="stylesheet" href="{PAGES_CSS}">\n' + sep + body


def notebooks(
    out: str | Path | None = None,
    folder: str | Path | None = None,
    execute: bool = True,
    timeout: int = 900,
    publish: str | Path | None = None,
) -> list[Path]:
    """Render every chapter to a notebook (jupytext) and run it (nbclient), at the full scale.

    Needs the ``tutorial`` extra (``pip install -e ".[tutorial]"``: jupytext, nbclient,
    ipykernel). The kernels run in the repository root (:func:`repository_root`, else the
    current folder), so they share the cached run of ``runs/tutorial`` with ``make tutorial``.

    Args:
        out: Folder of the ``.ipynb`` files (default ``runs/tutorial/notebooks``, anchored).
        folder: The chapters' folder (default the checkout's ``tutorials/``).
        execute: Run each notebook (else only convert).
        timeout: Seconds a cell may take.
        publish: A folder for the pages to read without running anything: each executed
            chapter as HTML with its figures inline (nbconvert), and a student version
            (:func:`student_version`) of every chapter with solution cells.

    Returns:
        The files written.
    """
    try:
        import jupytext
        from nbclient import NotebookClient
    except ImportError as e:
        raise RuntimeError(
            f"notebooks need the tutorial extra ({e.name} is missing): pip install -e "
            '".[tutorial]" (or make notebooks)'
        ) from None
    from ppl_ood.atomic import write_text_atomic

    if publish is not None:
        (Path(publish) / PAGES_CSS).unlink(missing_ok=True)  # rewritten by the first page
        try:
            from nbconvert import HTMLExporter
        except ImportError:
            raise RuntimeError(
                'publishing needs nbconvert (the tutorial extra): pip install -e ".[tutorial]"'
            ) from None
        publish = Path(publish)
        publish.mkdir(parents=True, exist_ok=True)
    out = Path(out) if out is not None else _anchored("runs/tutorial/notebooks")
    out.mkdir(parents=True, exist_ok=True)
    cwd = repository_root() or Path.cwd()
    written = []
    with _environment(**{ENV_SCALE: "full"}):  # the kernels inherit it
        for path in chapter_files(folder):
            nb = jupytext.read(path)
            if execute:
                print(f"running {path.stem} ...", flush=True)
                NotebookClient(nb, timeout=timeout, kernel_name="python3",
                               resources={"metadata": {"path": str(cwd)}}).execute()
            target = out / f"{path.stem}.ipynb"
            write_text_atomic(target, jupytext.writes(nb, fmt="ipynb"))
            written.append(target)
            if publish is None:
                continue
            if execute:
                html, _ = HTMLExporter().from_notebook_node(nb)
                html = share_stylesheet(offline_page(html, nb), publish)
                write_text_atomic(publish / f"{path.stem}.html", html)
                written.append(publish / f"{path.stem}.html")
            if any(SOLUTION_TAG in c.get("metadata", {}).get("tags", []) for c in nb.cells):
                student = publish / f"{path.stem}_student.ipynb"
                write_text_atomic(student, jupytext.writes(student_version(nb), fmt="ipynb"))
                written.append(student)
    return written


def seeds_record(records: dict[int, dict]) -> dict:
    """One claim record over training seeds: per chapter and claim, whether it held on each.

    Args:
        records: Seed -> that seed's ``tutorial.json`` record (:func:`run_chapters`).

    Returns:
        ``{"scale", "seeds", "chapters": {name: [{"claim", "held": {seed: bool},
        "values": {seed: values}}]}, "all_held"}``; a claim a seed did not state counts as not
        held there.
    """
    seeds = sorted(records)
    scales = {records[k].get("scale") for k in seeds}
    if len(scales) != 1:
        raise ValueError(f"records: of different scales {sorted(map(str, scales))}")
    chapters: dict[str, list[dict]] = {}
    for k in seeds:
        for name, c in records[k]["chapters"].items():
            claims = chapters.setdefault(name, [])
            for cl in c["claims"]:
                entry = next((e for e in claims if e["claim"] == cl["claim"]), None)
                if entry is None:
                    entry = {"claim": cl["claim"], "held": {}, "values": {}}
                    claims.append(entry)
                entry["held"][str(k)] = bool(cl["holds"]) and entry["held"].get(str(k), True)
                entry["values"][str(k)] = cl["values"]
    for claims in chapters.values():
        for e in claims:
            e["held"] = {str(k): e["held"].get(str(k), False) for k in seeds}
    every = all(all(e["held"].values()) for cl in chapters.values() for e in cl)
    return {"scale": scales.pop(), "seeds": seeds, "chapters": chapters, "all_held": every}


def seeds_markdown(record: dict) -> str:
    """The table of a claim record over seeds: per chapter, claims held on every seed."""
    seeds = record["seeds"]
    lines = [f"| chapter | claims | held on every seed ({', '.join(map(str, seeds))}) | "
             "not held on some seed |", "|:--|--:|--:|:--|"]  # fmt: skip
    for name, claims in record["chapters"].items():
        held = [e for e in claims if all(e["held"].values())]
        failed = [f"{e['claim']} (seeds {', '.join(k for k, v in e['held'].items() if not v)})"
                  for e in claims if not all(e["held"].values())]  # fmt: skip
        lines.append(f"| {name} | {len(claims)} | {len(held)} | {'; '.join(failed) or '–'} |")
    return "\n".join(lines)


def run_seeds(
    seeds: list[int], scale: str = "full", root: str | Path | None = None,
    folder: str | Path | None = None, only: list[str] | None = None,
) -> dict:  # fmt: skip
    """Run the chapters once per training seed (claims recorded, not stopping); combine them.

    Each seed runs in its own process (``python -m ppl_ood.tutorial --seed K --lax``), as
    ``make tutorial`` does, so that what a chapter registers or seeds in one seed's run (its
    own family, Pyro's parameters) does not reach the next. Each seed's cached run is prepared
    by the first chapter that needs it. The combined record (:func:`seeds_record`) is written
    to ``ROOT/claims_seeds.json``.

    Raises:
        RuntimeError: When a seed's run stops with an error (not a failed claim).
    """
    import subprocess

    from ppl_ood.atomic import write_json_atomic

    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds (--seeds): give distinct training seeds, got {seeds}")
    root = Path(root) if root is not None else default_root(scale)
    records = {}
    for k in seeds:
        cmd = [sys.executable, "-m", "ppl_ood.tutorial", "--scale", scale, "--dir", str(root),
               "--seed", str(k), "--lax"]  # fmt: skip
        if folder is not None:
            cmd += ["--chapters", str(folder)]
        if only:
            cmd += ["--only", *only]
        done = subprocess.run(cmd)
        if done.returncode != 0:
            raise RuntimeError(f"seeds (--seeds): the run of seed {k} stopped ({cmd})")
        path = Tutorial("record", scale, root, seed=k).work_dir / "tutorial.json"
        records[k] = json.loads(path.read_text())
    combined = seeds_record(records)
    write_json_atomic(root / "claims_seeds.json", combined)
    return combined


def summary_markdown(record: dict) -> str:
    """The per-chapter table (seconds, claims held / stated) of a ``tutorial.json`` record."""
    lines = ["| chapter | seconds | claims (held / stated) |", "|:--|--:|--:|"]
    for name, c in record["chapters"].items():
        held = sum(x["holds"] for x in c["claims"])
        lines.append(f"| {name} | {c['seconds']:.1f} | {held} / {len(c['claims'])} |")
    total = sum(c["seconds"] for c in record["chapters"].values())
    lines.append(f"| all | {total:.1f} | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m ppl_ood.tutorial [--scale full|tiny] [--only 05 ...] [--dir DIR]``."""
    ap = argparse.ArgumentParser(prog="python -m ppl_ood.tutorial", description=__doc__)
    ap.add_argument("--scale", default="full", choices=SCALES)
    ap.add_argument("--only", nargs="*", default=None, help="chapter names or number prefixes")
    ap.add_argument("--dir", default=None,
                    help="cache folder (default the checkout's runs/tutorial)")
    ap.add_argument("--chapters", default=None,
                    help="the chapters' folder (default the checkout's tutorials/)")
    ap.add_argument("--prepare", action="store_true", help="only build the cached run")
    ap.add_argument("--seed", type=int, default=0, help="training seed of the models (default 0)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, metavar="K",
                    help="run every chapter once per seed, claims recorded, not stopping; "
                         "writes claims_seeds.json (exit 1 if a claim fails on a seed)")
    ap.add_argument("--lax", action="store_true",
                    help="record a claim that does not hold and go on (default: stop)")
    ap.add_argument("--seeds-summary", default=None, metavar="JSON",
                    help="print the table of a claims_seeds.json record instead")
    ap.add_argument("--summary", default=None, metavar="JSON",
                    help="print the table of a tutorial.json record instead")
    ap.add_argument("--notebooks", default=None, metavar="OUT",
                    help="render and run every chapter as a notebook into OUT instead")
    ap.add_argument("--publish", default=None, metavar="DIR",
                    help="with --notebooks: also write each executed chapter as HTML and the "
                         "student versions of the exercises into DIR (docs/tutorial/pages)")
    a = ap.parse_args(argv)
    if a.summary:
        print(summary_markdown(json.loads(Path(a.summary).read_text())))
        return 0
    if a.seeds_summary:
        print(seeds_markdown(json.loads(Path(a.seeds_summary).read_text())))
        return 0
    if a.prepare:
        print(f"tutorial: run folder {prepare(a.scale, a.dir, a.seed)}")
        return 0
    if a.seeds:
        try:
            combined = run_seeds(a.seeds, a.scale, a.dir, a.chapters, a.only)
        except (RuntimeError, ValueError) as e:
            print(f"tutorial: {e}", file=sys.stderr)
            return 2
        print("\n" + seeds_markdown(combined))
        return 0 if combined["all_held"] else 1
    if a.notebooks:
        try:
            for path in notebooks(a.notebooks, a.chapters, publish=a.publish):
                print(f"notebook: {path}")
        except (RuntimeError, ValueError) as e:
            print(f"tutorial: {e}", file=sys.stderr)
            return 2
        return 0
    try:
        record = run_chapters(a.scale, a.dir, a.chapters, a.only, seed=a.seed,
                              strict=not a.lax)
    except ClaimFailed as e:
        print(f"tutorial: a claim failed: {e}", file=sys.stderr)
        return 1
    except ValueError as e:
        print(f"tutorial: {e}", file=sys.stderr)
        return 2
    print("\n" + summary_markdown(record))
    return 0


if __name__ == "__main__":
    # The chapters import ppl_ood.tutorial: run that module's main, not this __main__ copy, so
    # that the claims the chapters record are the ones this runner reads.
    from ppl_ood.tutorial import main as _main

    raise SystemExit(_main())
