"""Every script in scripts/ runs with tiny arguments, and none is left unlisted."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"

# script name -> tiny arguments (the output folder is appended as --out where it takes one).
TINY_ARGS: dict[str, list[str]] = {
    "bench_models.py": ["--part", "all", "--tiny"],
    "bench_scale.py": ["--tiny"],
    "bench_sim.py": ["--tiny"],
    "check_device.py": [],  # without CUDA it writes the skipped record
    "check_models.py": ["--tiny"],
    "compare_vae.py": ["--tiny"],
    "results_page.py": ["--tiny"],
    "swap_models.py": ["--tiny", "--workers", "1", "--no-progress"],
    "vae_variants.py": ["--tiny", "--workers", "1", "--no-progress"],
    "vae_ensemble.py": ["--tiny", "--no-progress"],
    "generative_page.py": ["--tiny"],
}


def test_every_script_is_listed():
    found = {p.name for p in SCRIPTS.glob("*.py") if not p.name.startswith("_")}
    assert found == set(TINY_ARGS), (
        "scripts/ and TINY_ARGS disagree: add a tiny invocation for every script "
        f"(unlisted: {sorted(found - set(TINY_ARGS))}, missing: {sorted(set(TINY_ARGS) - found)})"
    )


#: Scripts whose tiny run is slow and whose code another CI test already runs (bench_models'
#: parts are the families' and encoders' own tests; compare_vae is tests/test_compare_vae.py;
#: the swap study and its page are tests/test_swap.py, the ensemble's record and page
#: tests/test_vae_ensemble.py): kept out of CI to hold the suite
#: within 6 minutes on 2 cores (`pytest -m slow` runs them).
SLOW_SCRIPTS = {"bench_models.py", "compare_vae.py", "swap_models.py", "generative_page.py",
                "vae_variants.py", "vae_ensemble.py"}


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_SCRIPTS else n
     for n in sorted(TINY_ARGS)],
)
def test_script_runs_tiny(name, tmp_path):
    cmd = [sys.executable, str(SCRIPTS / name), *TINY_ARGS[name], "--out", str(tmp_path / "o.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert (tmp_path / "o.json").exists()
