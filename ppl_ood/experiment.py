"""One experiment of the paper end to end: generate -> train -> predict -> evaluate -> report.

An experiment is a TOML file (``ppl_ood/experiments/<name>.toml``, or a user's own path): the
scenario, its training and test environments, settings shared by all presets (``[common]``) and
named presets (``[presets.quick]``, ``[presets.paper]``) that override them. :func:`load_experiment`
resolves one preset into a frozen :class:`ExperimentConfig`; :func:`reproduce` runs it into a run
folder, stage by stage:

========  ================================================  ===================================
stage     writes (under ``OUT``)                            skipped when
========  ================================================  ===================================
config    ``config.json`` (resolved config, seeds, versions)  never; refuses another config
data      ``data/<scenario>/<env>.h5`` (+ shards)           each shard's seed, size, hash match
train     ``seed_<s>/checkpoints/<model>/``                 model config, training settings and
                                                            data checksums match
predict   ``seed_<s>/predictions/<set>/<row>.h5``           the file holds the same request
drives    ``drives/<env>.h5``                               the file holds the same request
report    ``metrics.json``, ``metrics.csv``, ``table.md``,  never (cheap; reads the files above)
          ``figures/*.png``
========  ================================================  ===================================

Every file is written atomically, so a killed run loses only the task in flight; rerunning the
same command resumes (DESIGN "Files a run writes"). Training and prediction tasks run in worker
processes with one torch thread each (DESIGN, measured facts), through :mod:`ppl_ood.parallel`.

The seeds: the data are generated once with ``data_seed`` (one data set, as in the paper); seed
``s`` of ``--seeds N`` (s = 0..N-1) seeds the training/validation split, model initialisation,
minibatch order and Monte Carlo sampling. Evaluated motions are a seeded random subset
(``data_seed``) of each test environment, and of the held-out validation motions of the training
environments (the appendix's "training environment" table; these motions were used only for
early stopping, never fitted).
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from ppl_ood.config import choose, unknown_name

#: Folder of the builtin experiment configs.
EXPERIMENTS_DIR = Path(__file__).parent / "experiments"

#: The evaluation set name of the training environments' held-out motions.
TRAIN_SET = "train"


class Preset(str, Enum):
    """The builtin presets of every experiment config."""

    QUICK = "quick"
    """The whole experiment in at most 15 minutes on 2 cores (fewer motions/epochs/samples)."""

    PAPER = "paper"
    """Paper scale: 30,000 motions per environment, 100 Monte Carlo samples."""


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment at one preset, fully resolved (every field has a value).

    Attributes:
        name: Experiment name (``textures``, ``obstacles``, ``building`` or a file's stem).
        preset: The preset's name.
        description: One line.
        scenario: Scenario name (``ppl-ood scenarios``).
        train_envs: Environments the models are trained on.
        test_envs: Out-of-distribution test environments (each evaluated on its own).
        motions: Motions generated per environment.
        data_seed: Seed of the data and of the evaluated subsets.
        val_fraction: Held-out share of the training motions (early stopping; ``train`` set).
        families: Predictor families, each evaluated with and without the VAE.
        members: Bootstrap ensemble members K.
        vae_epochs: VAE training epochs.
        predictor_epochs: Predictor training epochs.
        batch_size: Minibatch size.
        lr: Adam learning rate.
        patience: Early-stopping patience in epochs.
        recon_families: Families also trained on VAE reconstructions of the training images.
        samples: Monte Carlo samples S per decision (the paper: 100).
        ttc: Time-to-collision method (:class:`ppl_ood.risk.TTCMethod`).
        test_motions: Motions evaluated per test environment (a seeded subset).
        train_eval_motions: Held-out training-environment motions evaluated.
        nll_samples: Importance samples K of the VAE's NLL of each x*.
        mcmc_family: The family of the MCMC-encoder row (empty: no MCMC row).
        mcmc_motions: Motions of each evaluated set given the MCMC encoder (0: none).
        mcmc_chains: MCMC chains per image.
        mcmc_warmup: MCMC warm-up steps.
        recon_images: Images per group in the reconstruction figure.
        latent_images: Images per group in the latent map (x ``latent_samples`` points each).
        latent_samples: Latent samples per image in the latent map (the paper: 10).
        drive_envs: Environments of the drive figure (empty: no drive figure).
        drive_steps: Decisions per drive.
        source: The TOML file it came from.
    """

    name: str
    preset: str
    description: str
    scenario: str
    train_envs: tuple[str, ...]
    test_envs: tuple[str, ...]
    motions: int
    data_seed: int
    val_fraction: float
    families: tuple[str, ...]
    members: int
    vae_epochs: int
    predictor_epochs: int
    batch_size: int
    lr: float
    patience: int
    recon_families: tuple[str, ...]
    samples: int
    ttc: str
    test_motions: int
    train_eval_motions: int
    nll_samples: int
    mcmc_family: str
    mcmc_motions: int
    mcmc_chains: int
    mcmc_warmup: int
    recon_images: int
    latent_images: int
    latent_samples: int
    drive_envs: tuple[str, ...] = ()
    drive_steps: int = 0
    source: str = field(default="", compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples as lists)."""
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @property
    def eval_sets(self) -> tuple[str, ...]:
        """The evaluated sets: every test environment, then ``"train"``."""
        return (*self.test_envs, TRAIN_SET)


_HEAD = ("name", "description", "scenario", "train_envs", "test_envs")
_SETTINGS = {f.name: f for f in dataclasses.fields(ExperimentConfig)}
_SETTING_NAMES = tuple(n for n in _SETTINGS if n not in (*_HEAD, "preset", "source"))


def list_experiments() -> list[str]:
    """Names of the builtin experiments."""
    return sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.toml"))


def experiment_path(name: str | Path) -> Path:
    """The TOML file of a builtin experiment name, or ``name`` itself if it is a ``.toml`` path.

    Raises:
        ValueError: On an unknown name (the message lists the builtin ones).
        FileNotFoundError: If a ``.toml`` path does not exist.
    """
    s = str(name)
    if s.endswith(".toml"):
        path = Path(s)
        if not path.is_file():
            raise FileNotFoundError(f"experiment: no such file {s!r}; pass a name or a .toml path")
        return path
    if s not in list_experiments():
        raise unknown_name("experiment", s, list_experiments())
    return EXPERIMENTS_DIR / f"{s}.toml"


def _coerce(key: str, value: Any, where: str) -> Any:
    kind = _SETTINGS[key].type
    if "tuple" in str(kind):
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{where}: key {key!r} must be a list of names, got {value!r}")
        return tuple(value)
    if kind in ("int", int):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{where}: key {key!r} must be an integer >= 0, got {value!r}")
        return value
    if kind in ("float", float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: key {key!r} must be a number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ValueError(f"{where}: key {key!r} must be a string, got {value!r}")
    return value


def load_experiment(
    name: str | Path, preset: str = Preset.QUICK.value, overrides: dict | None = None
) -> ExperimentConfig:
    """Resolve one preset of an experiment config.

    Args:
        name: A builtin experiment name (:func:`list_experiments`) or a ``.toml`` path.
        preset: A preset of that file (builtin files have ``quick`` and ``paper``).
        overrides: Settings to override last (e.g. ``{"test_motions": 50}`` in tests).

    Returns:
        The :class:`ExperimentConfig`.

    Raises:
        ValueError: On an unknown experiment, preset, key, family, environment, TTC method, or a
            value of the wrong type (the message names the file and the key).
    """
    path = experiment_path(name)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e}); fix the file") from None
    unknown = sorted(set(doc) - {"experiment", "common", "presets"})
    if unknown:
        raise ValueError(
            f"{path}: unknown table(s) {unknown}; use [experiment], [common], [presets.*]"
        )
    head = doc.get("experiment", {})
    presets = doc.get("presets", {})
    if preset not in presets:
        raise unknown_name("preset", preset, sorted(presets))
    values: dict[str, Any] = {}
    for where, table, allowed in (
        (f"{path} [experiment]", head, _HEAD),
        (f"{path} [common]", doc.get("common", {}), _SETTING_NAMES),
        (f"{path} [presets.{preset}]", presets[preset], _SETTING_NAMES),
        ("overrides", overrides or {}, _SETTING_NAMES),
    ):
        for key, value in table.items():
            if key not in allowed:
                raise ValueError(f"{where}: unknown key {key!r}; valid keys: {', '.join(allowed)}")
            values[key] = _coerce(key, value, where)
    missing = [n for n in (*_HEAD, *_SETTING_NAMES) if n not in values and _is_required(n)]
    if missing:
        raise ValueError(f"{path} (preset {preset!r}): missing key(s) {missing}")
    cfg = ExperimentConfig(preset=preset, source=str(path), **values)
    _validate(cfg)
    return cfg


def _is_required(name: str) -> bool:
    f = _SETTINGS[name]
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _validate(cfg: ExperimentConfig) -> None:
    from ppl_ood.models.families import FamilyName
    from ppl_ood.risk import TTCMethod
    from ppl_ood.sim.scenarios import get_env

    where = f"{cfg.source} (preset {cfg.preset!r})"
    for fam in (
        *cfg.families,
        *cfg.recon_families,
        *([cfg.mcmc_family] if cfg.mcmc_family else []),
    ):
        choose(FamilyName, fam, f"{where}: family")
    bad = [f for f in cfg.recon_families if f not in cfg.families]
    if bad or (cfg.mcmc_family and cfg.mcmc_family not in cfg.families):
        raise ValueError(
            f"{where}: recon_families and mcmc_family must be among families {cfg.families}"
        )
    choose(TTCMethod, cfg.ttc, f"{where}: ttc")
    if not cfg.train_envs or not cfg.test_envs:
        raise ValueError(f"{where}: train_envs and test_envs must name at least one environment")
    for env in {*cfg.train_envs, *cfg.test_envs, *cfg.drive_envs}:
        get_env(cfg.scenario, env)  # an unknown scenario or environment lists the valid ones
    overlap = sorted(set(cfg.train_envs) & set(cfg.test_envs))
    if overlap or TRAIN_SET in cfg.test_envs:
        raise ValueError(
            f"{where}: test_envs must be other environments than train_envs (and not named "
            f"{TRAIN_SET!r}, the held-out training set); shared: {overlap or [TRAIN_SET]}"
        )
    positive = (
        "motions",
        "vae_epochs",
        "predictor_epochs",
        "batch_size",
        "samples",
        "members",
        "patience",
        "nll_samples",
        "mcmc_chains",
    )
    for key in positive:
        if getattr(cfg, key) < 1:
            raise ValueError(f"{where}: {key} must be >= 1, got {getattr(cfg, key)}")
    if cfg.samples < 2:
        raise ValueError(f"{where}: samples must be >= 2 (a standard deviation needs two)")
    if not 0.0 < cfg.val_fraction < 1.0:
        raise ValueError(f"{where}: val_fraction must be in (0, 1), got {cfg.val_fraction}")
    if min(cfg.test_motions, cfg.train_eval_motions) < 2:
        raise ValueError(f"{where}: test_motions and train_eval_motions must be >= 2")


def reproduce(
    cfg: ExperimentConfig,
    out: str | Path,
    seeds: int = 1,
    workers: int = 2,
    progress: bool = True,
) -> dict:
    """Run (or resume) the experiment into ``out`` and write its report.

    Args:
        cfg: The resolved experiment (:func:`load_experiment`).
        out: The run folder.
        seeds: Number of training seeds (0..seeds-1); tables show their mean and a bootstrap
            interval over seeds when >= 2.
        workers: Worker processes for generation, training and prediction.
        progress: Show tqdm bars.

    Returns:
        The report (what ``metrics.json`` holds).

    Raises:
        ValueError: On bad arguments, or if ``out`` holds a run of another config.
    """
    from ppl_ood.experiment_report import write_report
    from ppl_ood.experiment_run import Run

    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds (--seeds): must be a positive integer, got {seeds!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers (--workers): must be a positive integer, got {workers!r}")
    run = Run(cfg, Path(out), workers=workers, progress=progress)
    run.write_config()
    run.data()
    for seed in range(seeds):
        run.train(seed)
        run.predict(seed)
    run.drives()
    return write_report(run)
