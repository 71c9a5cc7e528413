"""Loading an experiment TOML: merge the tables of a preset, check every name and option.

:func:`load_experiment` resolves one preset of a file into a frozen
:class:`~ppl_ood.experiment.config.ExperimentConfig` (the file format: the module docstring of
:mod:`ppl_ood.experiment.config` and docs/experiments.md). Every error names the file, the preset
and the key.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import tomllib
from pathlib import Path
from typing import Any

from ppl_ood.config import choose, unknown_name
from ppl_ood.experiment.config import (
    ENCODER_SETTING_BOUNDS,
    HEAD_KEYS,
    MAX_LATENT_POINTS,
    OPTION_COUNT_BOUNDS,
    OPTION_FRACTIONS,
    OPTION_POSITIVE,
    SETTING_BOUNDS,
    SETTING_NAMES,
    SETTINGS,
    TABLES,
    TRAIN_SET,
    VAE_BOUNDS,
    VAE_DEFAULTS,
    ExperimentConfig,
    Preset,
    experiment_path,
    list_experiments,
)


def _coerce(key: str, value: Any, where: str) -> Any:
    kind = SETTINGS[key].type
    if "tuple" in str(kind):
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{where}: key {key!r} must be a list of names, got {value!r}")
        return tuple(value)
    lo, hi = SETTING_BOUNDS.get(key, (0, None))
    span = f"in [{lo:,}, {hi:,}]" if hi is not None else f">= {lo}"
    if kind in ("int", int):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{where}: key {key!r} must be an integer >= 0, got {value!r}")
        if not lo <= value <= (hi if hi is not None else value):  # before any stage or work
            raise ValueError(f"{where}: key {key!r} must be an integer {span}, got {value:,}")
        return value
    if kind in ("float", float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: key {key!r} must be a number, got {value!r}")
        if not math.isfinite(value):  # checked when the file is loaded, before any stage
            raise ValueError(f"{where}: key {key!r} must be a finite number, got {value!r}")
        if not lo <= value <= (hi if hi is not None else value):
            raise ValueError(f"{where}: key {key!r} must be a number {span}, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ValueError(f"{where}: key {key!r} must be a string, got {value!r}")
    return value


def _merge_tables(doc: dict, preset_table: dict, path: Path, preset: str) -> dict[str, dict]:
    """The ``vae``/``families``/``encoders`` tables: top level, then the preset's, key by key."""
    out: dict[str, dict] = {}
    for name in TABLES:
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


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        both = isinstance(v, dict) and isinstance(out.get(k), dict)
        out[k] = _deep_merge(out[k], v) if both else v
    return out


def _read_doc(path: Path, chain: tuple[str, ...] = ()) -> dict:
    """The file's TOML, merged over the builtin experiment its ``[experiment] extends`` names.

    ``extends = "textures"`` starts from the builtin ``textures`` file: every table of this file
    is merged into it key by key (a list replaces the inherited one), so a variant states only
    what differs (the ``*_dense`` experiments are this file with another scenario).
    """
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e}); fix the file") from None
    head = doc.get("experiment", {})
    parent = head.get("extends") if isinstance(head, dict) else None
    if parent is None:
        return doc
    if not isinstance(parent, str) or parent not in list_experiments():
        raise unknown_name(f"{path} [experiment] extends", parent, list_experiments())
    if parent in chain:
        raise ValueError(f"{path} [experiment] extends: cycle {' -> '.join((*chain, parent))}")
    base = _read_doc(experiment_path(parent), (*chain, parent))
    head = {k: v for k, v in head.items() if k != "extends"}
    return _deep_merge(base, {**doc, "experiment": head})


def load_experiment(
    name: str | Path,
    preset: str = Preset.QUICK.value,
    overrides: dict | None = None,
    scenarios_dirs: list[str | Path] | None = None,
    plugins: list[str] | None = None,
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
        plugins: More plugin modules (``reproduce --plugin``), after the file's ``plugins``;
            the worker processes import them too.

    Returns:
        The :class:`ExperimentConfig`.

    Raises:
        ValueError: On an unknown experiment, preset, key, family, encoder, rule, option,
            environment, TTC method, or a value of the wrong type (the message names the file
            and the key).
    """
    from ppl_ood.registry import load_plugins

    path = experiment_path(name)
    doc = _read_doc(path)
    unknown = sorted(set(doc) - {"experiment", "common", "presets", *TABLES})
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
        k: preset_table.pop(k) for k in TABLES if isinstance(preset_table.get(k), dict)
    }
    tables = _merge_tables(doc, preset_tables, path, preset)
    over_tables = {k: over.pop(k) for k in TABLES if isinstance(over.get(k), dict)}
    tables = _merge_tables(tables, over_tables, Path("overrides"), preset)
    values: dict[str, Any] = {}
    for where, table, allowed in (
        (f"{path} [experiment]", head, HEAD_KEYS),
        (f"{path} [common]", doc.get("common", {}), SETTING_NAMES),
        (f"{path} [presets.{preset}]", preset_table, SETTING_NAMES),
        ("overrides", over, SETTING_NAMES),
    ):
        for key, value in table.items():
            if key not in allowed:
                raise ValueError(f"{where}: unknown key {key!r}; valid keys: {', '.join(allowed)}")
            values[key] = _coerce(key, value, where)
    missing = [n for n in (*HEAD_KEYS, *SETTING_NAMES) if n not in values and _is_required(n)]
    if missing:
        raise ValueError(f"{path} (preset {preset!r}): missing key(s) {missing}")
    extra = [m for m in plugins or [] if m not in values.get("plugins", ())]
    values["plugins"] = (*values.get("plugins", ()), *extra)
    load_plugins(values["plugins"], f"{path} [experiment] plugins")
    dirs = [str((path.parent / d).resolve()) for d in values.pop("scenarios_dirs", ())]
    for d in scenarios_dirs or []:
        if not Path(d).is_dir():
            raise FileNotFoundError(
                f"--scenarios-dir: {d} is not a folder; pass a folder of scenario *.toml files"
            )
        dirs.append(str(Path(d).resolve()))
    values["scenarios_dirs"] = tuple(dirs)
    vae = resolve_vae(tables["vae"], f"{path} [vae]")
    cfg = ExperimentConfig(
        preset=preset,
        source=str(path),
        vae=vae,
        family_options=tables["families"],
        encoder_options=tables["encoders"],
        **values,
    )
    validate(cfg)
    return cfg


def _is_required(name: str) -> bool:
    f = SETTINGS[name]
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def resolve_vae(table: dict, where: str) -> dict[str, Any]:
    """The ``[vae]`` table with :data:`VAE_DEFAULTS` filled in, each value of the right type."""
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
            ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
            signed = key == "init_log_scale"  # a log-scale: any finite number
            ok = ok and (signed or v > 0)
            need = "a finite number" if signed else "a finite number > 0"
            if ok:
                out[key] = float(v)
        else:
            lo, hi = VAE_BOUNDS.get(key, (1, None))
            ok = not isinstance(v, bool) and isinstance(v, int) and v >= lo
            ok = ok and (hi is None or v <= hi)
            need = f"an integer in [{lo:,}, {hi:,}]" if hi is not None else f"an integer >= {lo}"
        if not ok:
            raise ValueError(f"{where}: key {key!r} must be {need}, got {v!r}")
    from ppl_ood.models.vae import VAE
    from ppl_ood.models.validate import validate_vae_config

    init = inspect.signature(VAE.__init__).parameters  # the sizes a [vae] table does not set
    try:  # the VAE's own bounds (latent_dim), before any module is built
        validate_vae_config(out["latent_dim"], init["channels"].default, out["kl_weight"],
                            out["init_log_scale"])  # fmt: skip
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    from ppl_ood.models.pixel_likelihood import MIN_LOG_SCALE

    if out["pixel_scale"] == "fixed" and out["init_log_scale"] < MIN_LOG_SCALE:
        raise ValueError(
            f"{where}: a fixed pixel scale (pixel_scale = 'fixed') is exp(init_log_scale), and "
            f"init_log_scale = {out['init_log_scale']} is below MIN_LOG_SCALE ({MIN_LOG_SCALE}); "
            "give a larger init_log_scale"
        )
    return out


def _check_option_values(table: dict, where: str, defaults: dict | None = None) -> None:
    """Check the values of a ``[families.*]`` or ``[encoders.*]`` table without building anything.

    Every number finite (lists too); the counts of :data:`OPTION_COUNT_BOUNDS` within their
    bounds; :data:`OPTION_POSITIVE` > 0 and :data:`OPTION_FRACTIONS` in (0, 1); and, with
    ``defaults`` (the constructor's signature), each value of the type of its default (a number
    for a number, a name of the enum for an enum).
    """
    from enum import Enum

    from ppl_ood.config import choose

    def numbers(v: Any) -> list:
        if isinstance(v, list | tuple):
            return [x for item in v for x in numbers(item)]
        if isinstance(v, dict):
            return [x for item in v.values() for x in numbers(item)]
        return [v] if isinstance(v, int | float) and not isinstance(v, bool) else []

    for key, v in table.items():
        arg = f"{where} {key}"
        if not all(math.isfinite(x) for x in numbers(v)):
            raise ValueError(f"{arg}: must be finite, got {v!r}")
        is_num = isinstance(v, int | float) and not isinstance(v, bool)
        if key in OPTION_COUNT_BOUNDS:
            lo, hi = OPTION_COUNT_BOUNDS[key]
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{arg}: must be an integer in [{lo:,}, {hi:,}], got {v!r}")
        if key in OPTION_POSITIVE and not (is_num and v > 0):
            raise ValueError(f"{arg}: must be a finite number > 0, got {v!r}")
        if key in OPTION_FRACTIONS and not (is_num and 0 < v < 1):
            raise ValueError(f"{arg}: must be a number in (0, 1), got {v!r}")
        if defaults is None or defaults.get(key) is None:
            continue
        d = defaults[key]
        if isinstance(d, Enum):
            choose(type(d), v, arg)
        elif isinstance(d, bool):
            if not isinstance(v, bool):
                raise ValueError(f"{arg}: must be true or false, got {v!r}")
        elif isinstance(d, int | float) and not is_num:
            raise ValueError(f"{arg}: must be a number, got {v!r}")
        elif isinstance(d, int) and not isinstance(v, int):
            raise ValueError(f"{arg}: must be an integer, got {v!r}")
        elif isinstance(d, str) and not isinstance(v, str):
            raise ValueError(f"{arg}: must be a string, got {v!r}")


def _check_folder_option(value: Any, arg: str) -> None:
    """An option naming a folder (an encoder's record or cache folder): a folder, or absent."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"{arg}: must be the path of a folder, got {value!r}")
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise ValueError(
            f"{arg}: {value} exists and is not a folder; name a folder (it is created) or "
            "leave the key out"
        )


def validate_parts(cfg: ExperimentConfig, where: str) -> None:
    """Every named family, encoder, rule, likelihood and option is registered and accepted."""
    from ppl_ood.evaluation.ttc import TTCMethod
    from ppl_ood.inference.device import check_device_name
    from ppl_ood.inference.encoders import get_encoder
    from ppl_ood.inference.precision import precision_of
    from ppl_ood.models.families import family_options
    from ppl_ood.models.joint import DecodeMode
    from ppl_ood.models.pixel_likelihood import PixelScale, get_likelihood
    from ppl_ood.parallel import check_backend
    from ppl_ood.registry import ENCODERS, FAMILIES, RULES

    for fam in (*cfg.families, *cfg.recon_families):
        FAMILIES.get(fam, f"{where}: family")
    bad = [f for f in cfg.recon_families if f not in cfg.families]
    if bad:
        raise ValueError(f"{where}: recon_families must be among families {cfg.families}")
    from ppl_ood.workflow import RECON_MODES

    if cfg.recon_mode not in RECON_MODES:
        raise unknown_name(f"{where}: recon_mode", cfg.recon_mode, RECON_MODES)
    ens = [f for f in cfg.recon_families if getattr(FAMILIES.get(f, "family"), "is_ensemble", 0)]
    if cfg.recon_mode == "fresh" and ens:
        raise ValueError(
            f"{where}: recon_mode = 'fresh' trains non-ensemble families only, and "
            f"recon_families has {ens}; drop them from recon_families or use 'frozen'"
        )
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
        init = inspect.signature(FAMILIES.get(fam).__init__).parameters
        defaults = {k: p.default for k, p in init.items() if p.default is not p.empty}
        _check_option_values(cfg.family_kwargs(fam), f"{where}: [families.{fam}]", defaults)
    for enc in cfg.encoders:
        ENCODERS.get(enc, f"{where}: encoder")
    for enc, table in cfg.encoder_options.items():
        ENCODERS.get(enc, f"{where}: [encoders.{enc}]")
        fams = table.get("families", cfg.families)
        if not isinstance(fams, (list, tuple)) or not all(isinstance(f, str) for f in fams):
            raise ValueError(f"{where}: [encoders.{enc}] families must be a list of names")
        for f in fams:
            FAMILIES.get(f, f"{where}: [encoders.{enc}] families")
        for key, (lo, hi) in ENCODER_SETTING_BOUNDS.items():
            v = table.get(key, lo)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(
                    f"{where}: [encoders.{enc}] {key} must be an integer in [{lo:,}, {hi:,}], "
                    f"got {v!r}"
                )
        cls = ENCODERS.get(enc)
        _check_option_values(cfg.encoder_kwargs(enc), f"{where}: [encoders.{enc}]")
        for key in (cls.record_option, cls.cache_option):
            if key is not None and key in table:
                _check_folder_option(table[key], f"{where}: [encoders.{enc}] {key}")
        try:
            get_encoder(enc, f"{where}: [encoders.{enc}]", **cfg.encoder_kwargs(enc))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: [encoders.{enc}] {e}") from None
    get_likelihood(cfg.vae["likelihood"], f"{where}: [vae] likelihood")
    choose(PixelScale, cfg.vae["pixel_scale"], f"{where}: [vae] pixel_scale")
    choose(DecodeMode, cfg.vae["decode"], f"{where}: [vae] decode")
    choose(TTCMethod, cfg.ttc, f"{where}: ttc")
    precision_of(cfg.precision, f"{where}: precision")
    check_backend(cfg.backend, f"{where}: backend")
    check_device_name(cfg.device, f"{where}: device")


def validate(cfg: ExperimentConfig) -> None:
    """Refuse an inconsistent config, naming the file, preset and key."""
    from ppl_ood.sim.scenarios import get_env

    where = f"{cfg.source} (preset {cfg.preset!r})"
    validate_parts(cfg, where)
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
    if not cfg.lr > 0:
        raise ValueError(f"{where}: lr must be a number in (0, 1], got {cfg.lr}")
    if not 0.0 < cfg.val_fraction < 1.0:
        raise ValueError(f"{where}: val_fraction must be in (0, 1), got {cfg.val_fraction}")
    if min(cfg.test_motions, cfg.train_eval_motions) < 2:
        raise ValueError(f"{where}: test_motions and train_eval_motions must be >= 2")
    if cfg.latent_images * cfg.latent_samples > MAX_LATENT_POINTS:
        raise ValueError(
            f"{where}: latent_images * latent_samples must be at most {MAX_LATENT_POINTS:,} (the "
            f"latent map's t-SNE holds every pair of points), got {cfg.latent_images} * "
            f"{cfg.latent_samples}"
        )
