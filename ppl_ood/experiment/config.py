"""One experiment of the paper end to end: generate -> train -> predict -> evaluate -> report.

An experiment is a TOML file (``ppl_ood/experiment/presets/<name>.toml``, or a user's own path):

- ``[experiment]``: name, description, scenario, training and test environments, ``plugins``
  (modules imported before anything else, where user families / encoders / rules register);
- ``[common]``: settings shared by all presets; ``[presets.<P>]`` overrides them per preset;
- ``[vae]``: the VAE (``likelihood``, ``pixel_scale``, ``latent_dim``, ``kl_weight``,
  ``decode``, ``epochs``);
- ``[families.<name>]``: constructor options of a family (``num_members`` of ``bootstrap``,
  ``prior`` of ``bbb``, a plugin family's own) and optionally its decision ``rule``;
- ``[encoders.<name>]``: where an encoder posterior is evaluated (``families``, ``motions``,
  ``batch``) and its own options (``num_chains``, ``warmup_steps`` of ``mcmc``).

The tables ``vae``, ``families`` and ``encoders`` may also appear inside a preset
(``[presets.quick.vae]``), overriding key by key. Every unknown key is an error that names it.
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

import copy
import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from ppl_ood.config import choose, unknown_name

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


#: The ``[vae]`` keys and their defaults (``ppl_ood.models.vae.VAE``'s, plus decode and epochs).
VAE_DEFAULTS: dict[str, Any] = {
    "likelihood": "discretized_logistic",
    "pixel_scale": "channel",
    "latent_dim": 32,
    "kl_weight": 1.0,
    "decode": "sample",
    "epochs": 10,
}

#: Keys of an ``[encoders.<name>]`` table that the experiment reads (the rest go to the encoder).
ENCODER_EXPERIMENT_KEYS = ("families", "motions", "batch")

#: Motions per prediction call unless an encoder's table says ``batch``.
DEFAULT_PREDICT_BATCH = 32

_HEAD = ("name", "description", "scenario", "train_envs", "test_envs", "plugins", "scenarios_dirs")
_TABLES = ("vae", "families", "encoders")
_SETTINGS = {f.name: f for f in dataclasses.fields(ExperimentConfig)}
_SETTING_NAMES = tuple(
    n
    for n in _SETTINGS
    if n not in (*_HEAD, "preset", "source", "vae", "family_options", "encoder_options")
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


def _merge_tables(doc: dict, preset_table: dict, path: Path, preset: str) -> dict[str, dict]:
    """The ``vae``/``families``/``encoders`` tables: top level, then the preset's, key by key."""
    out: dict[str, dict] = {}
    for name in _TABLES:
        base = copy.deepcopy(doc.get(name, {}))
        over = preset_table.get(name, {})
        for where, t in ((f"{path} [{name}]", base), (f"{path} [presets.{preset}.{name}]", over)):
            if not isinstance(t, dict):
                raise ValueError(f"{where}: must be a table, got {t!r}")
            if name != "vae":
                for sub, v in t.items():
                    if not isinstance(v, dict):
                        raise ValueError(
                            f"{where}: {sub!r} must be a table [{name}.{sub}], got {v!r}"
                        )
        if name == "vae":
            base |= over
        else:
            for sub, v in over.items():
                base.setdefault(sub, {}).update(v)
        out[name] = base
    return out


def load_experiment(
    name: str | Path,
    preset: str = Preset.QUICK.value,
    overrides: dict | None = None,
    scenarios_dirs: list[str | Path] | None = None,
) -> ExperimentConfig:
    """Resolve one preset of an experiment config.

    The experiment's ``plugins`` are imported first (the user chose them by writing them), so
    that their families, encoders and rules can be named.

    Args:
        name: A builtin experiment name (:func:`list_experiments`) or a ``.toml`` path.
        preset: A preset of that file (builtin files have ``quick`` and ``paper``).
        overrides: Settings to override last (e.g. ``{"test_motions": 50}`` in tests); the keys
            ``vae``, ``families`` and ``encoders`` take tables merged key by key.
        scenarios_dirs: More folders of scenario files (``reproduce --scenarios-dir``), after
            the file's own ``scenarios_dirs``.

    Returns:
        The :class:`ExperimentConfig`.

    Raises:
        ValueError: On an unknown experiment, preset, key, family, encoder, rule, option,
            environment, TTC method, or a value of the wrong type (the message names the file
            and the key).
    """
    from ppl_ood.registry import load_plugins

    path = experiment_path(name)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e}); fix the file") from None
    unknown = sorted(set(doc) - {"experiment", "common", "presets", *_TABLES})
    if unknown:
        raise ValueError(
            f"{path}: unknown table(s) {unknown}; use [experiment], [common], [vae], "
            "[families.*], [encoders.*], [presets.*]"
        )
    head = doc.get("experiment", {})
    presets = doc.get("presets", {})
    if preset not in presets:
        raise unknown_name("preset", preset, sorted(presets))
    over = dict(overrides or {})
    preset_table = dict(presets[preset])
    # In a preset (and in overrides) "families" / "encoders" are the list when a list and the
    # option tables when a table (TOML cannot hold both under one key of one table).
    preset_tables = {
        k: preset_table.pop(k) for k in _TABLES if isinstance(preset_table.get(k), dict)
    }
    tables = _merge_tables(doc, preset_tables, path, preset)
    over_tables = {k: over.pop(k) for k in _TABLES if isinstance(over.get(k), dict)}
    tables = _merge_tables(tables, over_tables, Path("overrides"), preset)
    values: dict[str, Any] = {}
    for where, table, allowed in (
        (f"{path} [experiment]", head, _HEAD),
        (f"{path} [common]", doc.get("common", {}), _SETTING_NAMES),
        (f"{path} [presets.{preset}]", preset_table, _SETTING_NAMES),
        ("overrides", over, _SETTING_NAMES),
    ):
        for key, value in table.items():
            if key not in allowed:
                raise ValueError(f"{where}: unknown key {key!r}; valid keys: {', '.join(allowed)}")
            values[key] = _coerce(key, value, where)
    missing = [n for n in (*_HEAD, *_SETTING_NAMES) if n not in values and _is_required(n)]
    if missing:
        raise ValueError(f"{path} (preset {preset!r}): missing key(s) {missing}")
    load_plugins(values.get("plugins", ()), f"{path} [experiment] plugins")
    dirs = [str((path.parent / d).resolve()) for d in values.pop("scenarios_dirs", ())]
    for d in scenarios_dirs or []:
        if not Path(d).is_dir():
            raise FileNotFoundError(
                f"--scenarios-dir: {d} is not a folder; pass a folder of scenario *.toml files"
            )
        dirs.append(str(Path(d).resolve()))
    values["scenarios_dirs"] = tuple(dirs)
    vae = _resolve_vae(tables["vae"], f"{path} [vae]")
    cfg = ExperimentConfig(
        preset=preset,
        source=str(path),
        vae=vae,
        family_options=tables["families"],
        encoder_options=tables["encoders"],
        **values,
    )
    _validate(cfg)
    return cfg


def _resolve_vae(table: dict, where: str) -> dict[str, Any]:
    bad = sorted(set(table) - set(VAE_DEFAULTS))
    if bad:
        raise ValueError(f"{where}: unknown key(s) {bad}; valid keys: {', '.join(VAE_DEFAULTS)}")
    out = VAE_DEFAULTS | table
    for key, default in VAE_DEFAULTS.items():
        v = out[key]
        if isinstance(default, str):
            ok = isinstance(v, str)
            need = "a string"
        elif isinstance(default, float):
            ok = not isinstance(v, bool) and isinstance(v, (int, float)) and v > 0
            need = "a number > 0"
            if ok:
                out[key] = float(v)
        else:
            ok = not isinstance(v, bool) and isinstance(v, int) and v >= 1
            need = "an integer >= 1"
        if not ok:
            raise ValueError(f"{where}: key {key!r} must be {need}, got {v!r}")
    return out


def _is_required(name: str) -> bool:
    f = _SETTINGS[name]
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _validate_parts(cfg: ExperimentConfig, where: str) -> None:
    """Every named family, encoder, rule, likelihood and option is registered and accepted."""
    from ppl_ood.evaluation.ttc import TTCMethod
    from ppl_ood.inference.encoders import get_encoder
    from ppl_ood.models.families import family_options
    from ppl_ood.models.joint import DecodeMode
    from ppl_ood.models.pixel_likelihood import PixelScale, get_likelihood
    from ppl_ood.registry import ENCODERS, FAMILIES, RULES

    for fam in (*cfg.families, *cfg.recon_families):
        FAMILIES.get(fam, f"{where}: family")
    bad = [f for f in cfg.recon_families if f not in cfg.families]
    if bad:
        raise ValueError(f"{where}: recon_families must be among families {cfg.families}")
    for fam, table in cfg.family_options.items():
        # A table of a registered family that this preset does not list is kept, unused.
        FAMILIES.get(fam, f"{where}: [families.{fam}]")
        valid = [o for o in family_options(fam) if o not in ("seed", "net_config")]
        wrong = sorted(set(table) - {*valid, "rule"})
        if wrong:
            raise ValueError(
                f"{where}: [families.{fam}] unknown option(s) {wrong}; valid: "
                f"{', '.join([*valid, 'rule'])}"
            )
        if "rule" in table:
            RULES.get(table["rule"], f"{where}: [families.{fam}] rule")
    for enc in cfg.encoders:
        ENCODERS.get(enc, f"{where}: encoder")
    for enc, table in cfg.encoder_options.items():
        ENCODERS.get(enc, f"{where}: [encoders.{enc}]")
        fams = table.get("families", cfg.families)
        if not isinstance(fams, (list, tuple)) or not all(isinstance(f, str) for f in fams):
            raise ValueError(f"{where}: [encoders.{enc}] families must be a list of names")
        for f in fams:
            FAMILIES.get(f, f"{where}: [encoders.{enc}] families")
        for key in ("motions", "batch"):
            v = table.get(key, 0 if key == "motions" else 1)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if key == "motions" else 1):
                raise ValueError(f"{where}: [encoders.{enc}] {key} must be an integer, got {v!r}")
        try:
            get_encoder(enc, f"{where}: [encoders.{enc}]", **cfg.encoder_kwargs(enc))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: [encoders.{enc}] {e}") from None
    get_likelihood(cfg.vae["likelihood"], f"{where}: [vae] likelihood")
    choose(PixelScale, cfg.vae["pixel_scale"], f"{where}: [vae] pixel_scale")
    choose(DecodeMode, cfg.vae["decode"], f"{where}: [vae] decode")
    choose(TTCMethod, cfg.ttc, f"{where}: ttc")


def _validate(cfg: ExperimentConfig) -> None:
    from ppl_ood.sim.scenarios import get_env

    where = f"{cfg.source} (preset {cfg.preset!r})"
    _validate_parts(cfg, where)
    if not cfg.train_envs or not cfg.test_envs:
        raise ValueError(f"{where}: train_envs and test_envs must name at least one environment")
    for env in {*cfg.train_envs, *cfg.test_envs, *cfg.drive_envs}:
        # an unknown scenario or environment lists the valid ones
        get_env(cfg.scenario, env, list(cfg.scenarios_dirs) or None)
    overlap = sorted(set(cfg.train_envs) & set(cfg.test_envs))
    if overlap or TRAIN_SET in cfg.test_envs:
        raise ValueError(
            f"{where}: test_envs must be other environments than train_envs (and not named "
            f"{TRAIN_SET!r}, the held-out training set); shared: {overlap or [TRAIN_SET]}"
        )
    positive = (
        "motions",
        "predictor_epochs",
        "batch_size",
        "samples",
        "patience",
        "nll_samples",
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
