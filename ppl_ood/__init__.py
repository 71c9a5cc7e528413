"""ppl-ood: task-aware generative uncertainty for out-of-distribution inputs.

A probabilistic-programming implementation of McAllister, Kahn, Clune and Levine,
"Robustness to Out-of-Distribution Inputs via Task-Aware Generative Uncertainty" (ICRA 2019).

The open registries of the swappable parts are exported here (see :mod:`ppl_ood.registry`):
``register_family``, ``register_encoder``, ``register_likelihood``, ``register_rule`` and their
lookups ``get_family``, ``get_encoder``, ``get_likelihood``, ``get_rule``. The lookups import
torch on first use only, so ``import ppl_ood`` stays light.
"""

from ppl_ood.registry import (
    ENCODERS,
    FAMILIES,
    LIKELIHOODS,
    RULES,
    load_plugins,
    register_encoder,
    register_family,
    register_likelihood,
    register_rule,
)

__version__ = "0.1.0"

_LAZY = {
    "get_family": "ppl_ood.models.families",
    "get_encoder": "ppl_ood.inference.encoders",
    "get_likelihood": "ppl_ood.models.pixel_likelihood",
    "get_rule": "ppl_ood.evaluation.rules",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ppl_ood' has no attribute {name!r}")


__all__ = [
    "ENCODERS",
    "FAMILIES",
    "LIKELIHOODS",
    "RULES",
    "__version__",
    "get_encoder",
    "get_family",
    "get_likelihood",
    "get_rule",
    "load_plugins",
    "register_encoder",
    "register_family",
    "register_likelihood",
    "register_rule",
]
