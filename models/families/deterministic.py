r"""``deterministic``: a MAP point estimate of the predictor's weights (the paper's baseline).

The model has the Gaussian weight prior of :mod:`~ppl_ood.models.families.base`; the guide is a
point mass :math:`q(w) = \delta(w - \hat w)` (``Delta(loc).to_event(1)``, one ``pyro.param``).
Maximising the ELBO then maximises :math:`\log p(w) + \sum_i \log p(y_i \mid x_i, A_i, w)`:
a MAP estimate, i.e. binary cross-entropy training with an L2 weight decay of
:math:`1 / (2\sigma_j^2)` per weight (summed over the data set, not averaged). The Delta's
entropy term is a constant and is ignored. There is no posterior spread: ``predict_probs``
returns ``S`` identical copies.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ppl_ood.models.families.base import PredictorFamily
from ppl_ood.models.families.guides import PointMassGuide


class DeterministicFamily(PredictorFamily):
    """MAP point estimate of the weights (Delta guide, Gaussian prior).

    Args:
        net_config: Keyword arguments of the predictor.
        prior_scale: Prior standard deviation (default 1;
            ``None``: fan-in scaled ``sqrt(2 / fan_in)``).
        seed: Seed of the initial weights (He/PyTorch default init of the predictor).
        pyro_name: Param-store prefix.
    """

    family_name = "deterministic"
    stochastic = False

    def __init__(self, net_config=None, prior_scale=1.0, seed=0, pyro_name=None) -> None:
        super().__init__(net_config, prior_scale, seed, pyro_name)
        self.q = PointMassGuide(self._init_w, self.pyro_name)

    @property
    def loc(self) -> nn.Parameter:
        """The point estimate ``(P,)``."""
        return self.q.loc

    def guide(self, images, actions, collided=None, num_data=None) -> Tensor:
        """Point mass at ``loc`` on site ``"w"``."""
        return self.q()

    def sample_weight_draws(self, num_samples: int) -> Tensor:
        """``(S, P)``: ``S`` copies of the point estimate."""
        return self.loc.detach().unsqueeze(0).expand(num_samples, -1)

    def _predict_probs(self, images, actions, num_samples, chunk) -> Tensor:
        probs = torch.sigmoid(self.logits(self.loc.detach(), images, actions))  # (B, 16)
        return probs.unsqueeze(0).expand(num_samples, -1, -1)  # (S, B, 16)
