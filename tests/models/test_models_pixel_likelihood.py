"""The discretized logistic is a proper pmf on the 256 levels and exact at small scales."""

from __future__ import annotations

import pytest
import torch

from ppl_ood.models.pixel_likelihood import DiscretizedLogistic

LEVELS = torch.arange(256, dtype=torch.float64) / 255


def _exact_log_pmf(loc: float, log_scale: float) -> torch.Tensor:
    """Float64 bin masses, each computed on the side of the mode that avoids cancellation."""
    s, h = torch.exp(torch.tensor(log_scale, dtype=torch.float64)), 0.5 / 255
    lo, hi = (LEVELS - h - loc) / s, (LEVELS + h - loc) / s
    # Below the mode use CDF differences, above it survival differences (no 1 - 1 cancellation).
    below = torch.log(torch.sigmoid(hi) - torch.sigmoid(lo))
    above = torch.log(torch.sigmoid(-lo) - torch.sigmoid(-hi))
    out = torch.where(LEVELS <= loc, below, above)
    out[0] = torch.nn.functional.logsigmoid(hi[0])
    out[-1] = torch.nn.functional.logsigmoid(-lo[-1])
    return out


@pytest.mark.parametrize("log_scale", [-8.0, -6.0, -3.0, 0.0])
def test_log_prob_matches_float64_reference(log_scale):
    loc = 0.5  # exactly representable, so float32 and float64 agree on the location
    d = DiscretizedLogistic(torch.full((256,), loc), torch.full((256,), log_scale))
    got = d.log_prob(LEVELS.float()).double()
    ref = _exact_log_pmf(loc, log_scale)
    finite = torch.isfinite(ref)
    rel = (got - ref)[finite].abs() / ref[finite].abs().clamp_min(1.0)
    assert rel.max() < 2e-3  # float32 evaluation; the old pdf fallback was off by 3.4 nats here
    assert torch.logsumexp(got, 0).abs() < 1e-4  # the masses sum to one
