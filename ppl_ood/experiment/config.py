"""One experiment of the paper end to end: generate -> train -> predict -> evaluate -> report.

An experiment is a TOML file (``ppl_ood/experiment/presets/<name>.toml``, or a user's own path):

- ``[experiment]``: name, description, scenario, training and test environments, ``plugins``
  (modules imported before anything else, where user families / encoders / rules register);
- ``[common]``: settings shared by all presets; ``[presets.<P>]`` overrides them per preset;
- ``[vae]``: the VAE (``likelihood``, ``pixel_scale``, ``latent_dim``, ``kl_weight``,
  ``decode``, ``epochs``, ``init_log_scale``);
- ``[families.<name>]``: constructor options of a family (``num_members`` of ``bootstrap``,
  ``prior`` of ``bbb``, a plugin family's own) and optionally its decision ``rule``;
- ``[encoders.<name>]``: where an encoder posterior is evaluated (``families``, ``motions``,
  ``batch``) and its own options (``num_chains``, ``warmup_steps`` of ``mcmc``).

The tables ``vae``, ``families`` and ``encoders`` may also appear inside a preset
(``[presets.quick.vae]``), overriding key by key. Every unknown key is an error that names it,
and every value is checked when the file is loaded, before any stage: numbers finite, counts
within :data:`SETTING_BOUNDS`, :data:`VAE_BOUNDS` (and the VAE's own,
:func:`ppl_ood.models.validate.validate_vae_config`), :data:`ENCODER_SETTING_BOUNDS` and, for
the options of families and encoders, :data:`OPTION_COUNT_BOUNDS`, :data:`OPTION_POSITIVE`,
:data:`OPTION_FRACTIONS` and the types of the constructor's defaults; an encoder's record or cache
folder must be a folder (or not exist yet).
:func:`load_experiment` resolves one preset into a frozen :class:`ExperimentConfig`;
:func:`ppl_ood.experiment.reproduce` runs it into a run folder, stage by stage:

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

Every file is written atomically, so a killed run loses only the task in flight; rerunning the same
command resumes (docs/architecture.md, "Files a run writes"). Training and prediction tasks run in
worker processes with one torch thread each (two threads of a loaded 2-core machine were 2-4x
slower), through :mod:`ppl_ood.parallel`.

The seeds: the data are generated once with ``data_seed`` (one data set, as in the paper); seed
``s`` of ``--seeds N`` (s = 0..N-1) seeds the training/validation split, model initialisation,
minibatch order and Monte Carlo sampling. Evaluated motions are a seeded random subset
(``data_seed``) of each test environment, and of the held-out validation motions of the training
environments (the appendix's "training environment" table; these motions were used only for
early stopping, never fitted).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from ppl_ood.config import unknown_name
from ppl_ood.data.checks import MAX_MOTIONS  # the most motions per environment

#: Folder of the builtin experiment configs.
EXPERIMENTS_DIR = Path(__file__).parent / "presets"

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
        families: Predictor families (registered names), each evaluated with every encoder.
        encoders: Encoder posteriors (registered names) evaluated per family; ``none`` is the
            predictor alone (the "without VAE" rows).
        predictor_epochs: Predictor training epochs.
        batch_size: Minibatch size.
        lr: Adam learning rate.
        patience: Early-stopping patience in epochs.
        recon_families: Families also trained on VAE reconstructions of the training images.
        recon_mode: How those see the reconstructions (:data:`ppl_ood.workflow.RECON_MODES`):
            ``frozen`` (default), one sampled reconstruction per training image drawn before
            training; ``fresh``, a new one of each minibatch image at every step (not for
            ensembles).
        samples: Monte Carlo samples S per decision (the paper: 100).
        ttc: Time-to-collision method (:class:`ppl_ood.evaluation.ttc.TTCMethod`).
        test_motions: Motions evaluated per test environment (a seeded subset).
        train_eval_motions: Held-out training-environment motions evaluated.
        nll_samples: Importance samples K of the VAE's NLL of each x*.
        recon_images: Images per group in the reconstruction figure.
        latent_images: Images per group in the latent map (x ``latent_samples`` points each).
        latent_samples: Latent samples per image in the latent map (the paper: 10).
        drive_envs: Environments of the drive figure (empty: no drive figure).
        drive_steps: Decisions per drive.
        plugins: Modules imported first (user code registering its parts).
        precision: ``fp32`` (default), ``bf16`` or ``auto`` (bf16 prediction only where the
            hardware has native bf16, training fp32): the arithmetic of training and prediction
            (:class:`~ppl_ood.inference.precision.Precision`; ``reproduce --precision``).
        device: ``cpu`` (default), ``cuda`` or ``auto``: where training and prediction run
            (:mod:`ppl_ood.inference.device`; ``reproduce --device``); not part of the run's
            identity (predictions off the CPU are, through their requests).
        backend: ``local`` (default) or ``ray``: the engine of the run's tasks
            (:mod:`ppl_ood.parallel`; ``reproduce --backend``); not part of the run's identity.
        ray_address: The Ray cluster (``HOST:PORT``) with ``backend = "ray"``; empty starts a
            local Ray (``reproduce --ray-address``).
        vae: The ``[vae]`` table, resolved (:data:`VAE_DEFAULTS` filled in).
        family_options: ``[families.<name>]`` tables: constructor options and ``rule``.
        encoder_options: ``[encoders.<name>]`` tables: ``families``, ``motions``, ``batch`` and
            the encoder's own options.
        scenarios_dirs: Extra folders of scenario TOML files (``[experiment] scenarios_dirs``,
            relative to the experiment file, and ``--scenarios-dir``); not part of the run's
            identity (the environments' contents are, through the data's config hash).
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
    recon_images: int
    latent_images: int
    latent_samples: int
    encoders: tuple[str, ...] = ("none", "amortized")
    drive_envs: tuple[str, ...] = ()
    drive_steps: int = 0
    plugins: tuple[str, ...] = ()
    precision: str = "fp32"
    recon_mode: str = "frozen"
    device: str = field(default="cpu", compare=False)
    backend: str = field(default="local", compare=False)
    ray_address: str = field(default="", compare=False)
    vae: dict = field(default_factory=dict)
    family_options: dict = field(default_factory=dict)
    encoder_options: dict = field(default_factory=dict)
    scenarios_dirs: tuple[str, ...] = field(default=(), compare=False)
    source: str = field(default="", compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @property
    def eval_sets(self) -> tuple[str, ...]:
        """The evaluated sets: every test environment, then ``"train"``."""
        return (*self.test_envs, TRAIN_SET)

    def vae_config(self) -> dict[str, Any]:
        """Constructor options of the VAE (``[vae]`` without ``decode`` and ``epochs``)."""
        return {k: v for k, v in self.vae.items() if k not in ("decode", "epochs")}

    def family_kwargs(self, family: str) -> dict[str, Any]:
        """Constructor options of ``family`` (its ``[families.<name>]`` table without ``rule``)."""
        return {k: v for k, v in self.family_options.get(family, {}).items() if k != "rule"}

    def encoder_setting(self, encoder: str) -> dict[str, Any]:
        """Where ``encoder`` is evaluated: ``families`` (tuple), ``motions`` (0: all), ``batch``."""
        t = self.encoder_options.get(encoder, {})
        return {
            "families": tuple(t.get("families", self.families)),
            "motions": int(t.get("motions", 0)),
            "batch": int(t.get("batch", DEFAULT_PREDICT_BATCH)),
        }

    def encoder_kwargs(self, encoder: str) -> dict[str, Any]:
        """The encoder's own options (its table without the experiment keys)."""
        t = self.encoder_options.get(encoder, {})
        return {k: v for k, v in t.items() if k not in ENCODER_EXPERIMENT_KEYS}


#: Settings added after run folders were first made, with the value such a run used: a stored
#: config without one is read with it (``RunLayout.read_config``), so the run still matches.
ADDED_SETTINGS: dict[str, Any] = {"recon_mode": "frozen"}
#: The same for keys of the ``[vae]`` table (``init_log_scale``: the VAE's default then).
ADDED_VAE_SETTINGS: dict[str, Any] = {"init_log_scale": -3.0}

#: The ``[vae]`` keys and their defaults (``ppl_ood.models.vae.VAE``'s, plus decode and epochs).
VAE_DEFAULTS: dict[str, Any] = {
    "likelihood": "discretized_logistic",
    "pixel_scale": "channel",
    "latent_dim": 32,
    "kl_weight": 1.0,
    "decode": "sample",
    "epochs": 10,
    "init_log_scale": -3.0,
}

#: Keys of an ``[encoders.<name>]`` table that the experiment reads (the rest go to the encoder).
ENCODER_EXPERIMENT_KEYS = ("families", "motions", "batch")

#: Motions per prediction call unless an encoder's table says ``batch``.
DEFAULT_PREDICT_BATCH = 32

#: ``(lowest, highest)`` of every numeric setting, checked when the file is loaded (before the
#: data stage), so that a slip (``motions = 10^12``, ``nll_samples = 10^9``) is refused at once
#: instead of running out of memory or for hours. Each bound is far beyond the presets.
SETTING_BOUNDS: dict[str, tuple[float, float]] = {
    "motions": (1, MAX_MOTIONS),
    "data_seed": (0, 2**63 - 1),
    "val_fraction": (0.0, 1.0),  # and strictly inside: see validate()
    "predictor_epochs": (1, 10_000),
    "batch_size": (1, 65_536),
    "lr": (0.0, 1.0),  # and > 0
    "patience": (1, 10_000),
    "samples": (2, 10_000),
    "test_motions": (2, MAX_MOTIONS),
    "train_eval_motions": (2, MAX_MOTIONS),
    "nll_samples": (1, 10_000),
    "recon_images": (0, 100),
    "latent_images": (0, 1_000),
    "latent_samples": (0, 100),
    "drive_steps": (0, 100_000),
}

#: The most points of the latent map (``latent_images * latent_samples`` per group): its t-SNE
#: holds a matrix of every pair.
MAX_LATENT_POINTS = 5_000

#: ``(lowest, highest)`` of the ``[vae]`` counts (``latent_dim`` is bounded by
#: :func:`ppl_ood.models.validate.validate_vae_config`).
VAE_BOUNDS: dict[str, tuple[int, int]] = {"epochs": (1, 10_000)}

#: ``(lowest, highest)`` of the ``motions`` and ``batch`` of an ``[encoders.<name>]`` table.
ENCODER_SETTING_BOUNDS: dict[str, tuple[int, int]] = {"motions": (0, MAX_MOTIONS),
                                                      "batch": (1, 65_536)}  # fmt: skip

#: Bounds of the counts among the family and encoder options, by option name, whichever part
#: takes them (a plugin's option of the same name too): ``(lowest, highest)``.
OPTION_COUNT_BOUNDS: dict[str, tuple[int, int]] = {
    "num_members": (1, 100),
    "num_chains": (1, 64),
    "warmup_steps": (0, 100_000),
    "draws_per_chain": (1, 100_000),
    "num_particles": (1, 100_000),
    "mode_steps": (0, 100_000),
    "newton_steps": (0, 100),
    "num_starts": (1, 1_000),
    "num_moves": (0, 1_000),
    "final_moves": (0, 1_000),
    "leapfrog_steps": (1, 1_000),
    "max_leapfrog": (1, 1_000),
    "max_tree_depth": (1, 16),
    "max_temperatures": (1, 10_000),
    "latent_dim": (1, 1_024),
}

#: Family and encoder options that must be finite and > 0 (scales, weights, step sizes).
OPTION_POSITIVE = (
    "prior_scale",
    "init_scale",
    "kl_weight",
    "temperature",
    "mixture_sigma1",
    "mixture_sigma2",
    "reference_scale",
    "step_size",
    "trajectory_length",
)

#: Family and encoder options that must lie strictly between 0 and 1.
OPTION_FRACTIONS = ("mixture_pi", "init_rate", "ess_target", "target_accept")

#: Keys of the ``[experiment]`` table.
HEAD_KEYS = (
    "name",
    "description",
    "scenario",
    "train_envs",
    "test_envs",
    "plugins",
    "scenarios_dirs",
)
TABLES = ("vae", "families", "encoders")
SETTINGS = {f.name: f for f in dataclasses.fields(ExperimentConfig)}

#: Settings that do not change what a run computes: left out of its ``config.json`` match.
RUN_IGNORED = ("source", "scenarios_dirs", "device", "backend", "ray_address")
SETTING_NAMES = tuple(
    n
    for n in SETTINGS
    if n not in (*HEAD_KEYS, "preset", "source", "vae", "family_options", "encoder_options")
)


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
