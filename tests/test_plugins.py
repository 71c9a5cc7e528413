"""User code through the registries: a family and an encoder posterior defined outside the package.

The plugin module below is written to a temporary folder and loaded only by the user's choice
(``--plugin``, ``plugins = [...]``, an installed entry point). It trains with ``ppl-ood train``,
predicts from its checkpoint, and is a row of a tiny ``reproduce`` of a user TOML; a checkpoint
naming an unregistered family is refused without importing anything.
"""

from __future__ import annotations

import json
import sys
import textwrap

import pytest

from ppl_ood.checkpoint import CheckpointError, save_checkpoint
from ppl_ood.cli import main as cli_main
from ppl_ood.models.io import load_family
from ppl_ood.registry import ENCODERS, FAMILIES, register_family
from ppl_ood.testing import TINY_NET

PLUGIN = textwrap.dedent(
    '''
    """A user's plugin: one family and one encoder posterior (under 40 lines)."""
    from ppl_ood import get_family, register_encoder, register_family
    from ppl_ood.inference.encoders import EncoderDraws, EncoderPosterior, repeat_z


    @register_family("mine")
    class Mine(type(get_family("deterministic"))):
        """A deterministic family under a name of its own (a user's family)."""


    @register_encoder("encoder_mean")
    class EncoderMean(EncoderPosterior):
        """z = the encoder mean for every sample: no spread from z at all."""

        stochastic = False

        def draw(self, vae, images, num_samples, seed):
            loc, _ = vae.encode(images)  # (B, D)
            return EncoderDraws(z=repeat_z(loc, num_samples))  # (S, B, D)
    '''
)

TOML = textwrap.dedent(
    """
    [experiment]
    name = "mine"
    description = "textures with a user's family and encoder"
    scenario = "textures"
    train_envs = ["train_a"]
    test_envs = ["test"]
    plugins = ["my_plugin"]

    [common]
    data_seed = 0
    val_fraction = 0.25
    families = ["deterministic", "mine"]
    encoders = ["none", "amortized", "encoder_mean"]
    batch_size = 16
    lr = 1e-3
    patience = 2
    recon_families = []
    ttc = "expected"
    nll_samples = 2
    recon_images = 1
    latent_images = 3
    latent_samples = 2

    [vae]
    likelihood = "continuous_bernoulli"

    [families.mine]
    rule = "uncertainty"

    [presets.tiny]
    motions = 48
    predictor_epochs = 1
    samples = 3
    test_motions = 24
    train_eval_motions = 12

    [presets.tiny.vae]
    epochs = 1
    """
)


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    (tmp_path / "my_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    FAMILIES.unregister("mine")
    ENCODERS.unregister("encoder_mean")
    sys.modules.pop("my_plugin", None)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("plugdata")
    argv = ["generate", "--scenario", "textures", "--env", "train_a", "--motions", "40",
            "--seed", "3", "--workers", "1", "--out", str(out), "--no-progress"]  # fmt: skip
    assert cli_main(argv) == 0
    return out / "textures" / "train_a.h5"


def test_plugin_family_and_encoder_train_and_predict_from_the_cli(plugin_dir, tiny_data, capsys):
    fam_dir, vae_dir = plugin_dir / "ck_mine", plugin_dir / "ck_vae"
    common = ["--data", str(tiny_data), "--epochs", "1", "--no-progress"]
    argv = ["train", "predictor", "--family", "mine", "--out", str(fam_dir), *common]
    assert cli_main(["--plugin", "my_plugin", *argv]) == 0
    meta = json.loads((fam_dir / "meta.json").read_text())
    assert meta["family"] == "mine"
    assert "my_plugin" not in json.dumps(meta)  # the name, never a module path
    vae_args = ["train", "vae", "--latent-dim", "4", "--out", str(vae_dir), *common]
    assert cli_main(vae_args) == 0
    out = plugin_dir / "pred.json"
    pred = ["predict", "--vae", str(vae_dir), "--predictor", str(fam_dir), "--encoder",
            "encoder_mean", "--data", str(tiny_data), "--samples", "3", "--limit", "4",
            "--decode", "mean", "--out", str(out), "--no-progress",
            "--plugin", "my_plugin"]  # fmt: skip
    assert cli_main(pred) == 0
    d = json.loads(out.read_text())
    assert d["config"]["family"] == "mine" and d["config"]["encoder"] == "encoder_mean"
    # a point-estimate family, a point encoder and mean decoding: no spread at all
    assert all(m["ttc_std"] < 1e-6 for m in d["motions"])


def test_a_checkpoint_of_an_unregistered_family_is_refused_without_importing(plugin_dir):
    from ppl_ood.models.families import DeterministicFamily

    class Other(DeterministicFamily):
        """Registered only while saving."""

    from ppl_ood.models.io import save_family

    register_family("other_for_test", Other)
    save_family(plugin_dir / "ck", Other(net_config=TINY_NET))
    FAMILIES.unregister("other_for_test")
    with pytest.raises(CheckpointError, match=r"'other_for_test'.*not registered.*--plugin"):
        load_family(plugin_dir / "ck")
    # a family "name" that looks like a module path imports nothing either
    save_checkpoint(plugin_dir / "evil", {"a": __import__("torch").zeros(1)},
                    {"kind": "family", "family": "my_plugin:Mine"})  # fmt: skip
    with pytest.raises(CheckpointError, match="not registered"):
        load_family(plugin_dir / "evil")
    assert "my_plugin" not in sys.modules


def test_cli_without_the_plugin_names_the_fix(plugin_dir, tiny_data, capsys):
    argv = ["train", "predictor", "--family", "mine", "--data", str(tiny_data),
            "--out", str(plugin_dir / "x"), "--epochs", "1"]  # fmt: skip
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert "unknown name 'mine'" in err and "--plugin MODULE" in err and "deterministic" in err
    assert cli_main(["--plugin", "no_such_module_xyz", *argv]) == 2
    assert "cannot import plugin module 'no_such_module_xyz'" in capsys.readouterr().err


def test_plugin_rows_in_a_tiny_reproduce_of_a_user_toml(plugin_dir):
    from ppl_ood.experiment import load_experiment, reproduce

    path = plugin_dir / "my.toml"
    path.write_text(TOML)
    cfg = load_experiment(path, "tiny")
    assert cfg.vae["likelihood"] == "continuous_bernoulli" and "mine" in cfg.families
    report = reproduce(cfg, plugin_dir / "run", workers=1, progress=False)
    table = (plugin_dir / "run" / "table.md").read_text()
    for method in ("mine", "mine + VAE", "mine + VAE (ENCODER_MEAN)", "Deterministic + VAE"):
        assert f"| {method} |" in table, method
    vae_meta = json.loads((plugin_dir / "run/seed_0/checkpoints/vae/meta.json").read_text())
    assert vae_meta["config"]["likelihood"] == "continuous_bernoulli"
    assert set(report["sets"]) == {"test", "train"}


def test_plugins_from_an_installed_entry_point(tmp_path, monkeypatch):
    import ppl_ood.registry as registry

    (tmp_path / "ep_plugin.py").write_text(
        "from ppl_ood import register_rule\n"
        "from ppl_ood.evaluation.rules import DeterministicRule\n"
        "@register_rule('always_mu')\n"
        "class AlwaysMu(DeterministicRule):\n"
        "    '''The deterministic rule under another name.'''\n"
    )
    dist = tmp_path / "ep_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[ppl_ood.plugins]\nmine = ep_plugin\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_loaded_entry_points", False)
    try:
        assert "always_mu" in registry.RULES.names()
    finally:
        registry.RULES.unregister("always_mu")
        sys.modules.pop("ep_plugin", None)


def test_registering_badly_is_refused():
    from ppl_ood.registry import register_encoder, register_likelihood

    with pytest.raises(TypeError, match="expected a subclass of PredictorFamily"):
        register_family("x_for_test", object)
    with pytest.raises(ValueError, match="already registered"):
        register_family("deterministic", type("D", (FAMILIES.get("bbb"),), {}))
    with pytest.raises(ValueError, match="lower-case identifier"):
        register_encoder("Bad Name", object)
    with pytest.raises(TypeError, match="PixelLikelihood"):
        register_likelihood("x_for_test", int)


def test_reproduce_plugin_option_reaches_the_worker_processes(plugin_dir):
    from ppl_ood.experiment import load_experiment

    path = plugin_dir / "my.toml"
    path.write_text(TOML.replace('plugins = ["my_plugin"]', "plugins = []"))
    cfg = load_experiment(path, "tiny", plugins=["my_plugin"])
    assert cfg.plugins == ("my_plugin",)  # so every task spec carries it to its worker
