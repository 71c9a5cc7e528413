"""What the fault suites share (``tests/test_faults*.py``): file digests, a CLI call, tiny models.

Not a test module: pytest puts ``tests/`` on ``sys.path``; ``conftest.py`` registers it as a
plugin, so ``made`` is a fixture of every suite, and the helpers are imported from here.
"""

from __future__ import annotations

import hashlib

import pytest

from ppl_ood.cli import main


def sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree_sha(folder):  # files by content, folders by name (a new empty folder counts)
    return {str(p.relative_to(folder)): sha(p) if p.is_file() else "dir"
            for p in sorted(folder.rglob("*"))}  # fmt: skip


def run(argv, capsys):
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A tiny dataset, a 1-epoch predictor and a 1-epoch VAE (through the CLI)."""
    from ppl_ood.data.generate import generate_env
    from ppl_ood.sim.scenarios import get_env

    root = tmp_path_factory.mktemp("faults")
    data = root / "train_a.h5"
    generate_env(get_env("textures", "train_a"), 40, 0, data, progress=False)
    det = root / "det1"
    vae = root / "vae"
    common = ["--data", data, "--epochs", "1", "--batch-size", "16", "--no-progress"]
    assert main([str(a) for a in ["train", "predictor", "--family", "deterministic", *common,
                                  "--out", det]]) == 0  # fmt: skip
    assert main([str(a) for a in ["train", "vae", *common, "--latent-dim", "4", "--out", vae]]) == 0
    return {"root": root, "data": data, "det": det, "vae": vae}


def _predict(made, out, *extra):
    return ["predict", "--predictor", made["det"], "--encoder", "none", "--data", made["data"],
            "--limit", "4", "--samples", "2", "--no-progress", "--out", out, *extra]  # fmt: skip
