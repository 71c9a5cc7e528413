"""The README and the docs pages say what is true: their examples run and their links resolve.

- every ```python block of docs/extending.md's "How to add ..." section runs in a fresh
  interpreter;
- the README stays a front page (at most 8 KB);
- every relative link ``](path)`` of README.md and docs/*.md names an existing file;
- the README names the two commands, and CI (``.ci/run``) runs ``make test``;
- the scenario file of docs/data.md is the one that tests/test_cli_data.py generates from.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
EXTENDING = ROOT / "docs" / "extending.md"
PLUGIN_HEADING = "## How to add a family / encoder / likelihood / rule"
#: The README is the front page a newcomer reads in five minutes; details go to docs/.
README_MAX_BYTES = 8 * 1024

FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
LINK = re.compile(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def section(text: str, heading: str) -> str:
    """The text under ``heading`` up to the next heading of the same or a higher level."""
    lines = text.splitlines(keepends=True)
    level = len(heading) - len(heading.lstrip("#"))
    start = next((i for i, line in enumerate(lines) if line.rstrip() == heading), None)
    if start is None:
        raise AssertionError(f"the page has no section headed {heading!r}")
    out = []
    in_fence = False
    for line in lines[start + 1 :]:
        if line.startswith("```"):
            in_fence = not in_fence
        hashes = len(line) - len(line.lstrip("#"))
        if not in_fence and 0 < hashes <= level and line[hashes : hashes + 1] == " ":
            break
        out.append(line)
    return "".join(out)


def code_blocks(text: str, lang: str) -> list[str]:
    """The bodies of the fenced blocks of language ``lang``."""
    return [body for tag, body in FENCE.findall(text) if tag == lang]


def plugin_blocks() -> list[str]:
    blocks = code_blocks(section(EXTENDING.read_text(), PLUGIN_HEADING), "python")
    assert blocks, f"the docs/extending.md section {PLUGIN_HEADING!r} has no ```python blocks"
    return blocks


def test_the_plugin_section_has_one_block_per_part():
    blocks = plugin_blocks()
    assert len(blocks) == 4
    for decorator in ("register_family", "register_encoder", "register_likelihood",
                      "register_rule"):  # fmt: skip
        assert sum(f"@{decorator}(" in b for b in blocks) == 1, decorator
    assert all("assert " in b for b in blocks), "every block checks what it shows"


@pytest.mark.parametrize("index", range(4))
def test_plugin_block_runs(index, tmp_path):
    blocks = plugin_blocks()
    assert index < len(blocks), f"block {index} is missing"
    proc = subprocess.run(
        [sys.executable, "-c", blocks[index]],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, (
        f"docs/extending.md block {index} failed (exit {proc.returncode}):\n{blocks[index]}\n"
        f"--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
    )


def test_section_helper_fails_without_the_heading():
    with pytest.raises(AssertionError, match="no section"):
        section("# Title\n\n## Other\n", PLUGIN_HEADING)
    assert code_blocks(section(f"{PLUGIN_HEADING}\ntext\n## Next\n```python\nx\n```\n",
                               PLUGIN_HEADING), "python") == []  # fmt: skip


def relative_links(text: str) -> list[str]:
    """Link targets that are neither web addresses nor in-page anchors (anchors stripped)."""
    text = FENCE.sub("", text)  # code blocks hold no links
    out = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # http(s), mailto, ... and anchors
        out.append(target.split("#", 1)[0])
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    missing = [t for t in relative_links(page.read_text()) if not (page.parent / t).is_file()]
    assert not missing, f"{page.relative_to(ROOT)}: links to missing files {missing}"


def test_link_helper():
    text = "[a](docs/x.md#y) [b](https://e.org) [c](#z) ![d](img.png)\n```\n[e](no.md)\n```\n"
    assert relative_links(text) == ["docs/x.md", "img.png"]


def test_readme_is_a_front_page():
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, (
        f"README.md is {size} bytes; keep it under {README_MAX_BYTES} (move details to docs/)"
    )


def test_readme_names_the_two_commands_and_ci_runs_make_test():
    text = README.read_text()
    assert "make run" in text and "make test" in text
    ci = (ROOT / ".ci" / "run").read_text()
    commands = [line.split("#", 1)[0].strip() for line in ci.splitlines()]
    assert "make test" in commands, ".ci/run must run `make test`"
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^run:", makefile, re.MULTILINE) and re.search(
        r"^test:", makefile, re.MULTILINE
    )


def test_data_page_holds_the_tested_scenario_file():
    tree = ast.parse((ROOT / "tests" / "test_cli_data.py").read_text())
    toml = next(
        ast.literal_eval(node.value)
        for node in tree.body
        if isinstance(node, ast.Assign)
        and any(getattr(t, "id", None) == "README_TOML" for t in node.targets)
    )
    assert toml in code_blocks((ROOT / "docs" / "data.md").read_text(), "toml")


#: The comment above the README's claims table naming the records it is printed from.
TABLE_SOURCE = re.compile(
    r"<!-- claims table: python scripts/results_page.py --readme-table (.+?) -->"
)


def test_the_readme_claims_table_is_the_one_its_committed_records_print():
    """The front page's table is regenerated, not edited: it equals what the records print."""
    text = README.read_text()
    m = TABLE_SOURCE.search(text)
    assert m, "README.md: put the claims table's command in a '<!-- claims table: ... -->' line"
    args = m.group(1).split()
    for arg in args:
        assert (ROOT / arg.partition(":")[0]).is_file(), f"{arg}: no such claims record"
    printed = subprocess.run(
        [sys.executable, "scripts/results_page.py", "--readme-table", *args],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    after = text[m.end():].lstrip("\n")
    table = "\n".join(after.split("\n\n", 1)[0].splitlines())
    assert table == printed, "README.md: rerun the command in its claims-table comment"
