"""Every size and value bounded before any allocation or work (issue 24, item 6).

Each test failed on the code before the bounds: a tiny HDF5 declaring millions of motions was
read as gigabytes of zeros, external storage and links were followed, an out-of-range
``hit_kind`` gave a traceback, a resealed VAE config was built before it was refused, TOML values
were refused only after the data stage (or never), and a scenario's spawn area could lie outside
an L-shaped room.
"""

from __future__ import annotations

import json
import shutil

import h5py
import pytest
from faults import run

from ppl_ood.data.storage import (
    MAX_BYTES_ENV,
    DataFileError,
    crash_shares,
    num_motions,
    read_motions,
)

# Data files: declared shapes, memory, links --------------------------------------------------


def _declaring(src, dst, n):
    """A copy of ``src``'s attributes whose datasets declare ``n`` rows, none of them written."""
    with h5py.File(src, "r") as s, h5py.File(dst, "w") as d:
        for k, v in s.attrs.items():
            d.attrs[k] = v
        for name, ds in s.items():
            d.create_dataset(name, shape=(n, *ds.shape[1:]), dtype=ds.dtype,
                             chunks=(256, *ds.shape[1:]), compression="gzip")  # fmt: skip
    return dst


@pytest.mark.parametrize("n", [2_000_000, 1_000_000_000])
def test_a_tiny_file_declaring_millions_of_motions_is_refused_before_reading(
    made, capsys, tmp_path, n
):
    """A 9.8 KB file declaring 2e6 motions made `predict` and `train` allocate 12.9 GiB; one
    declaring 1e9 gave `show` a traceback."""
    huge = _declaring(made["data"], tmp_path / "huge.h5", n)
    assert huge.stat().st_size < 100_000
    with pytest.raises(DataFileError, match=f"huge.h5: declares {n} motions, but dataset"):
        num_motions(huge)
    code, err = run(["show", huge, "--out", tmp_path / "x.png"], capsys)
    assert code == 2 and "huge.h5: declares" in err and "Traceback" not in err
    assert not (tmp_path / "x.png").exists()
    argv = ["train", "predictor", "--family", "deterministic", "--data", huge, "--epochs", "1",
            "--no-progress", "--out", tmp_path / "ck"]  # fmt: skip
    code, err = run(argv, capsys)
    assert code == 2 and "huge.h5: declares" in err and len(err.strip().splitlines()) == 1


def test_a_file_beyond_the_memory_limit_names_the_bytes_the_limit_and_how_to_raise_it(
    made, monkeypatch
):
    """Declared shapes are checked against a memory limit before anything is read."""
    monkeypatch.setenv(MAX_BYTES_ENV, "100000")
    with pytest.raises(DataFileError) as e:
        read_motions(made["data"])
    msg = str(e.value)
    assert "train_a.h5: its 40 motions need" in msg and "(280,640 bytes)" in msg
    assert "(100,000 bytes)" in msg and f"{MAX_BYTES_ENV}=<bytes>" in msg
    monkeypatch.setenv(MAX_BYTES_ENV, "lots")
    with pytest.raises(DataFileError, match=f"\\${MAX_BYTES_ENV}: must be a positive integer"):
        num_motions(made["data"])
    monkeypatch.setenv(MAX_BYTES_ENV, str(10**9))
    assert len(read_motions(made["data"])) == 40


def test_files_that_fit_one_by_one_are_checked_together(made, monkeypatch, tmp_path):
    """The limit held per file: several files that each fit could still exceed it together."""
    from ppl_ood.data.loader import load_motions

    copy = tmp_path / "copy.h5"
    shutil.copy(made["data"], copy)
    monkeypatch.setenv(MAX_BYTES_ENV, "400000")  # one file (280,640 bytes) fits, two do not
    assert len(load_motions([made["data"]])) == 40
    with pytest.raises(DataFileError, match="together their 2 files need"):
        load_motions([made["data"], copy])


def test_a_bootstrap_of_a_million_members_is_refused_before_any_is_built():
    """`num_members` had no upper bound: a resealed checkpoint could ask for 10^6 networks."""
    from ppl_ood.models.families.bootstrap import BootstrapFamily

    with pytest.raises(ValueError, match="num_members"):
        BootstrapFamily(num_members=10**6)


def test_a_predictor_of_gigabytes_is_refused_before_any_weight_is_built():
    """Every width within MAX_WIDTH still let a resealed config ask for 2.3e9 parameters."""
    from ppl_ood.models.predictor import CollisionPredictor

    with pytest.raises(ValueError, match="2,287,643,985 parameters, more than the 50,000,000"):
        CollisionPredictor(channels=(8192, 8192, 8192, 8192))
    with pytest.raises(ValueError, match="image_shape"):
        CollisionPredictor(image_shape=(3, 10**9, 64))
    net = CollisionPredictor()  # the paper's widths: the count is exact
    assert CollisionPredictor.parameter_count((32, 64, 64, 64), 256, 16, 128, 16) == sum(
        p.numel() for p in net.parameters()
    )


def test_datasets_of_different_lengths_are_refused(made, tmp_path):
    """A file whose datasets disagree in their leading length is refused before reading."""
    bad = tmp_path / "bad.h5"
    shutil.copy(made["data"], bad)
    with h5py.File(bad, "r+") as f:
        pose = f["pose"][:30]
        del f["pose"]
        f.create_dataset("pose", data=pose)
    with pytest.raises(DataFileError, match="bad.h5: datasets have different lengths"):
        read_motions(bad)


def _external_storage(f, other):
    images = f["images"][:]
    del f["images"]
    other.write_bytes(b"\x07" * images.nbytes)
    f.create_dataset("images", shape=images.shape, dtype=images.dtype,
                     external=[(str(other), 0, images.nbytes)])  # fmt: skip


def _external_link(f, other):
    with h5py.File(other, "w") as o:
        o.create_dataset("images", data=f["images"][:])
    del f["images"]
    f["images"] = h5py.ExternalLink(str(other), "/images")


def _soft_link(f, other):
    f.move("images", "stash")
    f["images"] = h5py.SoftLink("/stash")


def _virtual(f, other):
    images = f["images"][:]
    with h5py.File(other, "w") as o:
        o.create_dataset("images", data=images)
    del f["images"]
    layout = h5py.VirtualLayout(shape=images.shape, dtype=images.dtype)
    layout[:] = h5py.VirtualSource(str(other), "images", shape=images.shape)
    f.create_virtual_dataset("images", layout)


@pytest.mark.parametrize(
    "edit, message",
    [
        (_external_storage, "dataset 'images' is stored in external file"),
        (_external_link, "'images' is an external link to"),
        (_soft_link, "'images' is a soft link to /stash"),
        (_virtual, "dataset 'images' is a virtual dataset"),
    ],
)
def test_external_storage_links_and_virtual_datasets_are_refused(
    made, capsys, tmp_path, edit, message
):
    """An `images` dataset stored in another file was read, and `show` drew that file's bytes."""
    bad = tmp_path / "bad.h5"
    shutil.copy(made["data"], bad)
    with h5py.File(bad, "r+") as f:
        edit(f, tmp_path / "other.bin")
    with pytest.raises(DataFileError, match=f"bad.h5: {message}"):
        read_motions(bad)
    code, err = run(["show", bad, "--out", tmp_path / "x.png"], capsys)
    assert code == 2 and message.split(" ")[0] in err and not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    "name, value, message",
    [
        ("hit_kind", 200, "row 3 .* hit_kind that is not a code of"),
        ("hit_index", -9, "row 3 .* hit_index below -2"),
        ("hit_step", 16, "row 3 .* hit_step outside \\[-1, 15\\]"),
    ],
)
def test_an_out_of_range_crash_attribution_names_the_file_and_row(
    made, tmp_path, name, value, message
):
    """`hit_kind = 200` in a data file gave a traceback (an IndexError into HIT_KINDS)."""
    bad = tmp_path / "bad.h5"
    shutil.copy(made["data"], bad)
    with h5py.File(bad, "r+") as f:
        f[name][3] = value
    with pytest.raises(DataFileError, match=f"bad.h5: {message}"):
        read_motions(bad)
    if name == "hit_kind":
        with pytest.raises(DataFileError, match=f"bad.h5: {message}"):
            crash_shares(bad)


# Model configs ---------------------------------------------------------------------------------


def test_a_resealed_vae_config_beyond_the_bounds_is_refused_before_any_module_is_built(
    made, tmp_path
):
    """A resealed VAE config with latent_dim = 60000 reached 3.9 GB before it was refused."""
    import time

    from ppl_ood.checkpoint import CheckpointError, write_metadata
    from ppl_ood.models.io import load_vae

    ck = tmp_path / "vae"
    shutil.copytree(made["vae"], ck)
    meta = json.loads((ck / "meta.json").read_text())
    meta["config"]["latent_dim"] = 60000
    write_metadata(ck / "meta.json", meta)
    start = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"latent_dim: must be a positive integer \(at most"):
        load_vae(ck)
    assert time.perf_counter() - start < 1.0  # nothing of 3.9 GB was built


def test_vae_sizes_and_numbers_are_bounded_with_the_bounds_in_the_error():
    """Every VAE config size is bounded (and its parameters counted) before a module is built."""
    from ppl_ood.models.vae import VAE
    from ppl_ood.models.validate import (
        MAX_PARAMETERS,
        vae_parameters,
        validate_num_samples,
    )

    with pytest.raises(ValueError, match=r"channels: .* \(each at most 1024\)"):
        VAE(channels=(8, 4096, 8))
    with pytest.raises(ValueError, match=f"more than the {MAX_PARAMETERS:,} allowed"):
        VAE(latent_dim=1024, channels=(512, 512, 512))
    for bad in ({"kl_weight": float("inf")}, {"kl_weight": float("nan")},
                {"init_log_scale": float("nan")}):  # fmt: skip
        with pytest.raises(ValueError, match="must be a finite number"):
            VAE(**bad)
    with pytest.raises(ValueError, match="num_samples: must be at most 100,000"):
        validate_num_samples(10**9)
    vae = VAE(latent_dim=6, channels=(4, 8, 16), pixel_scale="pixel")
    assert vae_parameters(6, (4, 8, 16), 6) == sum(p.numel() for p in vae.parameters())


# Experiment TOML: every value checked when the file is loaded ---------------------------------


def _experiment(tmp_path, text):
    path = tmp_path / "mine.toml"
    path.write_text('[experiment]\nextends = "textures"\nname = "mine"\n' + text)
    return path


@pytest.mark.parametrize(
    "text, message",
    [
        ("[presets.quick]\nmotions = 1000000000000\n",
         r"\[presets.quick\]: key 'motions' must be an integer in \[1, 1,000,000\]"),
        ("[common]\nnll_samples = 1000000000\n",
         r"\[common\]: key 'nll_samples' must be an integer in \[1, 10,000\]"),
        ("[families.deterministic]\nprior_scale = nan\n",
         r"\[families.deterministic\] prior_scale: must be finite"),
        ("[families.bbb]\nprior_scale = -1.0\n",
         r"\[families.bbb\] prior_scale: must be a finite number > 0"),
        ("[families.bootstrap]\nnum_members = 1000000\n",
         r"\[families.bootstrap\] num_members: must be an integer in \[1, 100\]"),
        ("[families.bbb]\nprior = \"laplace\"\n", r"\[families.bbb\] prior: unknown name"),
        ("[presets.quick.encoders.mcmc]\nwarmup_steps = 1000000000\n",
         r"\[encoders.mcmc\] warmup_steps: must be an integer in \[0, 100,000\]"),
        ("[encoders.mcmc]\nnum_chains = 1000\n",
         r"\[encoders.mcmc\] num_chains: must be an integer in \[1, 64\]"),
        ("[encoders.smc]\nbatch = 0\n", r"\[encoders.smc\] batch must be an integer in \[1,"),
        ("[vae]\nlatent_dim = 60000\n", r"\[vae\]: latent_dim: must be a positive integer"),
        ("[vae]\nkl_weight = inf\n", r"\[vae\]: key 'kl_weight' must be a finite number > 0"),
        ("[presets.quick.vae]\nepochs = 100000000\n", r"key 'epochs' must be an integer in"),
        ("[common]\nlatent_images = 1000\nlatent_samples = 100\n",
         "latent_images \\* latent_samples must be at most 5,000"),
    ],
)  # fmt: skip
def test_experiment_values_are_bounded_when_the_file_is_loaded(tmp_path, text, message):
    """`motions = 10^12` gave a MemoryError, `nll_samples = 10^9` ran for minutes, `prior_scale =
    nan` was refused only after the VAE trained: all are refused at load, naming file and key."""
    from ppl_ood.experiment.load import load_experiment

    path = _experiment(tmp_path, text)
    with pytest.raises(ValueError, match=message) as e:
        load_experiment(path, "quick")
    assert "mine.toml" in str(e.value)


def test_a_cache_dir_that_is_a_file_is_refused_before_any_stage(tmp_path, capsys):
    """`cache_dir` pointing at a file failed only after the SMC work; now `reproduce` refuses
    it at once and writes nothing."""
    note = tmp_path / "notes.txt"
    note.write_text("mine")
    path = _experiment(tmp_path, f'[encoders.smc]\ncache_dir = "{note}"\n')
    out = tmp_path / "run"
    code, err = run(["reproduce", path, "--preset", "quick", "--out", out], capsys)
    assert code == 2 and "[encoders.smc] cache_dir:" in err and "is not a folder" in err
    assert not out.exists() and note.read_text() == "mine"


def test_the_builtin_experiments_stay_within_the_bounds():
    """Every preset of every builtin experiment loads (the bounds are far beyond them)."""
    from ppl_ood.experiment.config import list_experiments
    from ppl_ood.experiment.load import load_experiment

    for name in list_experiments():
        for preset in ("quick", "converged", "paper"):
            load_experiment(name, preset)


# Scenarios ---------------------------------------------------------------------------------------

_TEXTURES = ('[env.one.textures]\nwall = { kind = "plain", colors = [[200, 200, 200]] }\n'
             'floor = { kind = "plain", colors = [[90, 90, 90]] }\n')  # fmt: skip
_L_ROOM = "[[0, 0], [10, 0], [10, 4], [4, 4], [4, 10], [0, 10]]"
_U_ROOM = "[[0, 0], [10, 0], [10, 10], [7, 10], [7, 3], [3, 3], [3, 10], [0, 10]]"


def _scenario(tmp_path, room, extra="", texture=None):
    from ppl_ood.sim.scenarios import get_env

    (tmp_path / "mine.toml").write_text(
        f'[scenario]\nname = "mine"\n[env.one]\nwalls = [{{ points = {room}, closed = true }}]\n'
        f"{extra}\n{texture or _TEXTURES}"
    )
    return get_env("mine", "one", [tmp_path])


@pytest.mark.parametrize(
    "room, extra, message",
    [
        (_L_ROOM, "spawn = [[5, 5, 9, 9]]",
         r"spawn\[0\]'.*not inside the walls' closed polygon.*corner \(5, 5\)"),
        (_U_ROOM, "spawn = [[1, 5, 9, 6]]",
         r"spawn\[0\]'.*not inside the walls' closed polygon.*a wall of the polygon crosses it"),
        (_L_ROOM, "", r"spawn'.*default spawn area .* give spawn = "),
        (_L_ROOM, 'spawn = [[1, 1, 3, 9]]\nobjects = [{ kind = "cone", pose = [8, 8] }]',
         r"objects\[0\].pose'.*outside the walls' closed polygon"),
        ("[[0, 0], [150, 0], [150, 10], [0, 10]]", "", "the plan spans 150 m by 10 m"),
        ("[[0, 0], [8, 0], [8, 6], [0, 6]]",
         'objects = [{ kind = "box", pose = [4, 3], size = [1, 1, 1e9] }]',
         r"objects\[0\].size'.*at most 20.0 m across and 10.0 m high"),
        ("[[0, 0], [8, 0], [8, 6], [0, 6]]",
         'objects = [{ kind = "shelf", pose = [4, 3], size = [1, 0.4, 1], boards = 1000000000 }]',
         r"objects\[0\].boards'.*outside \[1, 32\]"),
    ],
)  # fmt: skip
def test_spawn_areas_and_objects_outside_the_walls_polygon_are_refused(
    tmp_path, room, extra, message
):
    """An L-shaped room's spawn area inside the bounding box but outside the walls: exit 0, the
    car drove outside the room with 0 % crashes. Plans and object sizes are bounded too."""
    from ppl_ood.sim.scenarios import ScenarioError

    with pytest.raises(ScenarioError, match=message):
        _scenario(tmp_path, room, extra)


def test_spawn_areas_inside_the_polygon_are_kept(tmp_path):
    """A spawn area inside the L (touching its walls) and a polyline that ends at its start."""
    spec = _scenario(tmp_path, _L_ROOM, "spawn = [[0, 0, 10, 4], [0, 4, 4, 10]]")
    assert spec.config["spawn"] == [[0.0, 0.0, 10.0, 4.0], [0.0, 4.0, 4.0, 10.0]]
    spec = _scenario(tmp_path, "[[0, 0], [6, 0], [6, 5], [0, 5]]", "scale = 2.0")
    assert spec.config["spawn"] == [[0.0, 0.0, 12.0, 10.0]]


def test_a_texture_with_a_billion_cells_is_refused_naming_the_key(tmp_path, capsys):
    """`cells = 10^9` asked for 6.94 EiB in a traceback."""
    from ppl_ood.sim.scenarios import ScenarioError
    from ppl_ood.sim.textures import make_texture

    texture = _TEXTURES.replace(
        '[[90, 90, 90]] }', '[[90, 90, 90], [1, 2, 3]], cells = 1000000000 }'
    ).replace('kind = "plain", colors = [[90', 'kind = "checkers", colors = [[90')
    with pytest.raises(ScenarioError, match=r"textures.floor.cells'.*outside \[1, 64\]"):
        _scenario(tmp_path, "[[0, 0], [8, 0], [8, 6], [0, 6]]", texture=texture)
    code, err = run(["scenarios", "--scenarios-dir", tmp_path], capsys)
    assert code != 0 and "cells" in err and "Traceback" not in err
    spec = {"kind": "checkers", "colors": [[0, 0, 0], [9, 9, 9]], "cells": 10**9}
    with pytest.raises(ValueError, match=r"cells: must be in \[1, 64\]"):
        make_texture(spec)


def test_the_distance_grid_is_bounded_before_it_is_allocated():
    """Obstacles far apart would allocate a grid of their bounding box: refused above the bound."""
    from ppl_ood.sim.geometry import Box2D, Obstacles

    far = [Box2D(0, 0, 0, 1, 1), Box2D(1e6, 1e6, 0, 1, 1)]
    with pytest.raises(ValueError, match="distance grid of .* is more than 100,000,000"):
        Obstacles(far, [])


def test_count_options_are_bounded_before_any_work(made, capsys, tmp_path):
    """`--motions 10**12` planned a billion shards; every count option now states its bound."""
    out = tmp_path / "data"
    code, err = run(["generate", "--scenario", "textures", "--env", "train_a", "--motions",
                     10**12, "--no-progress", "--out", out], capsys)  # fmt: skip
    assert code == 2 and "--motions: must be at most 1,000,000, got 1,000,000,000,000" in err
    assert not (out / "textures").exists()
    argv = ["predict", "--predictor", made["det"], "--encoder", "none", "--data", made["data"],
            "--samples", 10**9, "--no-progress", "--out", tmp_path / "p.json"]  # fmt: skip
    code, err = run(argv, capsys)
    assert code == 2 and "--samples: must be at most 100,000" in err
    assert not (tmp_path / "p.json").exists()
