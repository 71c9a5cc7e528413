"""Where every file of a run folder lives, and what a row of the results is.

A leaf of the experiment package: :class:`Row` (a family, an encoder posterior, trained on
images or on reconstructions) is the value type every stage, the report and the figures share,
so that no module parses row names. :class:`RunLayout` knows the paths::

    OUT/config.json, timings.json, metrics.json, metrics.csv, table.md, figures/*.png
    OUT/data/<scenario>/<env>.h5
    OUT/seed_<s>/checkpoints/<model>/            vae, <family>, <family>-recon
    OUT/seed_<s>/predictions/<set>/<row>.h5      <row> = Row.key, nll
    OUT/drives/<env>.h5

``config.json`` is sealed (a ``content_sha256`` field over the canonical JSON of the rest,
:func:`ppl_ood.atomic.read_sealed_json`): :meth:`RunLayout.read_config` refuses one edited by
hand (:class:`RunConfigError`, naming the file and the fix). One written before the seal existed
is still read (its settings are compared with the experiment's by ``Run.write_config`` and its
``seeds`` against the prediction files by the report), and is sealed when next written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ppl_ood.atomic import read_sealed_json, write_json_atomic
from ppl_ood.config import SEAL

#: The file stem of the NLL-of-x* predictions (the NLL baseline's input).
NLL_ROW = "nll"
#: The Deterministic + NLL baseline (computed from the ``deterministic`` and ``nll`` files).
DET_NLL = "deterministic+nll"
#: The NLL rule on an encoder's own estimate of -log p(x*) (``log_evidence``: ``smc``).
NLL_ENCODER_PREFIX = "nll-"

#: Table labels of the built-in families (others show their registered name).
DISPLAY = {
    "deterministic": "Deterministic",
    "bootstrap": "Bootstrap",
    "concrete_dropout": "Concrete dropout",
    "bbb": "BBB",
}


class RunConfigError(ValueError):
    """A run folder's ``config.json`` that cannot be trusted (edited by hand, corrupted)."""


@dataclass(frozen=True, order=True)
class Row:
    """One method of the tables: a family queried through an encoder posterior.

    Attributes:
        family: Registered family name.
        encoder: Registered encoder-posterior name (``none``: the predictor reads x*).
        recon: The predictor was trained on VAE reconstructions of the training images.
    """

    family: str
    encoder: str = "none"
    recon: bool = False

    @property
    def model(self) -> str:
        """The checkpoint folder of the predictor: ``<family>`` or ``<family>-recon``."""
        return self.family + ("-recon" if self.recon else "")

    @property
    def key(self) -> str:
        """The file stem: ``bbb``, ``bbb+vae``, ``deterministic-recon+vae``, ``x+vae-mcmc``."""
        if self.encoder == "none":
            return self.model
        if self.encoder == "amortized":
            return self.model + "+vae"
        return f"{self.model}+vae-{self.encoder}"

    @property
    def label(self) -> str:
        """The table label: ``BBB + VAE``, ``Deterministic (recon-trained) + VAE (MCMC)``."""
        name = DISPLAY.get(self.family, self.family)
        if self.recon:
            name += " (recon-trained)"
        if self.encoder == "none":
            return name
        if self.encoder == "amortized":
            return name + " + VAE"
        if self.encoder == "ensemble":
            return name + " + VAE ensemble"
        return f"{name} + VAE ({self.encoder.upper()})"

    def rule(self, family_options: dict | None = None) -> str:
        """The decision rule of this row (a registered rule name).

        A family's ``rule`` option (``[families.<name>] rule = ...``) wins; otherwise
        ``uncertainty`` (mu - beta * sigma < 2 s) when the family or the encoder is stochastic,
        and ``deterministic`` (mu - beta < 2 s, the paper's Deterministic row) when neither is:
        a point estimate fed x* directly has no spread.
        """
        from ppl_ood.registry import ENCODERS, FAMILIES

        chosen = (family_options or {}).get(self.family, {}).get("rule")
        if chosen:
            return chosen
        stochastic = FAMILIES.get(self.family).stochastic or ENCODERS.get(self.encoder).stochastic
        return "uncertainty" if stochastic else "deterministic"


def display_name(key: str, rows: dict[str, Row] | None = None) -> str:
    """The table label of a row key (or of the ``nll`` / ``deterministic+nll`` baselines)."""
    if key == NLL_ROW:
        return "NLL"
    if key == DET_NLL:
        return "Deterministic + NLL"
    if key.startswith(NLL_ENCODER_PREFIX):
        return f"NLL ({key[len(NLL_ENCODER_PREFIX):].upper()})"
    if rows and key in rows:
        return rows[key].label
    return key


class RunLayout:
    """The paths of one run folder (no stage logic; see :class:`~ppl_ood.experiment.run.Run`).

    Args:
        root: The run folder.
        scenario: The experiment's scenario (the data sub-folder).
        train_envs: The training environments.
    """

    def __init__(self, root: Path, scenario: str, train_envs: tuple[str, ...]) -> None:
        self.root = Path(root)
        self.scenario, self.train_envs = scenario, tuple(train_envs)

    def data_file(self, env: str) -> Path:
        """``data/<scenario>/<env>.h5``."""
        return self.root / "data" / self.scenario / f"{env}.h5"

    def train_files(self) -> list[str]:
        """The training environments' files."""
        return [str(self.data_file(e)) for e in self.train_envs]

    def checkpoint(self, seed: int, model: str) -> Path:
        """``seed_<s>/checkpoints/<model>`` (``vae``, a family, or ``<family>-recon``)."""
        return self.root / f"seed_{seed}" / "checkpoints" / model

    def prediction(self, seed: int, eval_set: str, row: Row | str) -> Path:
        """``seed_<s>/predictions/<set>/<row>.h5`` (a :class:`Row` or ``nll``)."""
        key = row.key if isinstance(row, Row) else row
        return self.root / f"seed_{seed}" / "predictions" / eval_set / f"{key}.h5"

    def drive_file(self, env: str) -> Path:
        """``drives/<env>.h5``: a drive and the predicted uncertainty along it."""
        return self.root / "drives" / f"{env}.h5"

    # ------------------------------------------------------------------ bookkeeping
    def record_time(self, stage: str, seconds: float) -> None:
        """Add ``seconds`` to ``stage`` in ``timings.json`` (summed over resumed runs; sealed)."""
        t = self.timings()
        t[stage] = t.get(stage, 0.0) + seconds
        write_json_atomic(self.root / "timings.json", t, seal=True)

    def timings(self) -> dict:
        """Wall seconds spent per stage so far, summed over resumed runs.

        A ``timings.json`` that fails its seal (edited, damaged, or older than the seal) is not
        used: a warning names it, and the times are counted again from this run.
        """
        import warnings

        from ppl_ood.atomic import read_sealed_json

        path = self.root / "timings.json"
        if not path.is_file():
            return {}
        t, problem = read_sealed_json(path)
        ok = t is not None and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in t.values()
        )
        if not ok:
            warnings.warn(f"{path}: {problem or 'not a table of seconds'}; its wall times are "
                          "not used (counted again from this run)", stacklevel=2)  # fmt: skip
            return {}
        return t

    @property
    def config_file(self) -> Path:
        """``config.json``: the resolved config, the finished seeds, versions and machine."""
        return self.root / "config.json"

    def read_config(self) -> dict:
        """``config.json``, checked against its seal (one without a seal: see the module doc).

        Raises:
            RunConfigError: For a file that is not JSON, not a run's config, or whose seal
                does not match (edited by hand or corrupted); the message names the fix.
        """
        path = self.config_file
        obj, problem = read_sealed_json(path)
        if obj is None and problem is not None and problem.startswith(f"has no {SEAL}"):
            try:  # written before the seal existed: read it (module docstring)
                obj = json.loads(path.read_text(encoding="utf-8"))
                problem = None
            except (OSError, UnicodeDecodeError, RecursionError, ValueError):
                obj = None
        seeds = None if obj is None else obj.get("seeds")
        if obj is not None and not (
            isinstance(obj.get("experiment"), dict)
            and isinstance(seeds, list)
            and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
        ):
            problem = "is not the config of a run (no experiment table or no list of seeds)"
        if problem is None:  # a setting added since the run was made: the value it used
            from ppl_ood.experiment.config import ADDED_SETTINGS, ADDED_VAE_SETTINGS

            obj["experiment"] = {**ADDED_SETTINGS, **obj["experiment"]}
            if isinstance(obj["experiment"].get("vae"), dict):
                obj["experiment"]["vae"] = {**ADDED_VAE_SETTINGS, **obj["experiment"]["vae"]}
        if problem is not None:
            raise RunConfigError(
                f"{path}: {problem}; config.json is written by the run alone: remove it and "
                "rerun `ppl-ood reproduce` with the same settings (finished stages are kept, "
                "each checked by its own seal, and the seeds are recorded again)"
            )
        return obj

    def write_config_file(self, conf: dict) -> None:
        """Write ``config.json`` sealed (:meth:`read_config` checks it)."""
        write_json_atomic(self.config_file, conf, seal=True)

    def all_seeds(self) -> list[int]:
        """The seeds whose predictions are all finished (from the checked ``config.json``)."""
        return list(self.read_config()["seeds"])
