r"""A lean ``TraceMeanField_ELBO``: the same estimator, without log-densities it never reads.

``pyro.infer.TraceMeanField_ELBO`` uses the analytic KL :math:`\mathrm{KL}(q(w)\,\|\,p(w))`
for a latent site whenever one is registered, yet Pyro's trace machinery still evaluates
``log q(w)`` and ``log p(w)`` at every such site first (for Bayes-by-backprop: two passes over
all ``P`` weights per step, measured ~10 % of a step). :class:`MeanField_ELBO` builds the same
traces but marks sites with an analytic KL as already scored, so only the observed sites and the
sites without a closed-form KL are evaluated. The loss and gradients are identical (tested against
``TraceMeanField_ELBO``). With Pyro validation on, it defers to the parent unchanged (all checks).
"""

from __future__ import annotations

from pyro import poutine
from pyro.distributions.score_parts import ScoreParts
from pyro.infer import TraceMeanField_ELBO
from pyro.infer.util import is_validation_enabled
from pyro.poutine.util import prune_subsample_sites
from torch.distributions import Independent
from torch.distributions.kl import _dispatch_kl

from ppl_ood.models.families.distributions import DiagNormalPrior


def has_analytic_kl(q, p) -> bool:
    """Whether ``kl_divergence(q, p)`` has a closed form registered (without computing it)."""
    if isinstance(p, DiagNormalPrior):
        from torch.distributions import Normal

        return (
            isinstance(q, Independent)
            and isinstance(q.base_dist, Normal)
            and q.reinterpreted_batch_ndims == 1
        )
    if isinstance(q, Independent) and isinstance(p, Independent):
        return q.reinterpreted_batch_ndims == p.reinterpreted_batch_ndims and has_analytic_kl(
            q.base_dist, p.base_dist
        )
    if isinstance(q, Independent) or isinstance(p, Independent):
        return False
    return _dispatch_kl(type(q), type(p)) is not NotImplemented


class MeanField_ELBO(TraceMeanField_ELBO):  # noqa: N801  (Pyro's naming)
    """``TraceMeanField_ELBO`` that skips the unused log-densities of analytic-KL sites."""

    def _get_trace(self, model, guide, args, kwargs):
        if is_validation_enabled():
            return super()._get_trace(model, guide, args, kwargs)
        guide_trace = poutine.trace(guide).get_trace(*args, **kwargs)
        model_trace = poutine.trace(poutine.replay(model, trace=guide_trace)).get_trace(
            *args, **kwargs
        )
        guide_trace = prune_subsample_sites(guide_trace)
        model_trace = prune_subsample_sites(model_trace)
        analytic = set()
        for name, site in model_trace.nodes.items():
            if site["type"] != "sample" or site["is_observed"] or name not in guide_trace.nodes:
                continue
            if has_analytic_kl(guide_trace.nodes[name]["fn"], site["fn"]):
                analytic.add(name)
        model_trace.compute_log_prob(site_filter=lambda name, site: name not in analytic)
        for name in analytic:  # pre-fill the memo: TraceMeanField reads only the KL here
            g = guide_trace.nodes[name]
            zero = g["value"].new_zeros(())
            g["score_parts"] = ScoreParts(log_prob=zero, score_function=0, entropy_term=zero)
            g["log_prob"] = g["unscaled_log_prob"] = zero
            g["log_prob_sum"] = zero
        guide_trace.compute_score_parts()
        return model_trace, guide_trace
