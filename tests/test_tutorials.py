"""The tutorial (tutorials/): every chapter listed and run at the tiny scale; the claim machinery.

The full scale (`make tutorial`, every claim checked) takes minutes and is not run here; at the
tiny scale (models of one epoch on 96 motions) the claims are computed and recorded, not checked.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ppl_ood.tutorial import (
    CHAPTERS,
    STUDENT_STUB,
    ClaimFailed,
    Tutorial,
    band_gain_intervals,
    chapter,
    chapter_files,
    default_root,
    offline_page,
    seeds_markdown,
    seeds_record,
    share_stylesheet,
    student_version,
)

ROOT = Path(__file__).resolve().parents[1]
FOLDER = ROOT / "tutorials"


def test_every_chapter_file_is_listed_in_order():
    files = chapter_files(FOLDER)
    assert [f.stem for f in files] == list(CHAPTERS)
    on_disk = sorted(p.stem for p in FOLDER.glob("[0-9][0-9]_*.py"))
    assert on_disk == sorted(CHAPTERS)


def test_the_cache_and_chapters_are_anchored_to_the_checkout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # e.g. a notebook opened from tutorials/
    assert default_root("full") == ROOT / "runs" / "tutorial"
    assert default_root("tiny") == ROOT / "runs" / "tutorial-tiny"
    assert chapter_files()[0] == FOLDER / f"{CHAPTERS[0]}.py"


def test_an_unlisted_or_missing_chapter_is_an_error(tmp_path):
    copy = tmp_path / "tutorials"
    shutil.copytree(FOLDER, copy)
    (copy / "11_extra.py").write_text("# %%\nprint('not listed')\n")
    with pytest.raises(ValueError, match=r"not in ppl_ood.tutorial.CHAPTERS: \['11_extra'\]"):
        chapter_files(copy)
    (copy / "11_extra.py").unlink()
    (copy / "04_vae.py").unlink()
    with pytest.raises(ValueError, match=r"missing: \['04_vae'\]"):
        chapter_files(copy)


@pytest.mark.parametrize("name", CHAPTERS)
def test_each_chapter_is_a_percent_script_that_opens_with_the_science(name):
    text = (FOLDER / f"{name}.py").read_text()
    assert "format_name: percent" in text and text.count("# %%") >= 3
    first_markdown = text.split("# %% [markdown]", 1)[1].split("# %%", 1)[0]
    assert re.search(r"Sec\. [IVX]+", first_markdown), f"{name}: cite the paper's sections"
    assert "**Learning goals.**" in first_markdown, f"{name}: open with its learning goals"
    assert f'chapter("{name}")' in text
    assert "tut.claim(" in text, f"{name}: state at least one claim"


def test_claims_stop_at_full_scale_and_are_recorded_at_tiny(tmp_path):
    full = Tutorial("01_task_and_data", "full", tmp_path)
    assert full.claim("holds", True, x=1.0) is True
    with pytest.raises(ClaimFailed, match="does not hold"):
        full.claim("fails", False, x=2.0)
    tiny = Tutorial("01_task_and_data", "tiny", tmp_path)
    assert tiny.claim("fails", False, x=2.0) is False
    assert tiny.claims == [{"claim": "fails", "holds": False, "values": {"x": 2.0}}]


def test_a_claim_of_a_non_strict_full_run_is_recorded_not_raised(tmp_path):
    lax = Tutorial("01_task_and_data", "full", tmp_path, seed=2, strict=False)
    assert lax.claim("fails", False, x=2.0) is False and lax.claims[0]["holds"] is False
    assert lax.work_dir == tmp_path / "seed_2"  # a seed's own models and figures
    assert Tutorial("01_task_and_data", "full", tmp_path).work_dir == tmp_path


def test_the_seeds_record_keeps_a_claim_only_where_every_seed_held_it():
    def rec(held_b, with_c=True):
        claims = [{"claim": "a", "holds": True, "values": {"v": 1}},
                  {"claim": "b", "holds": held_b, "values": {"v": 2}}]
        if with_c:
            claims.append({"claim": "c", "holds": True, "values": {}})
        return {"scale": "full", "chapters": {"01_task_and_data": {"claims": claims}}}

    out = seeds_record({0: rec(True), 1: rec(False), 2: rec(True, with_c=False)})
    claims = {e["claim"]: e["held"] for e in out["chapters"]["01_task_and_data"]}
    assert claims == {"a": {"0": True, "1": True, "2": True},
                      "b": {"0": True, "1": False, "2": True},
                      "c": {"0": True, "1": True, "2": False}}  # not stated on seed 2
    assert out["seeds"] == [0, 1, 2] and out["all_held"] is False
    table = seeds_markdown(out)
    assert "| 01_task_and_data | 3 | 1 | b (seeds 1); c (seeds 2) |" in table
    with pytest.raises(ValueError, match="different scales"):
        seeds_record({0: rec(True), 1: dict(rec(True), scale="tiny")})


def test_chapter_names_and_scales_are_checked(monkeypatch):
    with pytest.raises(ValueError, match="not in ppl_ood.tutorial.CHAPTERS"):
        chapter("99_nothing")
    monkeypatch.setenv("PPL_OOD_TUTORIAL_SCALE", "huge")
    with pytest.raises(ValueError, match="PPL_OOD_TUTORIAL_SCALE='huge'"):
        chapter("01_task_and_data")
    monkeypatch.setenv("PPL_OOD_TUTORIAL_SCALE", "tiny")
    monkeypatch.setenv("PPL_OOD_TUTORIAL_SEED", "-1")
    with pytest.raises(ValueError, match="PPL_OOD_TUTORIAL_SEED='-1'"):
        chapter("01_task_and_data")


def test_every_chapter_runs_at_the_tiny_scale(tmp_path):
    """All chapters in order, in one process (as `make tutorial`), from an empty cache."""
    root = tmp_path / "tutorial"
    cmd = [sys.executable, "-m", "ppl_ood.tutorial", "--scale", "tiny", "--dir", str(root),
           "--chapters", str(FOLDER)]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    record = json.loads((root / "tutorial.json").read_text())
    assert record["scale"] == "tiny" and list(record["chapters"]) == list(CHAPTERS)
    for name, c in record["chapters"].items():
        assert c["failed"] is None and c["claims"], name
        assert all(isinstance(x["holds"], bool) for x in c["claims"]), name
    figures = {p.parent.name for p in (root / "figures").rglob("*.png")}
    assert {"01_task_and_data", "05_joint_model", "07_risk_averse"} <= figures
    assert "| all |" in done.stdout  # the per-chapter summary


def test_the_claim_record_over_seeds_runs_each_seed_and_combines_them(tmp_path):
    """``--seeds``: a chapter per training seed into one record; seed 1 trains its own models."""
    root = tmp_path / "tutorial"
    cmd = [sys.executable, "-m", "ppl_ood.tutorial", "--scale", "tiny", "--dir", str(root),
           "--seeds", "0", "1", "--only", "05"]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    # at the tiny scale claims need not hold: exit 0 (all held) or 1 (some did not), not 2
    assert done.returncode in (0, 1), done.stdout[-3000:] + done.stderr[-3000:]
    record = json.loads((root / "claims_seeds.json").read_text())
    assert record["seeds"] == [0, 1] and list(record["chapters"]) == ["05_joint_model"]
    for e in record["chapters"]["05_joint_model"]:
        assert set(e["held"]) == {"0", "1"}
    seeds = json.loads((root / "textures" / "config.json").read_text())["seeds"]
    assert sorted(seeds) == [0, 1]
    assert (root / "seed_1" / "tutorial.json").is_file()
    assert (root / "seed_1" / "figures" / "05_joint_model").is_dir()


def test_the_student_version_drops_every_solution_and_every_output():
    def cell(kind, src, tags=(), outputs=()):
        c = {"cell_type": kind, "metadata": {"tags": list(tags)} if tags else {}, "source": src}
        return c | ({"outputs": list(outputs), "execution_count": 1} if kind == "code" else {})

    nb = {"cells": [cell("markdown", "## Exercise 1"), cell("code", "setup = 1", outputs=["x"]),
                    cell("code", "answer = 42", ["solution"], ["42"]),
                    cell("markdown", "the answer is 42", ["solution"]),
                    cell("markdown", "## Exercise 2"),
                    cell("code", "answer = 7", ["solution"], ["7"])]}
    out = student_version(nb)
    sources = [c["source"] for c in out["cells"]]
    assert sources == ["## Exercise 1", "setup = 1", STUDENT_STUB, "## Exercise 2", STUDENT_STUB]
    assert all(not c.get("outputs") for c in out["cells"])
    assert nb["cells"][2]["source"] == "answer = 42"  # the published notebook is untouched
    chapter10 = (FOLDER / "10_exercises.py").read_text()
    assert chapter10.count('tags=["solution"]') >= 4  # its solutions are tagged


def test_published_pages_share_one_stylesheet_and_keep_a_different_one(tmp_path):
    page = "<html><head><style>a{x}</style><style>b{y}</style></head><body>p</body></html>"
    out = share_stylesheet(page, tmp_path)
    assert "<style" not in out and '<link rel="stylesheet" href="notebook.css">' in out
    assert "a{x}" in (tmp_path / "notebook.css").read_text()
    assert out.endswith("<body>p</body></html>")
    assert share_stylesheet(page, tmp_path) == out  # the same styles: linked again
    other = page.replace("b{y}", "b{z}")
    assert share_stylesheet(other, tmp_path) == other  # other styles stay inline


def test_published_pages_load_nothing_they_do_not_need():
    page = ('<head><script src="https://cdnjs.example/require.min.js"></script>\n'
            '<!-- Load mathjax -->\n<script src="https://cdnjs.example/mathjax.js"> </script>\n'
            '<!-- MathJax configuration -->\n<script type="text/x-mathjax-config">\nx = 1;\n'
            '</script>\n<!-- End of mathjax configuration --></head><body>p</body>')
    plain = {"metadata": {}, "cells": [{"cell_type": "markdown", "source": "mean - 2 s"}]}
    out = offline_page(page, plain)
    assert "https://" not in out and "mathjax" not in out.lower() and out.endswith("<body>p</body>")
    tex = {"metadata": {}, "cells": [{"cell_type": "markdown", "source": "$x$"}]}
    assert offline_page(page, tex) == page  # a page with TeX keeps MathJax (and require.js)
    lines = {"metadata": {}, "cells": [{"cell_type": "markdown", "source": ["a ", "$x$"]}]}
    assert offline_page(page, lines) == page  # a source given as a list of lines
    loader = ('<head><script type="module">\nconst d = document.querySelectorAll(".jp-Mermaid");'
              '\n</script>\n<!-- End of mermaid configuration --></head><body>p</body>')
    assert offline_page(loader, plain) == "<head></head><body>p</body>"  # no diagram, no loader
    chart = {"metadata": {}, "cells": [{"cell_type": "markdown", "source": "```mermaid"}]}
    assert offline_page(loader, chart) == loader  # a page with a diagram keeps its loader


def _rows(n=200, seed=0):
    """Two rows on the same motions: one that ranks the crashes well, one at random."""
    rng = np.random.default_rng(seed)
    crash = rng.random(n) < 0.4
    collided = np.zeros((n, 16), dtype=np.uint8)
    collided[crash, 3:] = 1  # cumulative: collided from step 3 on, so within 2 s
    good = {"ttc_mean": np.where(crash, 1.0, 3.0) + 0.3 * rng.standard_normal(n),
            "ttc_std": np.full(n, 0.5)}
    bad = {"ttc_mean": 2.0 + rng.standard_normal(n), "ttc_std": np.full(n, 0.5)}
    index = np.arange(n)
    return {k: v | {"collided": collided, "index": index} for k, v in
            {"good": good, "bad": bad}.items()}, {"good": "uncertainty", "bad": "uncertainty"}


def test_band_gain_intervals_pair_the_motions():
    rows, rules = _rows()
    out = band_gain_intervals(rows, rules, {"self": ("good", "good"), "gain": ("good", "bad")},
                              n_boot=50)
    assert out["self"]["gain"] == 0 and out["self"]["low"] == 0 == out["self"]["high"]
    g = out["gain"]
    assert g["replicates"] == 50 and 0 < g["low"] <= g["gain"] <= g["high"]
    moved = dict(rows["bad"], index=rows["bad"]["index"][::-1].copy())
    with pytest.raises(ValueError, match="covers other motions"):
        band_gain_intervals({"good": rows["good"], "bad": moved}, rules, {"g": ("good", "bad")})


def test_a_cache_of_other_settings_says_to_remove_it(tmp_path):
    """A runs/tutorial of an older tutorial preset is not used as it stands: it is named."""
    from ppl_ood.experiment import Run, load_experiment
    from ppl_ood.tutorial import EXPERIMENT, PRESET, TINY, prepare

    older = load_experiment(EXPERIMENT, PRESET, {**TINY, "recon_families": []})
    run = Run(older, tmp_path / EXPERIMENT)
    run.write_config()
    run.mark_done(0)  # finished, but of other settings
    with pytest.raises(RuntimeError, match="made with other settings .*remove it"):
        prepare("tiny", tmp_path)
