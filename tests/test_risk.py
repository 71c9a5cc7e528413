"""Time to collision and intervention rules on hand-made curves with known answers."""

from __future__ import annotations

import pytest
import torch

from ppl_ood.evaluation.rules import get_rule
from ppl_ood.evaluation.ttc import T_MAX, TTCMethod, time_to_collision
from ppl_ood.task import DT, HORIZON


def step_curve(t: int) -> torch.Tensor:
    """0 before step t, 1 from step t on: a certain crash at step t."""
    p = torch.zeros(HORIZON)
    p[t:] = 1.0
    return p


@pytest.mark.parametrize("method", list(TTCMethod))
def test_all_zero_is_censored_at_horizon(method):
    probs = torch.zeros(5, 3, HORIZON)  # (S, B, 16)
    ttc = time_to_collision(probs, method, generator=torch.Generator().manual_seed(0))
    assert ttc.shape == (5, 3) and ttc.dtype == torch.float32
    assert torch.allclose(ttc, torch.full((5, 3), 4.0))
    assert T_MAX == 4.0 == HORIZON * DT


@pytest.mark.parametrize("method", list(TTCMethod))
@pytest.mark.parametrize("t", [0, 3, 7, 15])
def test_step_to_one_at_t(method, t):
    ttc = time_to_collision(step_curve(t)[None, None], method)
    assert ttc.item() == pytest.approx((t + 1) * 0.25)


def test_expected_time_of_a_mixture():
    # half the mass at step 1 (0.5 s), the rest never crashes (censored at 4 s)
    p = torch.zeros(HORIZON)
    p[1:] = 0.5
    assert time_to_collision(p, "expected").item() == pytest.approx(0.5 * 0.5 + 0.5 * 4.0)
    assert time_to_collision(p, "threshold").item() == pytest.approx(0.5)


def test_non_monotone_curve_uses_running_max():
    p = torch.zeros(HORIZON)
    p[2] = 0.8  # a spike that later "uncollides": treated as collided from step 2 on at 0.8
    q = torch.zeros(HORIZON)
    q[2:] = 0.8
    for m in TTCMethod:
        g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        assert torch.equal(time_to_collision(p, m, g1), time_to_collision(q, m, g2))


def test_sampled_is_seeded_and_matches_expected_on_average():
    p = torch.linspace(0.0, 0.9, HORIZON).expand(20000, HORIZON)
    a = time_to_collision(p, TTCMethod.SAMPLED, torch.Generator().manual_seed(0))
    b = time_to_collision(p, TTCMethod.SAMPLED, torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    expected = time_to_collision(p[:1], TTCMethod.EXPECTED).item()
    assert a.mean().item() == pytest.approx(expected, abs=0.03)  # MC error ~ 0.01
    assert set(torch.unique(a).tolist()) <= {DT * (k + 1) for k in range(HORIZON)} | {4.0}


def test_ttc_rejects_bad_input():
    with pytest.raises(ValueError, match="probs: last axis must be the 16 steps"):
        time_to_collision(torch.zeros(2, 15))
    with pytest.raises(ValueError, match="ttc method: unknown name 'median'"):
        time_to_collision(torch.zeros(2, 16), "median")


def test_intervention_rules():
    mean = [1.0, 3.0, 3.0, 4.0]
    std = [0.0, 0.5, 2.0, 0.0]
    unc, det, nll = get_rule("uncertainty"), get_rule("deterministic"), get_rule("nll")
    assert unc.intervene(0.0, ttc_mean=mean, ttc_std=std).tolist() == [True, False, False, False]
    assert unc.intervene(1.0, ttc_mean=mean, ttc_std=std).tolist() == [True, False, True, False]
    grid = unc.intervene([0.0, 1.0, 3.0], ttc_mean=mean, ttc_std=std)
    assert grid.shape == (3, 4) and grid[2].tolist() == [True, True, True, False]
    assert det.intervene(1.5, ttc_mean=mean).tolist() == [True, True, True, False]
    assert det.intervene([0.0, 2.5], ttc_mean=mean).shape == (2, 4)
    assert nll.intervene(2.0, nll=[1.0, 5.0]).tolist() == [False, True]
