"""The stages of an experiment's run folder (its paths: :mod:`ppl_ood.experiment.layout`).

:class:`Run` turns the config into task specs for
:mod:`ppl_ood.experiment.tasks`; each stage method runs its tasks (in worker processes) and
records its wall time in ``timings.json``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ppl_ood.data.storage import num_motions
from ppl_ood.experiment.config import RUN_IGNORED, TRAIN_SET, ExperimentConfig
from ppl_ood.experiment.layout import NLL_ROW, Row, RunLayout

#: Settings a finished run may change (``reproduce`` then computes only the new predictions).
EXTENSIBLE = ("encoders", "encoder_options")


class Run(RunLayout):
    """The stages of one run folder (its paths: :class:`~ppl_ood.experiment.layout.RunLayout`).

    Args:
        cfg: The resolved experiment.
        root: The run folder.
        workers: Worker processes.
        progress: Show tqdm bars.
        seeds: The number of training seeds of the run (0..seeds-1), or ``None``: those
            finished so far. An encoder that joins other VAEs (``ensemble``) reads the VAEs of
            the run's other seeds.
    """

    def __init__(
        self,
        cfg: ExperimentConfig,
        root: Path,
        workers: int = 2,
        progress: bool = True,
        seeds: int | None = None,
    ) -> None:
        super().__init__(root, cfg.scenario, cfg.train_envs)
        self.cfg = cfg
        self.workers, self.progress = workers, progress
        self.num_seeds = seeds

    def write_config(self) -> None:
        """Write ``config.json``; refuse a folder that holds a run of other settings."""
        from ppl_ood.checkpoint import package_versions
        from ppl_ood.inference.precision import machine_record

        mine = {
            k: v for k, v in self.cfg.to_dict().items() if k not in RUN_IGNORED
        }
        if self.config_file.is_file():
            old = self.read_config()  # refuses one edited by hand
            theirs = old.get("experiment", {})
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            if set(diff) - set(EXTENSIBLE):
                raise ValueError(
                    f"out: {self.root} holds a run of other settings (differing: {diff}); pass "
                    "another --out, or remove that folder to start again"
                )
            # Other encoders only add or drop prediction files (each checked against its
            # request), so the run is extended: its seeds are predicted again, finished files kept.
            done = [] if diff else old.get("seeds", [])
        else:
            done = []
        self.write_config_file(
            {
                "experiment": mine,
                "seeds": done,
                "versions": package_versions(),
                "machine": machine_record(),  # informational: not part of the settings' match
                "source": self.cfg.source,
            },
        )

    def checkpoint_metadata(self) -> dict[str, dict]:
        """``seed_<s>/<model>`` -> the checkpoint metadata of every model of every finished seed.

        Models: the VAE, every family, the rows trained on reconstructions. A missing or
        unreadable checkpoint is left out (the report and its figures read what exists).
        """
        from ppl_ood.checkpoint import CheckpointError, read_metadata
        from ppl_ood.experiment.layout import Row

        out = {}
        for s in self.all_seeds():
            recon = [Row(f, "amortized", recon=True).model for f in self.cfg.recon_families]
            for m in ["vae", *self.cfg.families, *recon]:
                try:
                    out[f"seed_{s}/{m}"] = read_metadata(self.checkpoint(s, m))
                except (CheckpointError, OSError, ValueError):
                    continue
        return out

    def mark_done(self, seed: int) -> None:
        """Record in ``config.json`` that every prediction of ``seed`` is finished."""
        conf = self.read_config()
        conf["seeds"] = sorted(set(conf.get("seeds", [])) | {seed})
        self.write_config_file(conf)

    def _run(self, stage: str, tasks: list[tuple[str, dict]]) -> list[dict]:
        import torch

        from ppl_ood.experiment.tasks import run_task
        from ppl_ood.parallel import run_tasks

        threads = torch.get_num_threads()  # in-process tasks (one worker) set one thread
        t0 = time.perf_counter()
        gpus = 0
        if self.cfg.backend == "ray" and self.cfg.device != "cpu":  # Ray hides GPUs otherwise
            from ppl_ood.ray_engine import ray_gpus

            gpus = ray_gpus(self.cfg.device, self.cfg.ray_address or None)
        try:
            out = run_tasks(
                run_task, tasks, workers=self.workers, desc=stage, progress=self.progress,
                num_gpus=gpus,
            )  # fmt: skip
        finally:
            torch.set_num_threads(threads)
        self.record_time(stage, time.perf_counter() - t0)
        return out

    # ------------------------------------------------------------------ stages
    def data(self) -> None:
        """Generate (or resume) every environment's motions."""
        from ppl_ood.data.generate import generate_many
        from ppl_ood.sim.scenarios import get_env

        c = self.cfg
        envs = list(dict.fromkeys((*c.train_envs, *c.test_envs)))
        dirs = list(c.scenarios_dirs) or None
        jobs = [(get_env(c.scenario, e, dirs), self.data_file(e)) for e in envs]
        t0 = time.perf_counter()
        generate_many(
            jobs, c.motions, c.data_seed, workers=self.workers, resume=True, progress=self.progress
        )
        self.record_time("data", time.perf_counter() - t0)

    def _precision(self, training: bool = False) -> dict:
        """``{"precision": ...}`` for a task spec; empty for fp32.

        ``auto`` is stored as what it means for the task here (fp32 for training; for
        prediction bf16 only on native-bf16 hardware), so that a rerun with ``fp32`` on a
        machine without bf16 finds its files. Run folders made before the option existed (all
        fp32) so still match their requests.
        """
        from ppl_ood.inference.precision import resolve_precision

        dev = "cuda" if str(self.cfg.device).startswith("cuda") else "cpu"
        p = resolve_precision(self.cfg.precision, device_type=dev, training=training).value
        return {} if p == "fp32" else {"precision": p}

    def _device(self, encoder: str | None = None) -> dict:
        """``{"device": ...}`` for a task spec; empty on the CPU (and for the CPU-only mcmc).

        Run here, ``auto`` is stored as what it means here, so that a rerun with ``cpu`` on a
        machine without CUDA finds its predictions; on Ray the workers resolve it.
        """
        d = self.cfg.device
        if d == "auto" and self.cfg.backend == "local":
            from ppl_ood.inference.device import resolve_device

            d = resolve_device(d).type
        return {} if d == "cpu" or encoder == "mcmc" else {"device": d}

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
            "plugins": list(c.plugins),
            "progress": False,
            **self._precision(training=True),
            **self._device(),
            **extra,
        }

    def _family_spec(self, seed: int, fam: str, recon: bool) -> dict:
        row = Row(fam, "amortized" if recon else "none", recon)
        return self._train_spec(
            seed,
            row.model,
            self.cfg.predictor_epochs,
            kind="family",
            family=fam,
            options=self.cfg.family_kwargs(fam),
            vae=str(self.checkpoint(seed, "vae")) if recon else None,
            **({"recon_mode": "fresh"} if recon and self.cfg.recon_mode == "fresh" else {}),
        )

    def train(self, seed: int) -> None:
        """Train the VAE and every family, then the families trained on reconstructions."""
        c = self.cfg
        vae = self._train_spec(
            seed, "vae", c.vae["epochs"], kind="vae", vae_config=c.vae_config()
        )
        first = [("train", vae)]
        first += [("train", self._family_spec(seed, fam, False)) for fam in c.families]
        self._run(f"train (seed {seed})", first)
        recon = [("train", self._family_spec(seed, fam, True)) for fam in c.recon_families]
        if recon:
            self._run(f"train on reconstructions (seed {seed})", recon)

    def eval_indices(self, eval_set: str, seed: int) -> tuple[list[str], list[int]]:
        """The files and motion indices of an evaluated set (a seeded subset)."""
        from ppl_ood.data.loader import split_indices

        c = self.cfg
        rng = np.random.default_rng([c.data_seed, sum(map(ord, eval_set))])
        if eval_set == TRAIN_SET:
            files = self.train_files()
            n = sum(num_motions(Path(f)) for f in files)
            _, pool = split_indices(n, c.val_fraction, seed)  # the held-out motions of seed
            k = c.train_eval_motions
        else:
            files = [str(self.data_file(eval_set))]
            pool = np.arange(num_motions(Path(files[0])))
            k = c.test_motions
        pick = np.sort(rng.choice(pool, size=min(k, len(pool)), replace=False))
        return files, [int(i) for i in pick]

    def rows(self) -> list[Row]:
        """The rows evaluated on every motion of a set (the curves and tables), in table order."""
        c = self.cfg
        rows = []
        for fam in c.families:
            for enc in c.encoders:
                where = c.encoder_setting(enc)
                if where["motions"] == 0 and fam in where["families"]:
                    rows.append(Row(fam, enc))
        rows += [Row(fam, "amortized", recon=True) for fam in c.recon_families]
        return rows

    def subset_rows(self) -> list[Row]:
        """Rows of encoders evaluated on the first ``motions`` motions of each set only (MCMC)."""
        c = self.cfg
        return [
            Row(fam, enc)
            for enc in c.encoders
            for fam in c.families
            if c.encoder_setting(enc)["motions"] > 0 and fam in c.encoder_setting(enc)["families"]
        ]

    def row_map(self) -> dict[str, Row]:
        """Every row by its key (file stem)."""
        return {r.key: r for r in [*self.rows(), *self.subset_rows()]}

    def encoder_options(self, seed: int, encoder: str) -> dict:
        """The encoder's options, with its cache folder where it caches its draws.

        The folder is the seed's ``encoder_cache/<name>`` unless the encoder's table names one.
        """
        from ppl_ood.registry import ENCODERS

        options = self.cfg.encoder_kwargs(encoder)
        cls = ENCODERS.get(encoder, "encoders")
        key = cls.cache_option
        if key is not None and key not in options:
            options[key] = str(self.root / f"seed_{seed}" / "encoder_cache" / encoder)
        key = cls.members_option
        if key is not None and key not in options:
            others = [s for s in self.member_seeds() if s != seed]
            if not others:
                raise ValueError(
                    f"encoders: {encoder!r} joins the VAEs of the run's other seeds, and this "
                    f"run has no other seed; pass --seeds 2 or more, or name the VAEs in its "
                    f"table ([encoders.{encoder}] {key} = [\"DIR\", ...])"
                )
            options[key] = [str(self.checkpoint(s, "vae")) for s in others]
        return options

    def member_seeds(self) -> list[int]:
        """The seeds whose VAEs an ensemble of this run joins: 0..seeds-1 (or those finished)."""
        if self.num_seeds is not None:
            return list(range(self.num_seeds))
        return self.all_seeds() if self.config_file.is_file() else []

    def joins_seeds(self) -> bool:
        """Whether an evaluated encoder reads the VAEs of other seeds (all train first)."""
        from ppl_ood.registry import ENCODERS

        for e in self.cfg.encoders:
            key = ENCODERS.get(e, "encoders").members_option
            if key is not None and key not in self.cfg.encoder_kwargs(e):
                return True
        return False

    def _predict_spec(self, seed: int, row: Row, base: dict, idx: list[int], eval_set: str):
        from ppl_ood.registry import ENCODERS

        c = self.cfg
        where = c.encoder_setting(row.encoder)
        n = where["motions"]
        needs_vae = ENCODERS.get(row.encoder, "encoders").needs_vae
        if not needs_vae:  # nothing is decoded
            base = {k: v for k, v in base.items() if k != "decode"}
        return {
            **base,
            "indices": idx[:n] if n else idx,
            "encoder": row.encoder,
            "encoder_options": self.encoder_options(seed, row.encoder),
            "vae": str(self.checkpoint(seed, "vae")) if needs_vae else None,
            "predictor": str(self.checkpoint(seed, row.model)),
            "batch": where["batch"],
            "out": str(self.prediction(seed, eval_set, row)),
            **self._device(row.encoder),
        }

    def predict(self, seed: int) -> None:
        """Predict every row on every evaluated set, the NLL of x*, and the subset rows.

        The rows of one set and one encoder that reads the VAE form one task
        (:func:`~ppl_ood.experiment.tasks.predict_group_task`): the VAE encodes and decodes each
        batch once for all of them, and the NLL of x* comes from the amortized group's own
        draws (when its K fits in S and the run is fp32). Rows without the VAE stay one task
        each. The largest tasks go first, so that the workers finish together.
        """
        from ppl_ood.registry import ENCODERS

        c = self.cfg
        vae = str(self.checkpoint(seed, "vae"))
        groups: dict[tuple, list[dict]] = {}
        tasks, nlls = [], {}
        for eval_set in c.eval_sets:
            files, idx = self.eval_indices(eval_set, seed)
            base = {"files": files, "samples": c.samples, "ttc": c.ttc, "seed": seed}
            base |= {"decode": c.vae["decode"], "plugins": list(c.plugins), **self._precision()}
            for row in [*self.subset_rows(), *self.rows()]:
                spec = self._predict_spec(seed, row, base, idx, eval_set)
                if ENCODERS.get(row.encoder, "encoders").needs_vae:
                    key = (eval_set, row.encoder, len(spec["indices"]))
                    groups.setdefault(key, []).append(spec)
                else:
                    tasks.append(("predict", spec))
            nlls[eval_set] = {
                "files": files,
                "indices": idx,
                "vae": vae,
                "nll_samples": c.nll_samples,
                "seed": seed,
                "plugins": list(c.plugins),
                "out": str(self.prediction(seed, eval_set, NLL_ROW)),
            }
        shared_nll = c.nll_samples <= c.samples and c.precision == "fp32"
        for (eval_set, encoder, n), rows in groups.items():
            nll = None
            if shared_nll and encoder == "amortized" and n == len(nlls[eval_set]["indices"]):
                nll = nlls.pop(eval_set) | {
                    "from_analogues": True, "samples": c.samples, "batch": rows[0]["batch"],
                    "decode": c.vae["decode"],
                }  # fmt: skip
            tasks.append(("predict_group", {"rows": rows, "nll": nll}))
        tasks += [("nll", spec) for spec in nlls.values()]  # those no group computes

        def cost(task: tuple[str, dict]) -> float:  # decoded images and predictor passes
            kind, spec = task
            if kind == "predict_group":
                r = spec["rows"][0]
                scale = 1000.0 if r["encoder"] in ("mcmc", "smc") else 1.0
                return len(r["indices"]) * r["samples"] * (scale + 0.25 * len(spec["rows"]))
            if kind == "predict":
                return 0.25 * len(spec["indices"]) * spec["samples"]
            return len(spec["indices"]) * spec["nll_samples"]

        tasks.sort(key=cost, reverse=True)
        self._run(f"predict (seed {seed})", tasks)
        self.mark_done(seed)

    def drive_row(self) -> str:
        """The family whose uncertainty colours the drive figure (a stochastic one if any)."""
        from ppl_ood.registry import FAMILIES

        stochastic = [f for f in self.cfg.families if FAMILIES.get(f).stochastic]
        return (stochastic or list(self.cfg.families))[0]

    def drives(self) -> None:
        """Drive through each ``drive_envs`` environment and predict along it (seed 0 models)."""
        c = self.cfg
        if not c.drive_envs or c.drive_steps < 1:
            return
        t0 = time.perf_counter()
        for env in c.drive_envs:
            path = self.drive_file(env)
            from ppl_ood.checkpoint import checkpoint_sha256
            from ppl_ood.config import json_sha256
            from ppl_ood.experiment.tasks import result_done
            from ppl_ood.sim.scenarios import get_env

            spec = get_env(c.scenario, env, list(c.scenarios_dirs) or None)
            request = {
                "env": env,
                "steps": c.drive_steps,
                "seed": c.data_seed,
                "family": self.drive_row(),
                "samples": c.samples,
                "ttc": c.ttc,
                # the drive depends on the models' and the environment's content, not their paths
                "family_sha256": checkpoint_sha256(self.checkpoint(0, self.drive_row())),
                "vae_sha256": checkpoint_sha256(self.checkpoint(0, "vae")),
                "env_sha256": json_sha256(spec.config),
            }
            if result_done(path, request):  # sound (sealed) and of this request
                continue
            _drive_and_predict(self, env, request, path)
        self.record_time("drives", time.perf_counter() - t0)


def _drive_and_predict(run: Run, env: str, request: dict, path: Path) -> None:
    import torch

    from ppl_ood.data.drive import drive
    from ppl_ood.experiment.tasks import write_result
    from ppl_ood.inference.predictive import images_from_uint8, posterior_predictive
    from ppl_ood.models.io import load_family, load_vae
    from ppl_ood.sim.scenarios import get_env
    from ppl_ood.sim.world import World

    t0 = time.perf_counter()
    with World(get_env(run.cfg.scenario, env, list(run.cfg.scenarios_dirs) or None)) as world:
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
    write_result(path, arrays, request, time.perf_counter() - t0)
