"""The data sub-commands of ``ppl-ood``: scenarios, generate (errors: exit 2) and show."""

from __future__ import annotations

import json
import re

import pytest

from ppl_ood.cli import main
from ppl_ood.cli.data import resolve_specs
from ppl_ood.data.storage import read_motions
from ppl_ood.sim.report import main as report_main
from ppl_ood.sim.scenarios import ENV_VAR, describe_scenarios

# The example of a user's scenario file in docs/data.md (keep the two identical).
README_TOML = """\
[scenario]
name = "garage"
description = "A 16 m x 12 m garage; the test environment repaints it and adds cones."

[base]                       # what every environment starts from
wall_height = 1.0
walls = [
  { points = [[0, 0], [16, 0], [16, 12], [0, 12]], closed = true },  # outer walls
  { points = [[8, 0], [8, 6]], thickness = 0.2 },                      # a partition
]
objects = [
  { kind = "box", pose = [4, 9, 30], size = [0.6, 0.6, 0.5], color = [150, 110, 60] },
  { kind = "table", pose = [12, 8, 0], size = [1.2, 0.8, 0.75] },
]
[base.textures]
wall = { kind = "bricks", colors = [[150, 60, 40], [220, 210, 200]], cells = 4, scale = 0.6 }
floor = { kind = "checkers", colors = [[90, 90, 90], [160, 160, 160]], scale = 1.0 }

[env.train]
description = "red brick walls"

[env.test]
inherit = "train"
description = "blue striped walls and two traffic cones"
textures.wall = { kind = "stripes", colors = [[20, 90, 200], [240, 240, 240]], scale = 1.5 }
add_objects = [{ kind = "cone", pose = [4, 4] }, { kind = "cone", pose = [12, 3, 0] }]
"""


@pytest.fixture(autouse=True)
def _no_user_scenarios(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)


def test_scenarios_lists_envs_with_descriptions(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    rows = out.splitlines()
    for scenario, info in describe_scenarios().items():
        head = rows.index(f"{scenario}: {info['description']}")  # built-ins: no file shown
        for k, (env, text) in enumerate(info["envs"].items()):
            assert rows[head + 1 + k].split() == [env, *text.split()]
    assert "24 environments in 6 scenarios" in out


def test_resolve_specs_all_and_names():
    pick = lambda s, e: [(x.scenario, x.name) for x in resolve_specs(s, e)]  # noqa: E731
    assert len(pick("all", "all")) == 24  # the three scenarios and their *_dense variants
    assert pick("textures", "all") == [
        ("textures", e)
        for e in ("test", "test_all", "test_dark_ceiling", "train_a", "train_b", "train_c")
    ]
    assert pick("all", "train") == [
        (s, "train") for s in ("building", "building_dense", "obstacles", "obstacles_dense")
    ]
    assert pick("obstacles", "test_cones") == [("obstacles", "test_cones")]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (
            ["--scenario", "nope"],
            r"--scenario: unknown name 'nope'; valid names are: all, .*textures",
        ),
        (
            ["--scenario", "textures", "--env", "nope"],
            r"--env .*valid names are: all, test, test_all, test_dark_ceiling, train_a",
        ),
        (
            ["--scenario", "all", "--env", "nope"],
            r"--env \(of any scenario\): unknown name 'nope'; valid names are: all, test, ",
        ),
        (["--motions", "0"], "--motions: must be a positive integer"),
        (["--motions", "-2"], "--motions: must be a positive integer"),
        (["--workers", "0"], "--workers: must be a positive integer"),
        (["--shard-size", "0"], "--shard-size: must be a positive integer"),
        (["--seed", "-1"], r"--seed: must be an integer in \[0, 2\*\*63\), got -1"),
    ],
)
def test_generate_bad_input_exits_2(capsys, tmp_path, args, match):
    base = {"--scenario": "textures", "--env": "train_a", "--motions": "3"}
    for flag, value in zip(args[::2], args[1::2]):
        base[flag] = value
    argv = ["generate", *[x for kv in base.items() for x in kv], "--out", str(tmp_path / "d")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err
    assert len(err.strip().splitlines()) == 1  # one line, no traceback
    assert not (tmp_path / "d").exists()  # checked before anything is written


def test_generate_unwritable_out_exits_2(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    argv = ["generate", "--scenario", "textures", "--env", "test", "--motions", "3"]
    assert main([*argv, "--out", str(blocker / "d")]) == 2
    assert "--out: cannot write to" in capsys.readouterr().err


def test_generate_then_show(tmp_path, capsys):
    data = tmp_path / "data"
    argv = ["generate", "--scenario", "textures", "--env", "test", "--motions", "6"]
    assert (
        main([*argv, "--seed", "1", "--shard-size", "4", "--out", str(data), "--no-progress"]) == 0
    )
    out = capsys.readouterr().out
    assert "textures/test" in out and "%" in out
    h5 = data / "textures" / "test.h5"
    assert h5.is_file() and (data / "textures" / "test.shards" / "manifest.json").is_file()

    png = tmp_path / "one.png"
    capsys.readouterr()
    assert main(["show", str(h5), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "2-s crashes by cause:" in capsys.readouterr().out
    figs = tmp_path / "figs"
    assert main(["show", str(data), "--out", str(figs)]) == 0
    assert (figs / "textures_test.png").is_file()
    assert main(["show", str(data / "textures"), "--out", str(tmp_path / "figs2")]) == 0
    assert [p.name for p in (tmp_path / "figs2").iterdir()] == ["textures_test.png"]  # no shards
    assert main(["show", str(h5), "--out", str(tmp_path / "not_png")]) == 2
    assert "--out: PATH is a file, so --out must end in .png" in capsys.readouterr().err
    assert main(["show", str(h5), "--out", str(png), "--rows", "0"]) == 2
    assert "--rows: must be a positive integer" in capsys.readouterr().err
    assert main(["show", str(data), "--out", str(png)]) == 2
    assert "--out must be a folder" in capsys.readouterr().err
    assert main(["show", str(tmp_path / "nothing"), "--out", str(png)]) == 2
    assert "PATH:" in capsys.readouterr().err
    data.joinpath("textures", "broken.h5").write_bytes(h5.read_bytes()[:3000])
    assert main(["show", str(data / "textures" / "broken.h5"), "--out", str(png)]) == 2
    assert re.search(r"broken\.h5: .*truncated or corrupt", capsys.readouterr().err)


def test_readme_user_scenario(tmp_path, capsys):
    user = tmp_path / "my_scenarios"
    user.mkdir()
    (user / "garage.toml").write_text(README_TOML)
    assert main(["scenarios", "--scenarios-dir", str(user)]) == 0
    out = capsys.readouterr().out
    head = "garage: A 16 m x 12 m garage; the test environment repaints it and adds cones."
    assert f"{head}  [{user / 'garage.toml'}]" in out
    assert "  test   blue striped walls and two traffic cones" in out
    argv = ["generate", "--scenario", "garage", "--motions", "3", "--shard-size", "2"]
    argv += ["--no-progress", "--scenarios-dir", str(user), "--out", str(tmp_path / "d")]
    assert main(argv) == 0
    for index, env in enumerate(["test", "train"]):
        m = read_motions(tmp_path / "d" / "garage" / f"{env}.h5")
        assert len(m) == 3 and (m.env == index).all() and m.attrs["env_name"] == env
    capsys.readouterr()
    argv = ["--motions", "50", "--scenarios-dir", str(user), "--scenario", "garage"]
    assert report_main(argv) == 0  # the crash rates of the user's scenario
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [(r["scenario"], r["env"]) for r in rows] == [("garage", "test"), ("garage", "train")]
    assert all(0 < r["crash_rate_2s"] <= r["crash_rate_4s"] < 1 for r in rows)
    assert main(["scenarios", "--scenarios-dir", str(tmp_path / "nope")]) == 2
    assert "--scenarios-dir" in capsys.readouterr().err


def test_full_spawn_region_is_a_one_line_error(tmp_path, capsys):
    text = README_TOML.replace(
        "[base.textures]", "spawn = [[3.9, 8.9, 4.1, 9.1]]  # in the box\n[base.textures]"
    )
    (tmp_path / "garage.toml").write_text(text)
    argv = ["generate", "--scenario", "garage", "--env", "train", "--motions", "2"]
    argv += ["--no-progress", "--scenarios-dir", str(tmp_path), "--out", str(tmp_path / "d")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert re.search(r"garage\.toml: key 'env\.train\.spawn': no collision-free pose", err)


def test_show_draws_a_checkpoints_learning_curves(tmp_path, capsys, make_motions):
    data = make_motions(24)
    ck = tmp_path / "det"
    assert main(["train", "predictor", "--family", "deterministic", "--data", str(data),
                 "--epochs", "2", "--no-progress", "--out", str(ck)]) == 0  # fmt: skip
    png = tmp_path / "lc.png"
    assert main(["show", str(ck), "--out", str(png)]) == 0
    assert png.stat().st_size > 1000 and "kept epoch" in capsys.readouterr().out
    assert main(["show", str(ck), "--out", str(ck / "lc.png")]) == 2  # never inside the input
    assert "inside the checkpoint" in capsys.readouterr().err
