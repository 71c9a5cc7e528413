"""The run folder of an experiment and its stages (see :mod:`ppl_ood.experiment` for the layout).

:class:`Run` knows where every file of a run lives and turns the config into task specs for
:mod:`ppl_ood.experiment_tasks`; each stage method runs its tasks (in worker processes) and
records its wall time in ``timings.json``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ppl_ood.experiment import TRAIN_SET, ExperimentConfig

#: Prediction rows of a family: (row suffix, encoder, trained on reconstructions).
VAE_SUFFIX = "+vae"
RECON_SUFFIX = "-recon"
MCMC_SUFFIX = "+vae-mcmc"
NLL_ROW = "nll"


def _atomic_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _num_motions(path: Path) -> int:
    from ppl_ood.data.storage import open_motions

    with open_motions(path) as f:
        return int(f["images"].shape[0])


class Run:
    """Paths and stages of one run folder.

    Args:
        cfg: The resolved experiment.
        root: The run folder.
        workers: Worker processes.
        progress: Show tqdm bars.
    """

    def __init__(
        self, cfg: ExperimentConfig, root: Path, workers: int = 2, progress: bool = True
    ) -> None:
        self.cfg, self.root = cfg, Path(root)
        self.workers, self.progress = workers, progress

    # ------------------------------------------------------------------ paths
    def data_file(self, env: str) -> Path:
        """``data/<scenario>/<env>.h5``."""
        return self.root / "data" / self.cfg.scenario / f"{env}.h5"

    def train_files(self) -> list[str]:
        """The training environments' files."""
        return [str(self.data_file(e)) for e in self.cfg.train_envs]

    def checkpoint(self, seed: int, model: str) -> Path:
        """``seed_<s>/checkpoints/<model>`` (``vae``, a family, or ``<family>-recon``)."""
        return self.root / f"seed_{seed}" / "checkpoints" / model

    def prediction(self, seed: int, eval_set: str, row: str) -> Path:
        """``seed_<s>/predictions/<set>/<row>.h5``."""
        return self.root / f"seed_{seed}" / "predictions" / eval_set / f"{row}.h5"

    def drive_file(self, env: str) -> Path:
        """``drives/<env>.h5``: a drive and the predicted uncertainty along it."""
        return self.root / "drives" / f"{env}.h5"

    # ------------------------------------------------------------------ bookkeeping
    def _time(self, stage: str, seconds: float) -> None:
        path = self.root / "timings.json"
        t = json.loads(path.read_text()) if path.is_file() else {}
        t[stage] = t.get(stage, 0.0) + seconds
        _atomic_json(path, t)

    def timings(self) -> dict:
        """Wall seconds spent per stage so far, summed over resumed runs."""
        path = self.root / "timings.json"
        return json.loads(path.read_text()) if path.is_file() else {}

    def write_config(self) -> None:
        """Write ``config.json``; refuse a folder that holds a run of other settings."""
        from ppl_ood.checkpoint import package_versions

        path = self.root / "config.json"
        mine = {k: v for k, v in self.cfg.to_dict().items() if k != "source"}
        if path.is_file():
            old = json.loads(path.read_text())
            theirs = old.get("experiment", {})
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            if diff:
                raise ValueError(
                    f"out: {self.root} holds a run of other settings (differing: {diff}); pass "
                    "another --out, or remove that folder to start again"
                )
            done = old.get("seeds", [])
        else:
            done = []
        _atomic_json(
            path,
            {
                "experiment": mine,
                "seeds": done,
                "versions": package_versions(),
                "source": self.cfg.source,
            },
        )

    def mark_done(self, seed: int) -> None:
        """Record in ``config.json`` that every prediction of ``seed`` is finished."""
        path = self.root / "config.json"
        conf = json.loads(path.read_text())
        conf["seeds"] = sorted(set(conf.get("seeds", [])) | {seed})
        _atomic_json(path, conf)

    def all_seeds(self) -> list[int]:
        """The seeds whose predictions are all finished (from ``config.json``)."""
        return json.loads((self.root / "config.json").read_text())["seeds"]

    def _run(self, stage: str, tasks: list[tuple[str, dict]]) -> list[dict]:
        import torch

        from ppl_ood.experiment_tasks import run_task
        from ppl_ood.parallel import run_tasks

        threads = torch.get_num_threads()  # in-process tasks (one worker) set one thread
        t0 = time.perf_counter()
        try:
            out = run_tasks(
                run_task, tasks, workers=self.workers, desc=stage, progress=self.progress
            )
        finally:
            torch.set_num_threads(threads)
        self._time(stage, time.perf_counter() - t0)
        return out

    # ------------------------------------------------------------------ stages
    def data(self) -> None:
        """Generate (or resume) every environment's motions."""
        from ppl_ood.data.generate import generate_many
        from ppl_ood.sim.scenarios import get_env

        c = self.cfg
        envs = list(dict.fromkeys((*c.train_envs, *c.test_envs)))
        jobs = [(get_env(c.scenario, e), self.data_file(e)) for e in envs]
        t0 = time.perf_counter()
        generate_many(
            jobs, c.motions, c.data_seed, workers=self.workers, resume=True, progress=self.progress
        )
        self._time("data", time.perf_counter() - t0)

    def _train_spec(self, seed: int, model: str, epochs: int, **extra) -> dict:
        c = self.cfg
        return {
            "out": str(self.checkpoint(seed, model)),
            "train_files": self.train_files(),
            "seed": seed,
            "epochs": epochs,
            "batch_size": c.batch_size,
            "lr": c.lr,
            "patience": c.patience,
            "val_fraction": c.val_fraction,
            "progress": False,
            **extra,
        }

    def train(self, seed: int) -> None:
        """Train the VAE and every family, then the families trained on reconstructions."""
        c = self.cfg
        first = [("train", self._train_spec(seed, "vae", c.vae_epochs, kind="vae"))]
        for fam in c.families:
            first.append(
                (
                    "train",
                    self._train_spec(
                        seed,
                        fam,
                        c.predictor_epochs,
                        kind="family",
                        family=fam,
                        members=c.members,
                        vae=None,
                    ),
                )
            )
        self._run(f"train (seed {seed})", first)
        recon = [
            (
                "train",
                self._train_spec(
                    seed,
                    fam + RECON_SUFFIX,
                    c.predictor_epochs,
                    kind="family",
                    family=fam,
                    members=c.members,
                    vae=str(self.checkpoint(seed, "vae")),
                ),
            )
            for fam in c.recon_families
        ]
        if recon:
            self._run(f"train on reconstructions (seed {seed})", recon)

    def eval_indices(self, eval_set: str, seed: int) -> tuple[list[str], list[int]]:
        """The files and motion indices of an evaluated set (a seeded subset)."""
        from ppl_ood.data.loader import split_indices

        c = self.cfg
        rng = np.random.default_rng([c.data_seed, sum(map(ord, eval_set))])
        if eval_set == TRAIN_SET:
            files = self.train_files()
            n = sum(_num_motions(Path(f)) for f in files)
            _, pool = split_indices(n, c.val_fraction, seed)  # the held-out motions of seed
            k = c.train_eval_motions
        else:
            files = [str(self.data_file(eval_set))]
            pool = np.arange(_num_motions(Path(files[0])))
            k = c.test_motions
        pick = np.sort(rng.choice(pool, size=min(k, len(pool)), replace=False))
        return files, [int(i) for i in pick]

    def rows(self) -> list[str]:
        """The prediction rows of every evaluated set (without the NLL and MCMC rows)."""
        c = self.cfg
        rows = []
        for fam in c.families:
            rows += [fam, fam + VAE_SUFFIX]
        rows += [fam + RECON_SUFFIX + VAE_SUFFIX for fam in c.recon_families]
        return rows

    def predict(self, seed: int) -> None:
        """Predict every row on every evaluated set, the NLL of x*, and the MCMC rows."""
        c = self.cfg
        vae = str(self.checkpoint(seed, "vae"))
        tasks = []
        for eval_set in c.eval_sets:
            files, idx = self.eval_indices(eval_set, seed)
            base = {"files": files, "samples": c.samples, "ttc": c.ttc, "seed": seed, "batch": 32}
            if c.mcmc_family and c.mcmc_motions > 0:
                tasks.append(
                    (
                        "predict",
                        {
                            **base,
                            "indices": idx[: c.mcmc_motions],
                            "encoder": "mcmc",
                            "vae": vae,
                            "predictor": str(self.checkpoint(seed, c.mcmc_family)),
                            "mcmc_chains": c.mcmc_chains,
                            "mcmc_warmup": c.mcmc_warmup,
                            "batch": 8,
                            "out": str(
                                self.prediction(seed, eval_set, c.mcmc_family + MCMC_SUFFIX)
                            ),
                        },
                    )
                )
            for row in self.rows():
                model = row.removesuffix(VAE_SUFFIX)
                use_vae = row.endswith(VAE_SUFFIX)
                tasks.append(
                    (
                        "predict",
                        {
                            **base,
                            "indices": idx,
                            "encoder": "amortized" if use_vae else "none",
                            "vae": vae if use_vae else None,
                            "predictor": str(self.checkpoint(seed, model)),
                            "out": str(self.prediction(seed, eval_set, row)),
                        },
                    )
                )
            tasks.append(
                (
                    "nll",
                    {
                        "files": files,
                        "indices": idx,
                        "vae": vae,
                        "nll_samples": c.nll_samples,
                        "seed": seed,
                        "out": str(self.prediction(seed, eval_set, NLL_ROW)),
                    },
                )
            )
        self._run(f"predict (seed {seed})", tasks)
        self.mark_done(seed)

    def drive_row(self) -> str:
        """The family whose uncertainty colours the drive figure (a stochastic one if any)."""
        stochastic = [f for f in self.cfg.families if f != "deterministic"]
        return (stochastic or list(self.cfg.families))[0]

    def drives(self) -> None:
        """Drive through each ``drive_envs`` environment and predict along it (seed 0 models)."""
        c = self.cfg
        if not c.drive_envs or c.drive_steps < 1:
            return
        t0 = time.perf_counter()
        for env in c.drive_envs:
            path = self.drive_file(env)
            from ppl_ood.experiment_tasks import checkpoint_sha256, stored_request

            request = {
                "env": env,
                "steps": c.drive_steps,
                "seed": c.data_seed,
                "family": self.drive_row(),
                "samples": c.samples,
                "ttc": c.ttc,
                "family_sha256": checkpoint_sha256(self.checkpoint(0, self.drive_row())),
                "vae_sha256": checkpoint_sha256(self.checkpoint(0, "vae")),
            }
            if path.is_file() and stored_request(path) == json.loads(json.dumps(request)):
                continue
            _drive_and_predict(self, env, request, path)
        self._time("drives", time.perf_counter() - t0)


def _drive_and_predict(run: Run, env: str, request: dict, path: Path) -> None:
    import torch

    from ppl_ood.checkpoint import load_family, load_vae
    from ppl_ood.data.drive import drive
    from ppl_ood.experiment_tasks import _write_h5
    from ppl_ood.inference.predictive import images_from_uint8, posterior_predictive
    from ppl_ood.sim.scenarios import get_env
    from ppl_ood.sim.world import World

    t0 = time.perf_counter()
    with World(get_env(run.cfg.scenario, env)) as world:
        rec = drive(world, request["steps"], seed=request["seed"])
        top, extent = world.top_down()
    fam = load_family(run.checkpoint(0, request["family"]))
    vae = load_vae(run.checkpoint(0, "vae"))
    x = images_from_uint8(rec.images)  # (T, 3, 36, 64)
    a = torch.as_tensor(rec.plans)  # (T, 16)
    arrays = {
        "poses": rec.poses,
        "images": rec.images,
        "plans": rec.plans,
        "collided": rec.collided,
        "top_down": top,
        "extent": np.asarray(extent),
    }
    for name, encoder in (("vae", "amortized"), ("none", "none")):
        res = posterior_predictive(
            vae,
            fam,
            x,
            a,
            encoder=encoder,
            num_samples=request["samples"],
            ttc=request["ttc"],
            seed=request["seed"],
        )
        arrays[f"ttc_std_{name}"] = res.ttc_std.numpy()
        arrays[f"ttc_mean_{name}"] = res.ttc_mean.numpy()
    _write_h5(path, arrays, request, time.perf_counter() - t0)
