r"""``bootstrap``: an ensemble of MAP fits to bootstrap resamples (Efron 1994; Osband et al. 2016).

Member :math:`k` is a :class:`~.deterministic.DeterministicFamily` fit by MAP to its own
resample of the training set (``N`` draws with replacement, seeded by ``(seed, k)``) from its own
initial weights. The posterior is the uniform mixture of their point masses,

.. math::  q(w) = \frac1K \sum_{k=1}^K \delta(w - \hat w_k),

which the guide samples as an auxiliary member index ``k ~ Categorical(1/K)`` (site ``"member"``,
``is_auxiliary``) followed by ``w ~ Delta(\hat w_k)`` on the model's weight site ``"w"``. It is an
empirical posterior: the stacked member weights ``{"w": (K, P)}`` passed as
``posterior_samples`` to ``pyro.infer.Predictive(fam.model, ...)`` reproduce the members exactly.
Training is done member by member by :func:`ppl_ood.inference.svi.train_family` (independent
tasks, parallel over ``workers``); ``resample=False`` gives a plain ensemble (same data, different
initialisations), which the paper notes works as well as resampling for deep networks.
"""

from __future__ import annotations

import numpy as np
import pyro
import pyro.distributions as dist
import torch
from torch import Tensor, nn

from ppl_ood.models.families.base import WEIGHT_SITE, PredictorFamily
from ppl_ood.models.families.deterministic import DeterministicFamily
from ppl_ood.models.families.distributions import PointMass
from ppl_ood.models.pyro_params import bind_param
from ppl_ood.models.validate import MAX_MEMBERS, check_count


class BootstrapFamily(PredictorFamily):
    """Uniform mixture of ``num_members`` point masses, each a MAP fit to a bootstrap resample.

    Args:
        num_members: Ensemble size ``K`` (default 5).
        resample: Draw a bootstrap resample per member (``False``: every member sees all data).
        net_config: Keyword arguments of the predictor.
        prior_scale: Prior standard deviation (default 1;
            ``None``: fan-in scaled ``sqrt(2 / fan_in)``).
        seed: Base seed; member ``k`` initialises from and resamples with ``(seed, k)``.
        pyro_name: Param-store prefix.
    """

    family_name = "bootstrap"
    is_ensemble = True

    def __init__(
        self,
        num_members: int = 5,
        resample: bool = True,
        net_config=None,
        prior_scale=1.0,
        seed=0,
        pyro_name=None,
    ) -> None:
        if isinstance(num_members, bool) or not isinstance(num_members, int) or num_members < 1:
            raise ValueError(f"num_members: must be a positive integer, got {num_members!r}")
        check_count(num_members, "num_members", 1, MAX_MEMBERS)  # before any member is built
        super().__init__(net_config, prior_scale, seed, pyro_name)
        self.num_members = num_members
        self.resample = bool(resample)
        inits = [self._member(k)._init_w for k in range(num_members)]
        self.locs = nn.Parameter(torch.stack(inits))  # (K, P)

    def options(self) -> dict:  # noqa: D102
        return {**super().options(), "num_members": self.num_members, "resample": self.resample}

    # ----------------------------------------------------------------- members
    def member_seed(self, k: int) -> int:
        """Seed of member ``k`` (its initial weights and its resample)."""
        return int(np.random.SeedSequence([self.seed, k]).generate_state(1)[0] % (2**31))

    def member_config(self, k: int) -> dict:
        """``config()`` of member ``k``: a deterministic family."""
        return {
            "family": DeterministicFamily.family_name,
            "net": dict(self.net_config),
            "options": {
                "prior_scale": self.prior_scale,
                "seed": self.member_seed(k),
                "pyro_name": f"{self.pyro_name}.member{k}",
            },
        }

    def _member(self, k: int) -> DeterministicFamily:
        cfg = self.member_config(k)
        return DeterministicFamily(net_config=cfg["net"], **cfg["options"])

    def member(self, k: int) -> DeterministicFamily:
        """Member ``k`` as a deterministic family holding its fitted weights."""
        m = self._member(k)
        with torch.no_grad():
            m.loc.copy_(self.locs[k])
        return m

    def resample_indices(self, k: int, n: int) -> np.ndarray:
        """Rows of the training set (``N = n``) member ``k`` is fit to (int64 ``(n,)``)."""
        if not self.resample:
            return np.arange(n, dtype=np.int64)
        rng = np.random.default_rng(self.member_seed(k))
        return rng.integers(0, n, size=n, dtype=np.int64)

    def set_members(self, weights: list[Tensor]) -> None:
        """Store the fitted flat weights of every member (``K`` tensors ``(P,)``)."""
        if len(weights) != self.num_members:
            raise ValueError(f"weights: expected {self.num_members} members, got {len(weights)}")
        with torch.no_grad():
            self.locs.copy_(torch.stack([w.reshape(-1) for w in weights]))

    # ----------------------------------------------------------------- pyro
    def guide(self, images, actions, collided=None, num_data=None) -> Tensor:
        """Uniform mixture of point masses: ``k ~ Categorical``, then ``w ~ Delta(locs[k])``."""
        locs = bind_param(f"{self.pyro_name}.locs", self.locs)
        probs = locs.new_full((self.num_members,), 1.0 / self.num_members)
        k = pyro.sample("member", dist.Categorical(probs), infer={"is_auxiliary": True})
        return pyro.sample(WEIGHT_SITE, PointMass(locs[k], event_dim=1))

    # ----------------------------------------------------------------- prediction
    def sample_weight_draws(self, num_samples: int) -> Tensor:
        """``(S, P)``: the members cycled, ``w_s = locs[s mod K]``."""
        idx = torch.arange(num_samples) % self.num_members
        return self.locs.detach()[idx]

    def _predict_probs(self, images, actions, num_samples, chunk) -> Tensor:
        k = min(num_samples, self.num_members)
        probs = self._probs_for(self.locs.detach()[:k], images, actions, chunk)  # (K, B, 16)
        return probs[torch.arange(num_samples) % k]  # (S, B, 16)
