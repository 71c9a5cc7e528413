"""``--device``: names checked, CUDA refused plainly where there is none, ``auto`` = the CPU here.

On a machine with CUDA the same commands run there (the checks below that need its absence are
skipped); every tensor of a family follows ``.to()`` (tests/models/test_models_families.py).
"""

from __future__ import annotations

import json

import pytest
import torch

from ppl_ood.cli import main
from ppl_ood.inference.device import resolve_device
from ppl_ood.inference.records import TrainConfig

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")


def test_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match=r"--device: must be one of \['cpu', 'cuda', 'auto'\]"):
        resolve_device("gpu")
    with pytest.raises(ValueError, match="device: must be cpu, cuda, cuda:K or auto"):
        TrainConfig(device="tpu")
    assert TrainConfig(device="cuda").device == "cuda"  # a name only: checked when training


@NO_CUDA
def test_cuda_where_there_is_none_is_refused_before_any_work(tmp_path, capsys):
    from ppl_ood.experiment import load_experiment, reproduce

    with pytest.raises(ValueError, match="--device: cuda is not available here"):
        resolve_device("cuda")
    code = main(["train", "vae", "--data", str(tmp_path / "none.h5"), "--device", "cuda",
                 "--out", str(tmp_path / "v")])  # fmt: skip
    assert code == 2 and "--device: cuda is not available here" in capsys.readouterr().err
    with pytest.raises(ValueError, match="device: cuda is not available"):
        reproduce(load_experiment("textures", "quick", {"device": "cuda"}), tmp_path / "run")
    assert not (tmp_path / "run").exists() and not (tmp_path / "v").exists()
    with pytest.raises(ValueError, match="device: must be one of"):
        load_experiment("textures", "quick", {"device": "gpu"})


@pytest.fixture(scope="module")
def data(make_motions):
    return make_motions(24)


def test_auto_and_cpu_give_the_default_results(data, tmp_path):
    outs = {}
    engines = {"default": [], "cpu": ["--device", "cpu"], "auto": ["--device", "auto"]}
    for name, extra in engines.items():
        ck = tmp_path / name / "bbb"
        assert main(["train", "predictor", "--family", "bbb", "--data", str(data), "--epochs", "1",
                     "--batch-size", "8", "--no-progress", "--out", str(ck), *extra]) == 0
        out = tmp_path / name / "p.json"
        assert main(["predict", "--predictor", str(ck), "--encoder", "none", "--data", str(data),
                     "--samples", "3", "--no-progress", "--out", str(out), *extra]) == 0
        outs[name] = ((ck / "model.safetensors").read_bytes(),
                      json.loads(out.read_text())["motions"])  # fmt: skip
    if not torch.cuda.is_available():
        assert outs["cpu"] == outs["default"] == outs["auto"]
    else:  # pragma: no cover - on a GPU machine auto is CUDA: other random streams
        assert outs["cpu"] == outs["default"]
