"""Sub-commands of ``ppl-ood`` for training and prediction.

- ``ppl-ood train vae --data FILE.h5 [FILE.h5 ...] --out DIR [--epochs N --seed K --workers W
  --likelihood L --latent-dim D --batch-size B --val-fraction F --resume]``
- ``ppl-ood train predictor --family NAME --data FILE.h5 [...] --out DIR [--epochs N --seed K
  --workers W --members K --option KEY=VALUE ... --batch-size B --val-fraction F --resume]``
- ``ppl-ood predict --vae DIR --predictor DIR --encoder NAME --data FILE.h5
  --samples S [--limit N] [--seed K] [--ttc METHOD] [--decode sample|mean] [--batch-size B]
  [--encoder-option KEY=VALUE ...] [--mcmc-warmup W] [--mcmc-chains C] --out FILE.json``: per motion
  the mean and standard deviation of the time to collision and the per-step mean collision
  probabilities, plus the run's config (and, for ``mcmc``, its diagnostics; the arviz InferenceData
  goes next to FILE.json as ``FILE.mcmc/chunk_KKK/mcmc.nc``). One set of S weight draws serves the
  whole run (each motion's estimate is still an S-sample Monte Carlo estimate); the ``collided``
  labels are copied into each row for evaluation.

Names (family, encoder, likelihood, TTC method) are checked against their registries before any
data is read; an unknown one exits with status 2 and lists the registered names (a plugin's
parts are registered by ``--plugin MODULE``). ``--option`` / ``--encoder-option`` values are read
as JSON where they parse (``5``, ``0.1``, ``true``, ``"x"``) and as strings otherwise. Heavy
imports happen inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ppl_ood.cli.common import (
    add_device,
    add_engine,
    add_precision,
    check_device,
    engine_of,
    file_out,
    number_in,
    positive,
)
from ppl_ood.cli.guard import check_checkpoint_out, check_prediction_out, refuse_overlap
from ppl_ood.data.checks import check_seed

#: The largest ``--lr``: Adam steps of more than 1 per unit gradient only diverge.
MAX_LR = 1.0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``train vae``, ``train predictor`` and ``predict`` to ``sub``."""
    train = sub.add_parser("train", help="train the VAE or a predictor family by SVI")
    tsub = train.add_subparsers(dest="what", metavar="WHAT", required=True)

    p = tsub.add_parser("vae", help="train the VAE on the images of motions files")
    _common_train(p)
    p.add_argument("--likelihood", default=None, help="pixel likelihood (default: the VAE's)")
    p.add_argument("--latent-dim", type=int, default=32, help="latent dimensions (default 32)")
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE",
        help="another VAE constructor option (repeatable), e.g. pixel_scale=pixel",
    )  # fmt: skip
    p.set_defaults(handler=_train_vae)

    p = tsub.add_parser("predictor", help="train a Bayesian family of the collision predictor")
    _common_train(p)
    p.add_argument("--family", required=True, help="family name (e.g. deterministic, bbb)")
    p.add_argument(
        "--members", type=int, default=None,
        help="ensemble members K (families with a num_members option, e.g. bootstrap)",
    )  # fmt: skip
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE",
        help="a family constructor option (repeatable), e.g. prior=scale_mixture",
    )  # fmt: skip
    p.set_defaults(handler=_train_predictor)

    p = sub.add_parser(
        "predict",
        help="posterior-predictive time to collision for the motions of a file",
        description="For each motion of --data: S samples of (z, x, w) -> per-step collision "
        "probabilities -> time to collision (paper eq. our_integral); writes the mean and std "
        "of the time and the mean probabilities per motion to --out (JSON).",
    )
    p.add_argument("--vae", type=Path, default=None, help="VAE checkpoint folder")
    p.add_argument("--predictor", type=Path, required=True, help="family checkpoint folder")
    p.add_argument("--encoder", default="amortized", help="amortized | mcmc | none | a plugin's")
    p.add_argument(
        "--encoder-option", action="append", default=[], metavar="KEY=VALUE",
        help="an encoder-posterior option (repeatable), e.g. num_starts=2 for mcmc",
    )  # fmt: skip
    p.add_argument("--data", type=Path, required=True, help="motions file FILE.h5")
    p.add_argument("--samples", type=int, default=100, help="Monte Carlo samples S (100)")
    p.add_argument("--limit", type=int, default=None, help="use the first N motions only")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--ttc", default="expected", help="time-to-collision method (expected)")
    p.add_argument("--decode", default="sample", help="x from z: sample (paper) | mean")
    p.add_argument("--batch-size", type=int, default=64, help="motions per pass (default 64)")
    p.add_argument("--mcmc-warmup", type=int, default=None, help="mcmc: warm-up steps (100)")
    p.add_argument("--mcmc-chains", type=int, default=None, help="mcmc: chains per image (2)")
    p.add_argument(
        "--out", type=file_out, required=True,
        help="output FILE.json (a file name: a folder, or a name ending in /, is refused)",
    )  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace an earlier --out FILE.json")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_precision(p)
    add_device(p)
    add_engine(p)
    p.set_defaults(handler=_predict)


def _common_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, nargs="+", required=True, help="motions files FILE.h5")
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder DIR")
    p.add_argument("--epochs", type=int, default=20, help="maximum epochs (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--batch-size", type=int, default=64, help="minibatch size (default 64)")
    p.add_argument(
        "--lr", type=number_in(0, MAX_LR), default=1e-3,
        help=f"Adam learning rate, a finite number in (0, {MAX_LR:g}] (default 1e-3)",
    )  # fmt: skip
    p.add_argument("--patience", type=int, default=5, help="early-stopping patience (5)")
    p.add_argument(
        "--val-fraction", type=number_in(0, 1, high_open=True), default=0.1,
        help="validation share, in (0, 1) (default 0.1)",
    )  # fmt: skip
    p.add_argument(
        "--resume", action="store_true",
        help="continue the run in DIR: only one of this kind, family and request (as its "
        "train_request.json says); never a finished checkpoint of other settings",
    )  # fmt: skip
    p.add_argument(
        "--force-resume", action="store_true",
        help="with --resume: continue even a run started with other settings or data",
    )  # fmt: skip
    p.add_argument(
        "--overwrite", action="store_true",
        help="start again in DIR: replace a finished checkpoint of this kind, or drop an "
        "interrupted run (not with --resume)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_precision(p)
    add_device(p)
    add_engine(p)


def parse_options(pairs: list[str], arg: str) -> dict:
    """``["k=v", ...]`` -> ``{k: v}``; values parsed as JSON where they parse, else strings."""
    out = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"{arg}: expected KEY=VALUE with KEY an identifier, got {pair!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _check_files(paths: list[Path], arg: str = "--data") -> None:
    from ppl_ood.data.storage import num_motions

    for path in paths:
        if not Path(path).is_file():
            raise FileNotFoundError(f"{arg}: no such file {str(path)!r}; pass a motions .h5 file")
        if num_motions(path) == 0:
            raise ValueError(
                f"{arg}: {path} holds no motions; generate some with `ppl-ood generate "
                "--motions N` (N >= 1)"
            )


def _load(paths: list[Path], limit: int | None = None):
    from ppl_ood.data.loader import load_motions

    m = load_motions([str(p) for p in paths])
    if limit is not None:
        m = m.subset(list(range(min(limit, len(m)))))
    return m


def _train(args: argparse.Namespace, name: str, options: dict) -> int:
    """Both ``train`` commands: build, then :func:`ppl_ood.workflow.train_from_files`."""
    import torch

    from ppl_ood.inference.svi import TrainConfig
    from ppl_ood.lock import output_lock
    from ppl_ood.parallel import run_tasks
    from ppl_ood.ray_engine import ray_gpus
    from ppl_ood.workflow import build_model, drop_resume_states, train_job

    for opt in ("epochs", "workers", "batch_size"):
        positive(getattr(args, opt), "--" + opt.replace("_", "-"))
    check_seed(args.seed, "--seed")
    backend, address = engine_of(args)
    check_device(args.device, backend)
    model = build_model(name, args.seed, options)  # an unknown name or option fails here
    _check_files(args.data)
    refuse_overlap(args.out, "--out", [("--data", d) for d in args.data])
    what = "vae" if name == "vae" else "predictor"
    check_checkpoint_out(args.out, what, args.overwrite, args.resume)  # before the lock is made
    torch.set_num_threads(1)
    cfg = TrainConfig(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, patience=args.patience,
        seed=args.seed, precision=args.precision, device=args.device,
        progress=not args.no_progress,
    )  # fmt: skip
    job = (name, args.seed, options, [str(d) for d in args.data], str(args.out), cfg.to_dict(),
           args.val_fraction, args.resume, args.workers, args.force_resume,
           getattr(args, "plugin", []))  # fmt: skip
    with output_lock(args.out, "--out", "ppl-ood train"):  # checked and written by one writer
        check_checkpoint_out(args.out, what, args.overwrite, args.resume)  # again, now locked
        if backend == "ray":  # the whole training as one task of the cluster
            if not args.resume:  # the worker drops its copy; the write-back removes nothing here
                drop_resume_states(Path(args.out))
            gpus = ray_gpus(args.device, address)
            rec = run_tasks(train_job, [job], desc="train", progress=False, backend="ray",
                            address=address, num_gpus=gpus)[0]  # fmt: skip
        else:
            rec = train_job(*job)
    extra = {} if name == "vae" else {"family": model.family_name}
    print(json.dumps({"out": str(args.out), **extra, **_brief(rec)}))
    return 0


def _train_vae(args: argparse.Namespace) -> int:
    from ppl_ood.models.pixel_likelihood import get_likelihood

    options = {"latent_dim": args.latent_dim, **parse_options(args.option, "--option")}
    if args.likelihood is not None:
        options["likelihood"] = get_likelihood(args.likelihood, "--likelihood").name
    positive(args.latent_dim, "--latent-dim")
    return _train(args, "vae", options)


def _train_predictor(args: argparse.Namespace) -> int:
    from ppl_ood.models.families import family_options
    from ppl_ood.registry import FAMILIES

    FAMILIES.get(args.family, "--family")
    options = parse_options(args.option, "--option")
    if args.members is not None:
        positive(args.members, "--members")
        if "num_members" not in family_options(args.family):
            raise ValueError(
                f"--members: family {args.family!r} has no num_members option (its options: "
                f"{', '.join(family_options(args.family))})"
            )
        options["num_members"] = args.members
    return _train(args, args.family, options)


def _brief(d: dict) -> dict:
    keep = ("epochs_run", "best_epoch", "best_val_loss", "stopped_early", "seconds")
    return {k: d.get(k) for k in keep}


def _predict(args: argparse.Namespace) -> int:
    from ppl_ood.config import choose
    from ppl_ood.evaluation.ttc import TTCMethod
    from ppl_ood.inference.device import resolve_device
    from ppl_ood.inference.encoders import get_encoder
    from ppl_ood.models.joint import DecodeMode

    options = parse_options(args.encoder_option, "--encoder-option")
    for opt, key in (("mcmc_warmup", "warmup_steps"), ("mcmc_chains", "num_chains")):
        value = getattr(args, opt)
        if value is None and args.encoder == "mcmc":
            value = {"warmup_steps": 100, "num_chains": 2}[key]
        if value is not None:
            if args.encoder != "mcmc":
                raise ValueError(f"--{opt.replace('_', '-')}: only for --encoder mcmc")
            options.setdefault(key, value)
    encoder = get_encoder(args.encoder, "--encoder", **options)
    ttc = choose(TTCMethod, args.ttc, "--ttc")
    decode = choose(DecodeMode, args.decode, "--decode")
    if args.vae is None and encoder.needs_vae:
        raise ValueError(
            f"--vae: required for --encoder {encoder.name}; pass the VAE checkpoint folder "
            "(or use --encoder none)"
        )
    for opt in ("samples", "limit", "batch_size", "mcmc_chains"):
        positive(getattr(args, opt), "--" + opt.replace("_", "-"))
    check_seed(args.seed, "--seed")
    backend, address = engine_of(args)
    check_device(args.device, backend)
    if args.encoder == "mcmc" and args.device != "cpu":
        on_cpu = backend == "local" and resolve_device(args.device, "--device").type == "cpu"
        if not on_cpu:
            raise ValueError("--device: the mcmc encoder runs on the CPU only; pass --device cpu")
    _check_files([args.data])
    for arg, path in (("--predictor", args.predictor), ("--vae", args.vae)):
        if path is not None and Path(path).is_file():
            raise FileNotFoundError(
                f"{arg}: {str(path)!r} is a file; pass the checkpoint *folder* (the one holding "
                "meta.json and model.safetensors)"
            )
        if path is not None and not Path(path).is_dir():
            raise FileNotFoundError(f"{arg}: no such checkpoint folder {str(path)!r}")
    inputs = [("--data", args.data), ("--predictor", args.predictor), ("--vae", args.vae)]
    refuse_overlap(args.out, "--out", inputs)
    check_prediction_out(args.out, args.overwrite)

    from ppl_ood.atomic import write_json_atomic
    from ppl_ood.parallel import run_tasks
    from ppl_ood.ray_engine import ray_gpus
    from ppl_ood.workflow import predict_job

    job = {
        "predictor": str(args.predictor), "vae": None if args.vae is None else str(args.vae),
        "data": str(args.data), "limit": args.limit, "encoder": encoder.name,
        "options": options, "samples": args.samples, "ttc": ttc.value, "decode": decode.value,
        "seed": args.seed, "batch": args.batch_size, "progress": not args.no_progress,
        "precision": args.precision, "device": args.device,
        "record_dir": str(args.out.with_suffix(f".{encoder.name}")),
        "plugins": getattr(args, "plugin", []),
    }  # fmt: skip
    from ppl_ood.lock import output_lock

    with output_lock(args.out, "--out", "ppl-ood predict"):  # one writer per output
        check_prediction_out(args.out, args.overwrite)  # again, now that no one else writes
        if backend == "ray":  # the whole prediction as one task of the cluster
            gpus = ray_gpus(args.device, address)
            out = run_tasks(predict_job, [(job,)], desc="predict", progress=False,
                            backend="ray", address=address, num_gpus=gpus)[0]  # fmt: skip
        else:
            out = predict_job(job)
        n = out["config"]["motions"]
        write_json_atomic(args.out, out, indent=1, sort_keys=False)  # strict JSON
    print(f"ppl-ood predict: wrote {n} motions to {args.out}", file=sys.stderr)
    return 0
