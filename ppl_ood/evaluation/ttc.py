r"""Time to collision and the intervention rules of the paper [V].

The predictor returns, for each Monte Carlo sample :math:`s` of :math:`(z, x, w)` (eq.
``our_integral``), 16 cumulative probabilities :math:`p_{s,t} = P(\text{collided by step } t)`,
:math:`t = 0..15`, one control step :math:`\Delta t` = ``DT`` = 0.25 s apart. The paper turns
"the distribution of sampled :math:`y`" into a mean :math:`\mu` and standard deviation
:math:`\sigma` of the *time to collision* and intervenes when :math:`\mu - \beta\sigma < 2` s. It
does not say how a time is drawn from one sample's 16 probabilities; :class:`TTCMethod` names the
choices and :func:`time_to_collision` documents each.

:func:`time_to_collision` consumes per-sample cumulative probabilities ``probs`` (S, B, 16).
The decision rules that read the resulting mean and spread live in
:mod:`ppl_ood.evaluation.rules` (one home for each rule).
"""

from __future__ import annotations

from enum import Enum

import torch
from torch import Tensor

from ppl_ood.config import choose
from ppl_ood.task import DT, HORIZON, THRESHOLD_S  # noqa: F401 (THRESHOLD_S re-exported)

#: Censoring time: a sample that predicts no crash within the horizon counts as ``HORIZON * DT``.
T_MAX = HORIZON * DT


class TTCMethod(str, Enum):
    """How one sample's 16 cumulative crash probabilities become one time to collision."""

    EXPECTED = "expected"
    """Default. The expected first-crash time under the sample's curve, read as the CDF of the
    crash step: :math:`E[T] = \\sum_t \\Delta t (t+1)(p_t - p_{t-1}) + T_{max}(1 - p_{15})`,
    :math:`p_{-1} = 0`. Deterministic given the probabilities, so all the spread of
    :math:`T` across samples comes from z, x and w (the epistemic and OOD uncertainty the paper
    wants), not from the aleatoric coin flip of a single curve."""

    SAMPLED = "sampled"
    """Draw :math:`u \\sim U(0, 1)` per sample and take the first step with :math:`p_t \\ge u`
    (inverse-CDF sampling; no crossing gives :math:`T_{max}`). A random time: the spread then
    also contains the aleatoric part. Seeded through ``generator``."""

    THRESHOLD = "threshold"
    """The first step with :math:`p_t \\ge 0.5` (the median crash time; :math:`T_{max}` if the
    curve never reaches 0.5). Deterministic and robust but coarse (0.25 s steps)."""


def _monotone(probs: Tensor) -> Tensor:
    """Running max over the step axis, so that the curve is a valid CDF; (..., 16) -> (..., 16)."""
    return torch.cummax(probs.clamp(0.0, 1.0), dim=-1).values


def time_to_collision(
    probs: Tensor,
    method: TTCMethod | str = TTCMethod.EXPECTED,
    generator: torch.Generator | None = None,
) -> Tensor:
    r"""Turn per-sample cumulative collision probabilities into times to collision (seconds).

    The curve is first made monotone by a running maximum (a predictor's 16 sigmoid outputs need
    not be monotone, but "collided by step t" is), then read as the CDF of the step
    :math:`t` at which the first crash happens; a crash at step :math:`t` happens at time
    :math:`(t + 1)\,\Delta t` (the label ``collided[t]`` covers the motion up to the end of step
    :math:`t`).

    **Censoring.** A sample with no crash inside the 4 s horizon counts as :math:`T_{max}` =
    ``HORIZON * DT`` = 4 s: the predictor says nothing beyond the horizon, and for the decision
    (is a crash within 2 s likely?) only times below 2 s matter, so any value at or above the
    horizon gives the same decision when :math:`\sigma` is small. The censoring shrinks both
    :math:`\mu` and :math:`\sigma` for safe scenes; it makes "all zero" give exactly 4 s and a
    step from 0 to 1 at step t give exactly :math:`(t + 1) \cdot 0.25` s.

    Args:
        probs: (..., 16) cumulative probabilities, typically (S, B, 16) from the predictive.
        method: A :class:`TTCMethod` (or its value); see its members.
        generator: Random source for :attr:`TTCMethod.SAMPLED` (ignored otherwise).

    Returns:
        (...) times in seconds, in [DT, T_MAX], float32 (or the dtype of ``probs``).

    Raises:
        ValueError: If the last axis is not ``HORIZON`` long, or ``method`` is unknown.
    """
    method = choose(TTCMethod, method, "ttc method")
    if probs.shape[-1] != HORIZON:
        raise ValueError(
            f"probs: last axis must be the {HORIZON} steps, got shape {tuple(probs.shape)}; "
            "pass (S, B, 16) cumulative probabilities"
        )
    p = _monotone(probs)  # (..., 16)
    steps = torch.arange(1, HORIZON + 1, dtype=p.dtype, device=p.device) * DT  # (16,) seconds
    if method is TTCMethod.EXPECTED:
        p_prev = torch.cat([torch.zeros_like(p[..., :1]), p[..., :-1]], dim=-1)  # (..., 16)
        mass = p - p_prev  # (..., 16) P(first crash at step t)
        return (mass * steps).sum(-1) + T_MAX * (1.0 - p[..., -1])  # (...)
    if method is TTCMethod.SAMPLED:
        u = torch.rand(p.shape[:-1] + (1,), generator=generator, dtype=p.dtype, device=p.device)
        crossed = p >= u  # (..., 16)
    else:  # THRESHOLD
        crossed = p >= 0.5  # (..., 16)
    return _first_crossing(crossed, steps)


def _first_crossing(crossed: Tensor, steps: Tensor) -> Tensor:
    """Time of the first True along the last axis, ``T_MAX`` if none; (..., 16) -> (...)."""
    any_cross = crossed.any(-1)  # (...)
    first = crossed.to(torch.uint8).argmax(-1)  # (...) index of the first True (0 if none)
    return torch.where(any_cross, steps[first], torch.full_like(steps[first], T_MAX))
