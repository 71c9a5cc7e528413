"""Shared test set-up: fixed seeds, a clean Pyro param store, validation on, one thread."""

from __future__ import annotations

import random

import numpy as np
import pytest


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
