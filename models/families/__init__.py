"""Bayesian families over the collision predictor's weights, chosen by registered name.

``get_family(name, **options)`` builds one; :data:`~ppl_ood.registry.FAMILIES` is the open
registry (``@register_family("name")`` adds one). Every family offers the same interface (see
:class:`~.base.PredictorFamily`): ``model``, ``guide``, ``elbo``, ``predict_probs (S, B, 16)``,
``posterior_samples``, ``state`` / ``load_state`` / ``from_state`` and ``config``.

The built-ins:

- ``deterministic``: MAP point estimate (Delta guide, Gaussian prior), the paper's deterministic
  baseline.
- ``bootstrap``: K members, each MAP-fit to its own bootstrap resample; the posterior is the
  uniform mixture of their point masses (Efron 1994; Osband et al. 2016).
- ``concrete_dropout``: MC dropout with learned per-layer rates (Gal, Hron & Kendall 2017).
- ``bbb``: Bayes-by-backprop (Blundell et al. 2015), mean-field Gaussian guide, Gaussian prior
  (default) or the scale-mixture prior.
"""

from __future__ import annotations

import inspect

from ppl_ood.models.families.base import (
    OBS_SITE,
    PROBS_SITE,
    WEIGHT_SITE,
    FlatLayout,
    PredictorFamily,
)
from ppl_ood.models.families.bbb import BBBFamily, BBBPrior
from ppl_ood.models.families.bootstrap import BootstrapFamily
from ppl_ood.models.families.concrete_dropout import ConcreteDropoutFamily
from ppl_ood.models.families.deterministic import DeterministicFamily
from ppl_ood.registry import FAMILIES, register_family

FAMILIES.bind(PredictorFamily, "family_name")
for _cls in (DeterministicFamily, BootstrapFamily, ConcreteDropoutFamily, BBBFamily):
    register_family(_cls.family_name, _cls)


def family_options(name: str) -> list[str]:
    """The constructor options of the family ``name`` (what ``[families.NAME]`` may set)."""
    cls = FAMILIES.get(name, "family")
    return [p for p in inspect.signature(cls.__init__).parameters if p not in ("self",)]


def get_family(name: str, **options) -> PredictorFamily:
    """Build the family registered as ``name`` with its ``options`` (constructor arguments).

    Args:
        name: A registered name (``"deterministic"``, ``"bbb"``, or one of a plugin).
        **options: Keyword arguments of the family's class (``net_config``, ``prior_scale``,
            ``seed`` and the family's own, e.g. ``num_members`` for ``bootstrap``).

    Returns:
        The untrained family (a :class:`PredictorFamily`).

    Raises:
        UnknownNameError: If ``name`` is not registered (the message lists the registered ones).
        ValueError: If an option is not one of the family's constructor arguments.
    """
    cls = FAMILIES.get(name, "family")
    valid = family_options(name)
    bad = sorted(set(options) - set(valid))
    if bad:
        raise ValueError(
            f"family {cls.family_name!r}: unknown option(s) {bad}; valid options are {valid}"
        )
    return cls(**options)


def family_class(name: str) -> type[PredictorFamily]:
    """The class registered under ``name`` (for ``from_state``).

    Raises:
        UnknownNameError: If ``name`` is not registered (the message lists the registered ones).
    """
    return FAMILIES.get(name, "family")


__all__ = [
    "FAMILIES",
    "BBBFamily",
    "BBBPrior",
    "BootstrapFamily",
    "ConcreteDropoutFamily",
    "DeterministicFamily",
    "OBS_SITE",
    "PROBS_SITE",
    "WEIGHT_SITE",
    "FlatLayout",
    "PredictorFamily",
    "family_class",
    "family_options",
    "get_family",
]
