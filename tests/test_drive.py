"""``ppl-ood drive``: the risk-averse planner in the loop, its counts, animation and resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from ppl_ood.cli import main


@pytest.fixture(scope="module")
def models(make_motions, tmp_path_factory):
    data = make_motions(40)
    root = tmp_path_factory.mktemp("drive_models")
    common = ["--data", str(data), "--epochs", "1", "--no-progress"]
    assert main(["train", "vae", *common, "--out", str(root / "vae")]) == 0
    for fam in ("bootstrap", "deterministic"):
        args = ["train", "predictor", "--family", fam, *common, "--out", str(root / fam)]
        assert main(args) == 0
    return root


def _drive(models, out, *extra):
    """`ppl-ood drive` of the test's models; `extra` (option, value pairs) replace defaults."""
    sizes = {"--steps": "6", "--candidates": "3", "--samples": "4", "--every": "2"}
    sizes.update(zip(extra[::2], extra[1::2]))  # a single-valued option is given once
    return main([
        "drive", "--scenario", "textures", "--env", "train_a", "--env", "test",
        "--vae", str(models / "vae"), "--predictor", str(models / "bootstrap"),
        *[x for kv in sizes.items() for x in kv], "--out", str(out), "--no-progress",
    ])  # fmt: skip


def test_drive_writes_summaries_and_animations_and_resumes(models, tmp_path):
    out = tmp_path / "d"
    assert _drive(models, out) == 0
    drives = json.loads((out / "summary.json").read_text())["drives"]
    assert {(d["env"], d["encoder"]) for d in drives} == {
        (e, k) for e in ("train_a", "test") for k in ("amortized", "none")
    }
    for d in drives:
        # every decision is a step driven, an intervention or a crash
        assert d["decisions"] == 6 and d["crashes"] + d["interventions"] <= 6
        assert d["distance_m"] >= 0
        gif = Image.open(out / d["animation"])
        assert gif.n_frames == 4  # decisions 0, 2, 4 and the last (5)
        assert (out / d["animation"]).with_suffix(".png").is_file()
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert _drive(models, out) == 0  # a rerun redoes nothing
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    assert _drive(models, out, "--beta", "0") == 0  # other settings: driven again
    assert (out / "summary.json").stat().st_mtime_ns != before["summary.json"]


def test_a_huge_threshold_makes_the_car_always_ask_for_help(models, tmp_path):
    from ppl_ood.closed_loop import INTERVENE, risk_averse_drive
    from ppl_ood.models.io import load_family
    from ppl_ood.sim.scenarios import get_env
    from ppl_ood.sim.world import World

    fam = load_family(models / "deterministic")
    with World(get_env("textures", "train_a")) as world:
        rec = risk_averse_drive(world, None, fam, encoder="none", steps=5, candidates=2,
                                samples=2, threshold=100.0)  # fmt: skip
        free = risk_averse_drive(world, None, fam, encoder="none", steps=5, candidates=2,
                                 samples=2, threshold=-1.0)  # fmt: skip
    assert (rec.events == INTERVENE).all() and rec.summary.distance_m == 0
    assert rec.summary.interventions == 5
    assert free.summary.interventions == 0 and free.summary.distance_m > 0
    assert np.isfinite(free.ttc).all() and free.images.dtype == np.uint8


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--env", "nope"], "nope"),
        (["--encoder", "vi"], "--encoder: unknown name 'vi'"),
        (["--samples", "1"], "--samples"),
        (["--beta", "-1"], "--beta"),
        (["--beta", "inf"], "--beta"),
        (["--threshold", "nan"], "--threshold"),  # ran with 0 interventions before (issue 24)
        (["--threshold", "0"], "--threshold"),
    ],
)
def test_bad_options_are_named(models, tmp_path, capsys, extra, message):
    code = _drive(models, tmp_path / "d", *extra)
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "d" / "summary.json").exists()
