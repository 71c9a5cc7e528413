"""Scenario files: built-ins, user directories, inheritance and validation errors."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from ppl_ood.config import UnknownNameError
from ppl_ood.sim.scenarios import ENV_VAR, EnvSpec, ScenarioError, get_env, list_scenarios
from ppl_ood.sim.world import World

USER_TOML = """
[scenario]
name = "{name}"
description = "a user's room"

[base]
walls = [{{ points = [[0, 0], [6, 0], [6, 5], [0, 5]], closed = true }}]
[base.textures]
wall = {{ kind = "stripes", colors = [[10, 200, 10], [250, 250, 250]], cells = 3 }}
floor = {{ kind = "checkers", colors = [[0, 0, 0], [255, 255, 255]] }}
ceiling = {{ kind = "plain", colors = [[200, 200, 200]] }}

[env.one]
objects = [{{ kind = "cone", pose = [3, 2.5] }}]
[env.two]
inherit = "one"
textures.wall.colors = [[200, 10, 10], [250, 250, 250]]
add_objects = [{{ kind = "table", pose = [1.5, 1.5, 30], size = [0.8, 0.6, 0.7] }}]
"""


@pytest.fixture(autouse=True)
def _no_user_env(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)


def test_builtin_scenarios():
    envs = {
        "building": ["test", "train"],
        "obstacles": ["test_cones", "test_cones_sparse", "test_rearranged", "train"],
        "textures": ["test", "test_all", "test_dark_ceiling", "train_a", "train_b", "train_c"],
    }
    assert list_scenarios() == envs | {f"{k}_dense": v for k, v in envs.items()}
    for sc, envs in list_scenarios().items():
        for i, e in enumerate(envs):
            spec = get_env(sc, e)
            assert (spec.scenario, spec.name, spec.index) == (sc, e, i)
            d = spec.to_dict()
            assert EnvSpec.from_dict(json.loads(json.dumps(d))) == spec


def test_textures_share_geometry_and_cones_only_in_test():
    specs = [get_env("textures", e) for e in ("train_a", "train_b", "train_c", "test")]
    geo = {json.dumps([s.config["walls"], s.config["objects"]]) for s in specs}
    assert len(geo) == 1
    assert len({json.dumps(s.config["textures"]) for s in specs}) == 4
    kinds = {
        e: [o["kind"] for o in get_env("obstacles", e).config["objects"]]
        for e in ("train", "test_rearranged", "test_cones")
    }
    assert "cone" not in kinds["train"] and "cone" not in kinds["test_rearranged"]
    assert kinds["test_cones"].count("cone") >= 4
    assert sorted(kinds["train"]) == sorted(kinds["test_rearranged"])


def test_texture_test_sets_change_what_they_say():
    """test: walls and floor (paper V-A); test_dark_ceiling: the ceiling; test_all: all three."""
    tex = {e: get_env("textures", e).config["textures"] for e in
           ("train_a", "test", "test_dark_ceiling", "test_all")}  # fmt: skip
    changed = {
        e: {k for k in ("wall", "floor", "ceiling") if tex[e][k] != tex["train_a"][k]}
        for e in ("test", "test_dark_ceiling", "test_all")
    }
    assert changed == {
        "test": {"wall", "floor"},
        "test_dark_ceiling": {"ceiling"},
        "test_all": {"wall", "floor", "ceiling"},
    }
    trained = [get_env("textures", e).config["textures"] for e in ("train_a", "train_b", "train_c")]
    assert all(tex["test"]["ceiling"] == t["ceiling"] for t in trained)  # the training ceiling


def test_the_papers_regime_crash_rates_and_cone_share():
    """Every default environment crashes within 2 s in 10-20 % of motions (issue 21), and cones
    cause >= 25 % of the 2-s crashes of test_cones: the statistic docs/data.md reports (10,000
    chained motions of the random controller, seed 0), decided before any model was trained."""
    from ppl_ood.sim.world import crash_rates

    rates = {}
    for sc, env in [("textures", "train_a"), ("building", "train"), ("building", "test")] + [
        ("obstacles", e) for e in ("train", "test_rearranged", "test_cones", "test_cones_sparse")
    ]:  # the textures environments share one geometry (test above), so one stands for all
        rates[env if sc == "obstacles" else f"{sc}/{env}"] = r = crash_rates(
            get_env(sc, env), motions=10000, seed=0
        )
        assert 0.10 <= r["crash_rate_2s"] <= 0.20, (sc, env, r["crash_rate_2s"])
    cones = rates["test_cones"]["crash_share_2s"]["cone"]
    assert cones >= 0.25  # measured 0.283
    assert rates["test_cones_sparse"]["crash_share_2s"]["cone"] < cones


def test_dense_variants_are_the_earlier_environments_and_the_default_is_scaled():
    """`*_dense` keeps the earlier plans; the default draws the same plan `scale` times larger."""
    for sc, env, scale in [("textures", "test", 2.25), ("building", "test", 2.5),
                           ("obstacles", "test_rearranged", 2.0)]:  # fmt: skip
        big, dense = get_env(sc, env).config, get_env(f"{sc}_dense", env).config
        assert big["textures"] == dense["textures"]
        for a, b in zip(big["walls"], dense["walls"], strict=True):
            assert np.allclose(a["points"], scale * np.asarray(b["points"]))
        for a, b in zip(big["objects"], dense["objects"], strict=True):
            assert np.allclose(a["pose"], np.asarray(b["pose"]) * [scale, scale, 1.0])
            assert {k: v for k, v in a.items() if k != "pose"} == {
                k: v for k, v in b.items() if k != "pose"
            }  # sizes, colours and textures are not scaled


def test_unknown_names_list_valid_ones():
    with pytest.raises(UnknownNameError, match="scenario.*'nope'.*building, building_dense, obst"):
        get_env("nope", "train")
    with pytest.raises(UnknownNameError, match="'trian'.*test, test_all, .*train_a, train_b"):
        get_env("textures", "trian")


def _write(tmp_path, name="mine", text=None, fname=None):
    f = tmp_path / (fname or f"{name}.toml")
    f.write_text(text if text is not None else USER_TOML.format(name=name))
    return f


def test_user_scenario_extra_dirs(tmp_path):
    _write(tmp_path)
    assert list_scenarios(extra_dirs=[tmp_path])["mine"] == ["one", "two"]
    one = get_env("mine", "one", extra_dirs=tmp_path)
    two = get_env("mine", "two", extra_dirs=str(tmp_path))
    assert [o["kind"] for o in two.config["objects"]] == ["cone", "table"]
    assert two.config["textures"]["wall"]["cells"] == 3  # deep merge kept the base's keys
    assert two.config["textures"]["wall"]["colors"][0] == [200, 10, 10]
    with World(one) as w:
        assert w.render(w.sample_free_pose(__import__("numpy").random.default_rng(0))).shape == (
            36,
            64,
            3,
        )
    assert "mine" not in list_scenarios()


def test_user_scenario_env_var(tmp_path, monkeypatch):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    _write(a, "mine_a")
    _write(b, "mine_b")
    monkeypatch.setenv(ENV_VAR, os.pathsep.join([str(a), str(b)]))
    names = list_scenarios()
    assert "mine_a" in names and "mine_b" in names
    assert get_env("mine_b", "two").scenario == "mine_b"


def test_missing_user_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list_scenarios(extra_dirs=[tmp_path / "nothere"])


def test_duplicate_of_builtin_names_both_files(tmp_path):
    f = _write(tmp_path, "textures", fname="my_textures.toml")
    with pytest.raises(
        ScenarioError, match=r"'textures' is defined twice.*textures\.toml.*" + str(f.name)
    ):
        list_scenarios(extra_dirs=[tmp_path])


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("cells = 3", "cells = -1", "env.one.textures.wall.cells"),
        ('kind = "stripes"', 'kind = "zebra"', "env.one.textures.wall.kind"),
        ("pose = [3, 2.5]", "pose = [3]", "env.one.objects[0].pose"),
        ('kind = "cone"', 'kind = "sofa"', "env.one.objects[0].kind"),
        ("size = [0.8, 0.6, 0.7]", "size = [0.8, 0.6]", "env.two.objects[1].size"),
        ("closed = true", "closed = 1", "env.one.walls[0].closed"),
        ('cone", pose', 'cone", colour = 3, pose', "env.one.objects[0].colour"),
        ('inherit = "one"', 'inherit = "three"', "env.two.inherit"),
        ("[[0, 0], [6, 0]", "[[0, 0, 1], [6, 0]", "env.one.walls[0].points[0]"),
        ("[env.two]", "[env.all]", "env.all"),  # 'all' means every environment on the CLI
        ('name = "bad"', 'name = "all"', "scenario.name"),
    ],
)
def test_malformed_names_file_and_key(tmp_path, old, new, key):
    text = USER_TOML.format(name="bad")
    assert old in text
    f = _write(tmp_path, "bad", text.replace(old, new, 1))
    with pytest.raises(ScenarioError) as ei:
        list_scenarios(extra_dirs=[tmp_path])
    msg = str(ei.value)
    assert str(f) in msg and repr(key) in msg, msg


def test_scale_multiplies_positions_not_sizes_and_is_checked(tmp_path):
    text = USER_TOML.format(name="big")
    _write(tmp_path, "big", text.replace("[env.one]", "[env.one]\nscale = 2.0", 1))
    one, two = (get_env("big", e, extra_dirs=[tmp_path]).config for e in ("one", "two"))
    assert one["objects"][0]["pose"][:2] == [6.0, 5.0]  # the cone at [3, 2.5], scaled
    assert two["objects"][1]["pose"][:2] == [3.0, 3.0]  # two inherits the scale, with its table
    spec = get_env("big", "one", extra_dirs=[tmp_path])
    assert EnvSpec.from_dict(spec.to_dict()) == spec  # resolved configs are not scaled twice
    _write(tmp_path, "big", text.replace("[env.one]", "[env.one]\nscale = 0.0", 1))
    with pytest.raises(ScenarioError, match=r"env\.one\.scale"):
        list_scenarios(extra_dirs=[tmp_path])


def test_toml_syntax_error_names_file(tmp_path):
    f = _write(tmp_path, "broken", "[scenario\nname = 1\n")
    with pytest.raises(ScenarioError, match=f"{f}.*not valid TOML"):
        list_scenarios(extra_dirs=[tmp_path])


def test_missing_texture_names_key(tmp_path):
    floor = 'floor = { kind = "checkers", colors = [[0, 0, 0], [255, 255, 255]] }\n'
    text = USER_TOML.format(name="bad")
    assert floor in text
    text = text.replace(floor, "")
    _write(tmp_path, "bad", text)
    with pytest.raises(ScenarioError, match=r"env\.one\.textures\.floor.*missing"):
        list_scenarios(extra_dirs=[tmp_path])


def test_docstring_example_is_valid(tmp_path):
    """The example in ppl_ood.sim.scenarios' docstring is a working scenario file."""
    import textwrap

    import ppl_ood.sim.scenarios as mod

    doc = mod.__doc__
    block = doc.split("looks like::\n\n", 1)[1].split("\n\nEnvironment keys", 1)[0]
    _write(tmp_path, "mine", textwrap.dedent(block))
    assert list_scenarios(extra_dirs=[tmp_path])["mine"] == ["test", "train"]
    spec = get_env("mine", "test", extra_dirs=[tmp_path])
    assert [o["kind"] for o in spec.config["objects"]] == ["table", "box", "cone"]
    assert spec.config["textures"]["ceiling"]["kind"] == "plain"
    with World(spec) as w:
        w.render(w.sample_free_pose(__import__("numpy").random.default_rng(0)))
