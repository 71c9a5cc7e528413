"""Device check: a tiny ``reproduce`` on ``--device cuda`` against the CPU, and a bench there.

The project builds and passes its tests without a GPU; this script is what a session that has
one runs once (one short call), and its JSON is the record:

1. the same tiny textures run (the test suite's sizes: 48 motions per environment, one epoch)
   twice, ``device = "cpu"`` and ``device = "cuda"``, from the same data; the in-distribution
   scores (AUROC, Brier, ECE at 2 s on the held-out training-environment motions) of every row
   compared, with the tolerance stated in the output (floating-point order differs on a GPU,
   so the models differ a little after training; the check is that they agree in
   distribution, not bit for bit);
2. a decision benchmark on the device: the families' posterior predictive with the VAE on a
   batch of B = 32 motions at S = 32 (the quick preset's), fp32 and bf16, seconds per motion
   beside the same on the CPU (one thread) in the same run.

Usage::

    python scripts/check_device.py --out runs/check_device.json      # needs CUDA
    python scripts/check_device.py --out runs/check_device.json --allow-cpu  # dry run on CPU

Without CUDA it writes ``{"cuda": false, ...}`` and exits 0 (``--require`` makes that exit 2),
so that it can be run anywhere.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

from ppl_ood.testing import TINY_RUN

#: The tiny run (the sizes of the experiment tests; drives are not part of textures).
TINY = TINY_RUN
#: Largest |cuda - cpu| of an in-distribution score (AUROC/Brier/ECE at 2 s) that passes.
TOLERANCE = 0.15
SCORES = ("auroc_2s", "brier_2s", "ece_2s")


def _tiny_run(root: Path, device: str) -> dict:
    from ppl_ood.experiment import load_experiment, reproduce

    cfg = load_experiment("textures_dense", "quick", {**TINY, "device": device})
    return reproduce(cfg, root / device, workers=1, progress=False)


def compare_runs(cpu: dict, dev: dict, tolerance: float = TOLERANCE) -> dict:
    """Per row the in-distribution scores of both runs and whether they agree."""
    rows, worst = {}, 0.0
    a, b = cpu["sets"]["train"]["scores"], dev["sets"]["train"]["scores"]
    for row in sorted(set(a) & set(b)):
        got = {}
        for key in SCORES:
            x, y = a[row][0].get(key), b[row][0].get(key)
            if x is None or y is None:
                continue
            got[key] = {"cpu": x, "device": y, "diff": abs(x - y)}
            worst = max(worst, abs(x - y))
        rows[row] = got
    return {"rows": rows, "max_diff": worst, "tolerance": tolerance, "ok": worst <= tolerance}


def bench(device: str, precision: str, repeats: int = 5) -> dict:
    """Seconds per motion of every family with the VAE (one draw of analogues, B = S = 32)."""
    import torch

    from ppl_ood.inference.batched import predict_families
    from ppl_ood.models.families import get_family
    from ppl_ood.models.vae import VAE

    torch.manual_seed(0)
    vae = VAE()
    fams = {n: get_family(n) for n in ("deterministic", "bootstrap", "concrete_dropout", "bbb")}
    g = torch.Generator().manual_seed(0)
    x, a = torch.rand(32, 3, 36, 64, generator=g), torch.rand(32, 16, generator=g) * 2 - 1

    def once():
        predict_families(vae, fams, x, a, num_samples=32, batch=32, precision=precision,
                         device=device)  # fmt: skip
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    once()
    best = min(_timed(once) for _ in range(repeats))
    return {"device": device, "precision": precision, "seconds_per_motion": best / 32,
            "families": len(fams)}  # fmt: skip


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    """Run the check; write and print its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="write the record here (JSON)")
    parser.add_argument("--require", action="store_true", help="exit 2 without CUDA")
    parser.add_argument(
        "--allow-cpu", action="store_true", help="without CUDA, run both halves on the CPU"
    )
    args = parser.parse_args(argv)
    import torch

    from ppl_ood.inference.precision import cpu_flags, native_bf16

    cuda = torch.cuda.is_available()
    record: dict = {
        "cuda": cuda,
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "cpu_native_bf16": native_bf16("cpu"),
        "cpu_flags_bf16": sorted(f for f in cpu_flags() if "bf16" in f or "amx" in f),
    }
    device = "cuda" if cuda else ("cpu" if args.allow_cpu else None)
    if device is None:
        record["skipped"] = "no CUDA device here (torch.cuda.is_available() is False)"
    else:
        if cuda:
            record["gpu"] = torch.cuda.get_device_name(0)
        with tempfile.TemporaryDirectory(prefix="ppl_ood_check_device_") as tmp:
            t0 = time.perf_counter()
            cpu = _tiny_run(Path(tmp), "cpu")
            dev = cpu if device == "cpu" else _tiny_run(Path(tmp), device)
            record["reproduce"] = compare_runs(cpu, dev)
            record["reproduce"]["seconds"] = time.perf_counter() - t0
        torch.set_num_threads(1)
        record["bench"] = [bench("cpu", "fp32")]
        if cuda:
            record["bench"] += [bench("cuda", "fp32"), bench("cuda", "bf16")]
    text = json.dumps(record, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if device is None:
        return 2 if args.require else 0
    return 0 if record["reproduce"]["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
