"""Shared test set-up: fixed seeds, a clean Pyro param store, validation on, one thread."""

from __future__ import annotations

import random

import numpy as np
import pytest

#: The fault suites' shared fixtures (``made``: a tiny dataset, predictor and VAE).
pytest_plugins = ["faults"]


@pytest.fixture(autouse=True)
def _seed_and_clean():
    """Seed every generator, clear Pyro's global state and turn on its validation."""
    random.seed(0)
    np.random.seed(0)
    try:
        import pyro
        import torch
    except ImportError:  # pragma: no cover
        yield
        return
    torch.manual_seed(0)
    torch.set_num_threads(1)
    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    pyro.enable_validation(True)
    yield
    pyro.clear_param_store()


@pytest.fixture(scope="session")
def make_motions(tmp_path_factory):
    """``make(n, seed=0)``: the path of a ``textures/train_a`` motions file of ``n`` motions.

    Each ``(n, seed)`` is generated once per session; treat the file as read-only (copy it to
    change it).
    """
    cache = {}

    def make(n: int, seed: int = 0):
        if (n, seed) not in cache:
            from ppl_ood.data.generate import generate_env
            from ppl_ood.sim.scenarios import get_env

            path = tmp_path_factory.mktemp(f"motions_{n}_{seed}") / "train_a.h5"
            generate_env(get_env("textures", "train_a"), n, seed, path, progress=False)
            cache[(n, seed)] = path
        return cache[(n, seed)]

    return make


#: Tests that start a local Ray cluster: one xdist worker runs them all, one after another
#: (two clusters at once would compete for Ray's fixed default ports).
RAY_GROUP = "ray"


def pytest_collection_modifyitems(config, items):
    """Group the tests for ``pytest -n 2 --dist loadgroup`` (what ``make test`` runs).

    Each module is one group, so its module-scoped fixtures (the tiny experiment run, the Ray
    cluster) are built once, on one worker, as in a serial run; the tests that start a Ray
    cluster share one group, and each script of ``test_scripts`` is a group of its own (they
    share nothing). Without pytest-xdist the marks do nothing.
    """
    def group(item) -> str:
        module = item.module.__name__
        if module.endswith("test_ray") or "bench_scale" in item.name:
            return RAY_GROUP
        # each script runs in a subprocess of its own, with no fixture to share: one group each
        return item.nodeid if module.endswith("test_scripts") else module

    for item in items:
        item.add_marker(pytest.mark.xdist_group(group(item)))

    # The longest groups first (measured), so that the two workers finish together.
    def rank(item) -> int:
        name = RAY_GROUP if group(item) == RAY_GROUP else item.module.__name__.rsplit(".")[-1]
        return LONGEST.index(name) if name in LONGEST else len(LONGEST)

    items.sort(key=rank)  # stable: the order within a module is kept


#: Groups in decreasing wall time (``pytest --durations``), scheduled first.
LONGEST = (RAY_GROUP, "test_experiment", "test_scripts", "test_tutorials", "test_kill_resume")
