"""bf16 autocast (``precision``): the option is checked, reaches training and prediction, and
changes results only within the stated tolerances."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from ppl_ood.config import UnknownNameError
from ppl_ood.experiment.tasks import checkpoint_matches
from ppl_ood.inference.precision import Precision, autocast, precision_of
from ppl_ood.inference.predictive import posterior_predictive
from ppl_ood.inference.svi import TrainConfig, train_family, train_vae
from ppl_ood.models.families import get_family
from ppl_ood.models.vae import VAE

SMALL_NET = {"channels": [8, 8, 8, 8], "feature_dim": 32, "hidden_dim": 16, "head_dim": 8}


def _motions(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(n, 3, 36, 64, generator=g).mul(255).round() / 255
    actions = torch.rand(n, 16, generator=g) * 2 - 1
    crash = torch.randint(0, 17, (n, 1), generator=g)
    collided = (torch.arange(16) >= crash).float()
    return SimpleNamespace(images=images, actions=actions, collided=collided)


def _split(n=64):
    m = _motions(n)
    take = lambda s: SimpleNamespace(**{k: v[s] for k, v in vars(m).items()})  # noqa: E731
    return take(slice(0, 48)), take(slice(48, n))


def test_unknown_precision_names_the_argument_and_the_choices():
    with pytest.raises(UnknownNameError, match=r"precision.*auto, bf16, fp32"):
        TrainConfig(precision="fp16")
    with pytest.raises(UnknownNameError, match="--precision"):
        precision_of("half", "--precision")
    assert TrainConfig(precision=Precision.BF16).precision == "bf16"  # stored as its name


def test_autocast_is_a_no_op_for_fp32_and_bf16_otherwise():
    a, b = torch.randn(8, 8), torch.randn(8, 8)
    with autocast("fp32"):
        assert (a @ b).dtype == torch.float32
    with autocast("bf16"):
        assert (a @ b).dtype == torch.bfloat16


def test_bf16_vae_training_runs_in_bf16_and_warns(tmp_path):
    """The option reaches the steps (the losses differ a little from fp32's, within 1 % over
    two tiny epochs) and warns: on real data it diverged (docs/models.md)."""
    train, val = _split()
    recs = {}
    for p in ("fp32", "bf16"):
        torch.manual_seed(0)
        vae = VAE(latent_dim=4, channels=(8, 8, 8))
        cfg = TrainConfig(epochs=2, batch_size=16, precision=p, progress=False)
        if p == "bf16":
            with pytest.warns(UserWarning, match="diverged"):
                recs[p] = train_vae(vae, train, val, cfg, out_dir=tmp_path / p)
        else:
            recs[p] = train_vae(vae, train, val, cfg, out_dir=tmp_path / p)
        assert next(vae.parameters()).dtype == torch.float32  # weights stay fp32
    lo, hi = recs["fp32"].val_losses, recs["bf16"].val_losses
    assert all(abs(x - y) / abs(x) < 0.01 for x, y in zip(lo, hi, strict=True))
    assert recs["bf16"].val_losses != recs["fp32"].val_losses  # bf16 did run


def test_bf16_family_training_and_prediction_match_fp32():
    train, val = _split()
    fams = {}
    for p in ("fp32", "bf16"):
        fam = get_family("bbb", net_config=SMALL_NET, seed=0)
        cfg = TrainConfig(epochs=2, batch_size=16, precision=p, progress=False)
        rec = train_family(fam, train, val, cfg)
        fams[p] = (fam, rec)
    v32, v16 = fams["fp32"][1].val_losses[-1], fams["bf16"][1].val_losses[-1]
    assert abs(v32 - v16) / v32 < 0.01
    torch.manual_seed(0)
    vae = VAE(latent_dim=4, channels=(8, 8, 8))
    fam = fams["fp32"][0]
    out = {
        p: posterior_predictive(vae, fam, val.images, val.actions, num_samples=16, seed=3,
                                precision=p)
        for p in ("fp32", "bf16")
    }  # fmt: skip
    assert out["bf16"].config["precision"] == "bf16" and out["fp32"].config["precision"] == "fp32"
    assert out["bf16"].probs.dtype == torch.float32  # outputs are fp32 under autocast
    # the same draws of z and w: probabilities within 0.02, the mean TTC within 0.05 s
    assert (out["bf16"].probs - out["fp32"].probs).abs().max() < 0.02
    assert (out["bf16"].ttc_mean - out["fp32"].ttc_mean).abs().max() < 0.05


def test_checkpoint_without_precision_counts_as_fp32(tmp_path):
    """A checkpoint written before the option existed is still the fp32 stage's output."""
    import json

    train, val = _split()
    out = tmp_path / "vae"
    torch.manual_seed(0)
    vae = VAE(latent_dim=4, channels=(8, 8, 8))
    cfg = TrainConfig(epochs=1, batch_size=16, progress=False)
    train_vae(vae, train, val, cfg, out_dir=out)
    meta = json.loads((out / "meta.json").read_text())
    meta["train_config"].pop("precision")  # what a checkpoint from before the option holds
    meta.pop("meta_sha256")  # and before the seal
    (out / "meta.json").write_text(json.dumps(meta))
    spec = {"out": str(out), "train_files": [], "vae": None}
    meta_prov = meta.get("provenance") or {}
    assert not meta_prov.get("files")  # no data files: the check compares an empty list
    assert checkpoint_matches(spec, vae.config(), cfg.to_dict())
    bf16 = TrainConfig(epochs=1, batch_size=16, precision="bf16", progress=False)
    assert not checkpoint_matches(spec, vae.config(), bf16.to_dict())


def test_auto_is_bf16_only_where_the_cpu_has_native_bf16(monkeypatch):
    """``auto``: bf16 prediction on AMX/AVX512-BF16, fp32 on AVX2-only CPUs; training fp32."""
    import ppl_ood.inference.precision as prec
    from ppl_ood.inference.precision import resolve_precision

    for flags, want in [({"avx2", "fma"}, Precision.FP32), ({"avx2", "amx_bf16"}, Precision.BF16),
                        ({"avx512f", "avx512_bf16"}, Precision.BF16)]:  # fmt: skip
        monkeypatch.setattr(prec, "cpu_flags", lambda f=flags: frozenset(f))
        assert resolve_precision("auto") is want
        assert resolve_precision("auto", training=True) is Precision.FP32
        assert resolve_precision("bf16") is Precision.BF16  # asked for by name: as asked
        assert TrainConfig(precision="auto").precision == "fp32"  # stored resolved
    monkeypatch.setattr(prec, "cpu_flags", lambda: frozenset({"avx2"}))
    with autocast("auto"):
        assert (torch.randn(4, 4) @ torch.randn(4, 4)).dtype == torch.float32
    with pytest.raises(UnknownNameError, match="precision"):
        resolve_precision("fastest")


def test_cpu_flags_are_read_from_proc_cpuinfo():
    from ppl_ood.inference.precision import cpu_flags

    flags = cpu_flags()
    assert isinstance(flags, frozenset)
    if flags:  # Linux: every x86-64 CPU of this project's kind has SSE2
        assert "sse2" in flags or "fp" in flags or "asimd" in flags
