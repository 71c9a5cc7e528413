"""One experiment of the paper end to end: generate -> train -> predict -> evaluate -> report.

The package, layer by layer (each imports only those above it in this list):

- :mod:`~ppl_ood.experiment.config`: the TOML file -> a frozen :class:`ExperimentConfig`;
- :mod:`~ppl_ood.experiment.layout`: the run folder's paths and the :class:`Row` value type;
- :mod:`~ppl_ood.experiment.tasks`: the worker tasks (train, predict, NLL), pure functions of a
  JSON-able spec;
- :mod:`~ppl_ood.experiment.run`: the stages, turning the config into task specs;
- :mod:`~ppl_ood.experiment.evaluate`: curves, tables and scores from the stored predictions;
- :mod:`~ppl_ood.experiment.figures` and :mod:`~ppl_ood.experiment.report`: what a run shows;
- the presets (``presets/*.toml``): textures, obstacles, building.

:func:`reproduce` runs (or resumes) one experiment into a run folder.
"""

from __future__ import annotations

from pathlib import Path

from ppl_ood.experiment.config import TRAIN_SET, ExperimentConfig, Preset, list_experiments
from ppl_ood.experiment.layout import Row
from ppl_ood.experiment.load import load_experiment
from ppl_ood.experiment.report import write_report
from ppl_ood.experiment.run import Run


def reproduce(
    cfg: ExperimentConfig,
    out: str | Path,
    seeds: int = 1,
    workers: int = 2,
    progress: bool = True,
    report_only: bool = False,
) -> dict:
    """Run (or resume) the experiment into ``out`` and write its report.

    Args:
        cfg: The resolved experiment (:func:`load_experiment`).
        out: The run folder.
        seeds: Number of training seeds (0..seeds-1); tables show their mean and a bootstrap
            interval over seeds when >= 2.
        workers: Worker processes for generation, training and prediction.
        progress: Show tqdm bars.
        report_only: Run no stage: rewrite the report (tables, figures, ``metrics.json``) from
            the files already in ``out`` with this code, whatever changed since they were made
            (a run folder's data, and so its checkpoints, are tied to the simulator code, so a
            plain rerun after a change to it would make them again). ``out`` must hold a run
            of these settings.

    Returns:
        The report (what ``metrics.json`` holds).

    Raises:
        ValueError: On bad arguments, or if ``out`` holds a run of another config.
        OutputLocked: If another live process is writing the run folder ``out``.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds (--seeds): must be a positive integer, got {seeds!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers (--workers): must be a positive integer, got {workers!r}")
    from ppl_ood.inference.device import resolve_device
    from ppl_ood.lock import output_lock
    from ppl_ood.parallel import engine, set_engine

    if cfg.backend == "local":  # a device that is not here fails before any work
        resolve_device(cfg.device, "device")
    run = Run(cfg, Path(out), workers=workers, progress=progress, seeds=seeds)
    before = engine()
    with output_lock(run.root, "--out", "ppl-ood reproduce"):  # one writer per run folder
        set_engine(cfg.backend, cfg.ray_address or None)
        try:
            if report_only:
                if not (run.root / "config.json").is_file():
                    raise ValueError(
                        f"out (--out): {run.root} holds no run of `ppl-ood reproduce`; "
                        "--report-only rewrites the report of an existing run folder"
                    )
                run.write_config()  # refuses a folder of other settings
                return write_report(run)
            if run.joins_seeds() and seeds < 2:  # before any stage: it would fail at predict
                raise ValueError(
                    "seeds (--seeds): an encoder of this experiment joins the VAEs of the "
                    f"run's other seeds (ensemble), and --seeds is {seeds}; pass --seeds 2 or "
                    "more, or name its members in its [encoders.NAME] table"
                )
            run.write_config()
            run.data()
            if run.joins_seeds():  # an ensemble of the seeds' VAEs: every VAE before predicting
                for seed in range(seeds):
                    run.train(seed)
            for seed in range(seeds):
                run.train(seed)
                run.predict(seed)
            run.drives()
            return write_report(run)
        finally:
            set_engine(*before)


__all__ = [
    "TRAIN_SET",
    "ExperimentConfig",
    "Preset",
    "Row",
    "Run",
    "list_experiments",
    "load_experiment",
    "reproduce",
]
