r"""``concrete_dropout``: MC dropout with learned per-layer rates (Gal, Hron & Kendall 2017).

The inputs of the dense layers ``fc``, ``init``, ``head1`` and ``head2`` of the predictor are
dropped with a learned rate :math:`p_l = \sigma(\text{logit}_l)` per layer (a ``pyro.param``).
In training the keep-mask is drawn per example from the concrete relaxation
``RelaxedBernoulli(temperature, probs=1 - p_l)`` (temperature 0.1) and divided by
:math:`1 - p_l`, so gradients reach :math:`p_l` by reparameterisation. Concrete dropout is not a
density over weights: the weights :math:`M` are point estimates (``pyro.param``) and the
variational objective's KL term is the regulariser of Gal et al., entered through
``pyro.factor("dropout_regulariser", -R)``:

.. math::  R = \sum_j \lambda_j \frac{M_j^2}{1 - p_{l(j)}}
    \;-\; \sum_l K_l\, \mathcal H(p_l),
    \qquad \mathcal H(p) = -p\log p - (1-p)\log(1-p),

with :math:`\lambda_j = 1/(2\sigma_j^2)` from the Gaussian prior of the other families (weights of
layers without dropout get :math:`\lambda_j M_j^2`) and :math:`K_l` the layer's input width. Gal
et al. write :math:`R/N` beside the *mean* NLL; Pyro's loss is the *sum* over the data set
(minibatch scaled by ``N/B``), so the data-set-size factor cancels and :math:`R` enters as is.
(Gal et al.'s code weights the entropy by 2 because its loss is twice a Gaussian NLL; with
:math:`\lambda = l^2/2` and a plain log-likelihood the entropy's coefficient is 1.)

Prediction (MC dropout): one posterior sample drops the same input units for the whole batch,
i.e. zeroes columns of the weight matrices (exact Bernoulli masks, rescaled by
:math:`1/(1-p_l)`), which is a genuine weight sample ``w`` ``(P,)``: ``posterior_samples`` and
``predict_probs`` use it, vectorised with ``vmap``.
"""

from __future__ import annotations

import math

import pyro
import pyro.distributions as dist
import torch
from torch import Tensor, nn
from torch.distributions import constraints

from ppl_ood.models.families.base import WEIGHT_SITE, PredictorFamily
from ppl_ood.models.predictor import DROPOUT_LAYERS, CollisionPredictor
from ppl_ood.models.pyro_params import bind_param


class ConcreteDropoutFamily(PredictorFamily):
    """Point-estimate weights with learned concrete-dropout rates on the dense layers.

    Args:
        init_rate: Initial dropout rate of every layer (default 0.1).
        temperature: Temperature of the concrete relaxation in training (default 0.1).
        net_config: Keyword arguments of the predictor.
        prior_scale: Weight-regulariser scale ``sigma``, ``lambda = 1 / (2 sigma^2)`` (default 1;
            ``None``: fan-in scaled). Gal et al.'s length-scale ``l`` and precision ``tau`` give
            ``lambda = l^2 / tau``.
        seed: Seed of the initial weights.
        pyro_name: Param-store prefix.
    """

    family_name = "concrete_dropout"

    def __init__(
        self,
        init_rate: float = 0.1,
        temperature: float = 0.1,
        net_config=None,
        prior_scale=1.0,
        seed=0,
        pyro_name=None,
    ) -> None:
        if not 0.0 < float(init_rate) < 1.0:
            raise ValueError(f"init_rate: must lie in (0, 1), got {init_rate!r}")
        if not float(temperature) > 0.0:
            raise ValueError(f"temperature: must be positive, got {temperature!r}")
        super().__init__(net_config, prior_scale, seed, pyro_name)
        self.init_rate, self.temperature = float(init_rate), float(temperature)
        self.layers = list(DROPOUT_LAYERS)
        self.widths = [self._dropout_widths[n] for n in self.layers]
        self.loc = nn.Parameter(self._init_w.clone())  # (P,)
        logit = math.log(self.init_rate) - math.log1p(-self.init_rate)
        self.rate_logit = nn.Parameter(torch.full((len(self.layers),), logit))  # (L,)
        # Per element: weight-decay coefficient, and the dropout layer it belongs to (0 = none).
        self.register_buffer("decay", 0.5 / self.prior_std**2, persistent=False)
        owner = torch.zeros(self.num_weights, dtype=torch.long)
        self._col_slices = []
        for i, layer in enumerate(self.layers, start=1):
            for name in (f"{layer}.weight", f"{layer}.bias"):
                off, size = self._offset(name)
                owner[off : off + size] = i
            off, size = self._offset(f"{layer}.weight")
            self._col_slices.append((off, size))
        self.register_buffer("owner", owner, persistent=False)

    def _offset(self, name: str) -> tuple[int, int]:
        off = 0
        for n, s in zip(self.layout.names, self.layout.sizes):
            if n == name:
                return off, s
            off += s
        raise KeyError(name)

    def options(self) -> dict:  # noqa: D102
        return {**super().options(), "init_rate": self.init_rate, "temperature": self.temperature}

    def rates(self) -> Tensor:
        """Current dropout rates ``(L,)`` of the layers ``fc, init, head1, head2``."""
        return torch.sigmoid(self.rate_logit.detach())

    # ----------------------------------------------------------------- pyro
    def model(self, images, actions, collided=None, num_data=None) -> Tensor:
        """Pyro model with relaxed dropout masks and the concrete-dropout regulariser.

        With labels (training) the masks are relaxed and drawn per example. Without labels
        (prediction) one MC-dropout weight sample is drawn as site ``"w"``
        (:class:`MCDropoutWeights`), so ``pyro.infer.Predictive`` can replay
        :meth:`posterior_samples`.
        """
        if collided is None:
            w = pyro.sample(WEIGHT_SITE, MCDropoutWeights(self))  # (P,)
            return self.observe(self.logits(w, images, actions), None, num_data)
        w = bind_param(f"{self.pyro_name}.loc", self.loc)  # (P,)
        logit = bind_param(f"{self.pyro_name}.rate_logit", self.rate_logit)  # (L,)
        p = torch.sigmoid(logit)
        keep = 1.0 - p
        b = images.shape[0]
        masks = {}
        for i, (layer, width) in enumerate(zip(self.layers, self.widths)):
            relaxed = dist.RelaxedBernoulli(
                logit.new_tensor(self.temperature), logits=-logit[i].expand(b, width)
            )
            masks[layer] = relaxed.rsample() / keep[i]  # (B, width)
        keep_per_w = torch.cat([keep.new_ones(1), keep])[self.owner]  # (P,)
        entropy = -(p * p.log() + keep * keep.log())  # (L,)
        widths = p.new_tensor(self.widths)
        reg = (self.decay * w.pow(2) / keep_per_w).sum() - (widths * entropy).sum()
        pyro.factor("dropout_regulariser", -reg)
        logits = self.logits(w, images, actions, masks)  # (B, 16)
        return self.observe(logits, collided, num_data)

    def guide(self, images, actions, collided=None, num_data=None) -> None:
        """Empty: the masks are drawn inside the model (see the module docstring)."""
        return None

    # ----------------------------------------------------------------- prediction
    def sample_masks(self, num_samples: int) -> dict[str, Tensor]:
        """Exact Bernoulli input masks, rescaled by ``1 / (1 - p_l)``: ``{layer: (S, width)}``."""
        keep = 1.0 - self.rates()
        return {
            layer: torch.bernoulli(keep[i].expand(num_samples, width)) / keep[i]
            for i, (layer, width) in enumerate(zip(self.layers, self.widths))
        }

    def masks_to_weights(self, masks: dict[str, Tensor]) -> Tensor:
        """The weight samples ``(S, P)`` equivalent to batch-shared masks (columns scaled)."""
        w = self.loc.detach()
        s = next(iter(masks.values())).shape[0]
        out = w.expand(s, -1).clone()  # (S, P)
        for (off, size), layer, width in zip(self._col_slices, self.layers, self.widths):
            out[:, off : off + size] *= masks[layer].repeat(1, size // width)  # row-major W
        return out

    def sample_weight_draws(self, num_samples: int) -> Tensor:
        """``(S, P)`` MC-dropout weight samples: dropped input columns zeroed, rest rescaled."""
        return self.masks_to_weights(self.sample_masks(num_samples))

    def _predict_probs(self, images, actions, num_samples, chunk) -> Tensor:
        # vmap over the masks, not over (S, P) weight copies: the convs (before any dropout)
        # are computed once for all samples; same masks give the same numbers as the weights.
        masks = self.sample_masks(num_samples)
        params = self.layout.unflatten(self.loc.detach())

        def one(m):
            return CollisionPredictor.functional(params, images, actions, m)

        s_chunk = max(1, chunk // max(1, images.shape[0]))
        outs = []
        for s0 in range(0, num_samples, s_chunk):
            m = {k: v[s0 : s0 + s_chunk] for k, v in masks.items()}
            outs.append(torch.sigmoid(torch.func.vmap(one)(m)))
        return torch.cat(outs, dim=0)  # (S, B, 16)


class MCDropoutWeights(dist.TorchDistribution):
    """The MC-dropout distribution of the weight vector ``(P,)`` of a concrete-dropout family.

    A draw zeroes the columns of dropped input units (exact Bernoulli masks) and rescales the
    rest by ``1 / (1 - p_l)``. It has no density (the weights are point estimates times masks):
    ``log_prob`` raises; it serves prediction only.

    Args:
        family: The :class:`ConcreteDropoutFamily` whose weights and rates it uses.
    """

    arg_constraints: dict = {}
    support = constraints.real_vector

    def __init__(self, family: ConcreteDropoutFamily, validate_args=None) -> None:
        self.family = family
        super().__init__(torch.Size(), torch.Size([family.num_weights]), validate_args=False)

    def sample(self, sample_shape=()) -> Tensor:  # noqa: D102
        n = int(torch.Size(sample_shape).numel())
        with torch.no_grad():
            w = self.family.sample_weight_draws(n)  # (n, P)
        return w.reshape(*sample_shape, self.family.num_weights)

    def log_prob(self, value: Tensor) -> Tensor:  # noqa: D102
        raise NotImplementedError(
            "concrete_dropout: the MC-dropout weight distribution has no density; it is used "
            "for prediction only (train with labels)"
        )
