r"""Shared machinery of the Bayesian families over the predictor's weights.

All weights of the :class:`~ppl_ood.models.predictor.CollisionPredictor` are gathered in one
flat vector ``w`` of length ``P`` (:class:`FlatLayout` maps it to the named tensors as views), so
each family has **one** weight site ``"w"`` (:data:`WEIGHT_SITE`) with ``event_shape (P,)``.
That keeps Pyro's per-site and per-parameter overhead at one site, and stacked samples
``(S, P)`` feed ``torch.func.vmap`` directly.

Model of every family (weights outside the data plate, so their prior/KL counts once per data
set; only the likelihood is subsampled and scaled by ``N / B``):

.. math::  w \sim p(w), \qquad y_{i,t} \sim \operatorname{Bernoulli}(\sigma(f_w(x_i, A_i)_t)),
    \quad i \in \text{minibatch of } N.

The prior :math:`p(w)` is a zero-mean Gaussian with one shared standard deviation ``prior_scale``
(default 1, as Blundell et al.), or, with ``prior_scale=None``, a per-tensor standard deviation
:math:`\sqrt{2 / \text{fan\_in}}` (He et al. 2015: a draw from the prior is a sensible network).
The fan-in prior is much tighter: as a MAP weight decay it is far stronger than the likelihood of a
few thousand motions (measured: a deterministic fit of 2,000 synthetic motions stayed at the
marginal rate with it, and reached 1.0 against 8.1 nats validation NLL with ``prior_scale=1``).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, ClassVar

import pyro
import pyro.distributions as dist
import torch
from torch import Tensor, nn

from ppl_ood.models.families.distributions import DiagNormalPrior, PointMass  # noqa: F401 (re-export)
from ppl_ood.models.predictor import CollisionPredictor
from ppl_ood.models.pyro_params import data_plate
from ppl_ood.models.validate import validate_batch, validate_num_samples

WEIGHT_SITE = "w"
"""Name of the (flat) weight site of every family's model."""

OBS_SITE = "y"
"""Name of the observed per-step collision labels ``(B, 16)``."""

PROBS_SITE = "probs"
"""Deterministic site ``(B, 16)`` of P(collided by step t), recorded when ``collided is None``."""


class FlatLayout:
    """Map a flat vector ``(P,)`` to the predictor's named parameter tensors (views).

    Args:
        net: A predictor whose parameter names and shapes define the layout.
    """

    def __init__(self, net: CollisionPredictor) -> None:
        params = net.param_dict()
        self.names = list(params)
        self.shapes = [tuple(t.shape) for t in params.values()]
        self.sizes = [t.numel() for t in params.values()]
        self.numel = sum(self.sizes)

    def unflatten(self, w: Tensor) -> OrderedDict[str, Tensor]:
        """``(P,)`` -> ``{name: tensor}`` (views; works under ``vmap``)."""
        parts = torch.split(w, self.sizes, dim=-1)
        lead = w.shape[:-1]
        return OrderedDict(
            (n, p.reshape(*lead, *s)) for n, p, s in zip(self.names, parts, self.shapes)
        )

    def flatten(self, params: dict[str, Tensor]) -> Tensor:
        """``{name: tensor}`` -> ``(P,)``."""
        return torch.cat([params[n].reshape(-1) for n in self.names])

    def per_tensor(self, values: dict[str, float]) -> Tensor:
        """Expand one value per named tensor to a ``(P,)`` vector."""
        return torch.cat(
            [torch.full((s,), float(values[n])) for n, s in zip(self.names, self.sizes)]
        )


class PredictorFamily(nn.Module):
    """Base class of a variational family over the predictor's weights.

    Subclasses set :attr:`family_name`, define their trainable ``nn.Parameter`` s, and implement
    :meth:`guide`, :meth:`sample_weight_draws` and (optionally) override :meth:`model`.

    Args:
        net_config: Keyword arguments of :class:`CollisionPredictor`.
        prior_scale: Standard deviation of the Gaussian weight prior (default 1); ``None`` uses
            the per-tensor fan-in scale ``sqrt(2 / fan_in)``.
        seed: Seed of the initial weights.
        pyro_name: Prefix of this family's parameters in Pyro's param store.
    """

    family_name: ClassVar[str] = ""
    stochastic: ClassVar[bool] = True
    """Whether predictions differ between samples (``False`` for a point estimate)."""

    def __init__(
        self,
        net_config: dict | None = None,
        prior_scale: float | None = 1.0,
        seed: int = 0,
        pyro_name: str | None = None,
    ) -> None:
        super().__init__()
        self.net_config = dict(net_config or {})
        self.prior_scale = None if prior_scale is None else float(prior_scale)
        self.seed = int(seed)
        self.pyro_name = str(pyro_name or self.family_name)
        with torch.random.fork_rng():
            torch.manual_seed(self.seed)
            template = CollisionPredictor.from_config(self.net_config)
        self.net_config = template.config()
        self.layout = FlatLayout(template)
        fan_in = template.fan_in()
        if self.prior_scale is None:
            std = {n: (2.0 / fan_in[n]) ** 0.5 for n in self.layout.names}
        else:
            std = {n: self.prior_scale for n in self.layout.names}
        self.register_buffer("prior_std", self.layout.per_tensor(std), persistent=False)
        self._prior = DiagNormalPrior(self.prior_std)
        self._init_w = self.layout.flatten(template.param_dict()).detach().clone()  # (P,)
        self._dropout_widths = template.dropout_widths()

    # ----------------------------------------------------------------- options
    def options(self) -> dict[str, Any]:
        """Constructor options of the subclass (JSON-able), without ``net_config``."""
        return {"prior_scale": self.prior_scale, "seed": self.seed, "pyro_name": self.pyro_name}

    def config(self) -> dict:
        """JSON-able description: ``{"family": name, "net": ..., "options": ...}``."""
        return {"family": self.family_name, "net": dict(self.net_config), "options": self.options()}

    @property
    def num_weights(self) -> int:
        """Length ``P`` of the flat weight vector."""
        return self.layout.numel

    # ----------------------------------------------------------------- network
    def logits(self, w: Tensor, images: Tensor, actions: Tensor, masks=None) -> Tensor:
        """Predictor logits ``(B, 16)`` for one flat weight vector ``w`` ``(P,)``."""
        return CollisionPredictor.functional(self.layout.unflatten(w), images, actions, masks)

    def batched_logits(self, w: Tensor, images: Tensor, actions: Tensor) -> Tensor:
        """Logits ``(S, B, 16)`` for stacked weights ``w`` ``(S, P)`` (``torch.func.vmap``)."""
        fn = torch.func.vmap(self.logits, in_dims=(0, None, None))
        return fn(w, images, actions)

    def weight_prior(self) -> dist.TorchDistribution:
        r"""The prior :math:`p(w) = \mathcal N(0, \operatorname{diag}\sigma^2)`, event ``(P,)``.

        Built again when the family moved (``.to(device)``), so the prior follows it.
        """
        if self._prior.std is not self.prior_std:
            self._prior = DiagNormalPrior(self.prior_std)
        return self._prior

    # ----------------------------------------------------------------- pyro
    def data_plate(self, batch: int, num_data: int | None):
        """``pyro.plate("data", N, subsample=...)`` scaling a minibatch of ``batch`` by ``N/B``."""
        return data_plate(batch, num_data)

    def sample_weights(self) -> Tensor:
        """Pyro statement of the weight site under the prior (``"w"``, outside any plate)."""
        return pyro.sample(WEIGHT_SITE, self.weight_prior())

    def model(
        self,
        images: Tensor,
        actions: Tensor,
        collided: Tensor | None = None,
        num_data: int | None = None,
    ) -> Tensor:
        """Pyro model: ``w ~ p(w)``; ``y ~ Bernoulli(logits=f_w(x, A))`` in plate ``"data"``.

        Args:
            images: ``(B, 3, 36, 64)`` in ``[0, 1]``.
            actions: ``(B, 16)`` in ``[-1, 1]``.
            collided: ``(B, 16)`` 0/1 labels to condition on, or ``None`` to sample them.
            num_data: Size ``N`` of the data set the minibatch is drawn from (scale ``N/B``).

        Returns:
            ``y`` ``(B, 16)``.
        """
        w = self.sample_weights()  # (P,)
        logits = self.logits(w, images, actions)  # (B, 16)
        return self.observe(logits, collided, num_data)

    def observe(self, logits: Tensor, collided: Tensor | None, num_data: int | None) -> Tensor:
        """The likelihood: ``y ~ Bernoulli(logits)`` (site ``"y"``) in plate ``"data"``.

        Without labels (prediction), the per-step probabilities are also recorded as the
        deterministic site ``"probs"`` ``(B, 16)`` (``pyro.infer.Predictive`` can return it).
        """
        with self.data_plate(logits.shape[0], num_data):
            if collided is None:
                pyro.deterministic(PROBS_SITE, torch.sigmoid(logits), event_dim=1)
            return pyro.sample(OBS_SITE, dist.Bernoulli(logits=logits).to_event(1), obs=collided)

    def guide(self, images, actions, collided=None, num_data=None) -> Tensor:  # pragma: no cover
        """The variational family over ``w`` (implemented by each family)."""
        raise NotImplementedError

    def elbo(self, num_particles: int = 1) -> pyro.infer.ELBO:
        """The SVI objective this family trains with."""
        return pyro.infer.Trace_ELBO(num_particles=num_particles)

    # ----------------------------------------------------------------- prediction
    def sample_weight_draws(self, num_samples: int) -> Tensor:  # pragma: no cover
        """``(S, P)`` weight draws from the fitted posterior (implemented by each family)."""
        raise NotImplementedError

    def posterior_samples(self, num_samples: int) -> dict[str, Tensor]:
        """Posterior samples under the model's site names: ``{"w": (S, P)}``.

        Passed as ``posterior_samples`` to ``pyro.infer.Predictive(fam.model, ...)`` they give
        the same predictions as :meth:`predict_probs`.
        """
        validate_num_samples(num_samples)
        with torch.no_grad():
            return {WEIGHT_SITE: self.sample_weight_draws(num_samples)}

    def predict_probs(
        self, images: Tensor, actions: Tensor, num_samples: int = 100, chunk: int = 8192
    ) -> Tensor:
        """``(S, B, 16)`` samples of P(collided by step t) under the fitted posterior.

        Args:
            images: ``(B, 3, 36, 64)`` in ``[0, 1]``.
            actions: ``(B, 16)`` in ``[-1, 1]``.
            num_samples: ``S``.
            chunk: Maximum ``S_chunk * B`` predictor evaluations held in memory at once.
        """
        validate_batch(images, actions)
        validate_num_samples(num_samples)
        with torch.no_grad():
            return self._predict_probs(images, actions, num_samples, chunk)

    def _predict_probs(self, images, actions, num_samples, chunk) -> Tensor:
        w = self.sample_weight_draws(num_samples)  # (S, P)
        return self._probs_for(w, images, actions, chunk)

    def _probs_for(self, w: Tensor, images: Tensor, actions: Tensor, chunk: int) -> Tensor:
        b = max(1, images.shape[0])
        s_chunk = max(1, chunk // b)
        outs = [torch.sigmoid(self.batched_logits(ws, images, actions)) for ws in w.split(s_chunk)]
        return torch.cat(outs, dim=0)  # (S, B, 16)

    # ----------------------------------------------------------------- state
    def state(self) -> tuple[dict[str, Tensor], dict]:
        """``(tensors, meta)`` to save: trainable tensors by name, and :meth:`config`."""
        tensors = {k: v.detach().clone() for k, v in self.named_parameters()}
        return tensors, {"config": self.config()}

    def load_state(self, tensors: dict[str, Tensor], meta: dict | None = None) -> None:
        """Copy saved tensors into this family's parameters (in place).

        Raises:
            ValueError: If names or shapes do not match this family.
        """
        own = dict(self.named_parameters())
        if set(own) != set(tensors):
            raise ValueError(
                f"tensors: expected {sorted(own)} for family {self.family_name!r}, "
                f"got {sorted(tensors)}"
            )
        with torch.no_grad():
            for k, p in own.items():
                if tuple(tensors[k].shape) != tuple(p.shape):
                    raise ValueError(
                        f"tensors[{k!r}]: shape {tuple(tensors[k].shape)} does not match "
                        f"{tuple(p.shape)}; the checkpoint was made with another net config"
                    )
                p.copy_(tensors[k])

    @classmethod
    def from_state(cls, tensors: dict[str, Tensor], meta: dict) -> PredictorFamily:
        """Build a family from :meth:`state` output."""
        cfg = meta["config"]
        fam = cls(net_config=cfg["net"], **cfg["options"])
        fam.load_state(tensors, meta)
        return fam
