r"""A risk-averse closed-loop drive: the method of the paper used as the car's own planner [III-D].

At each decision the car renders its camera image x*, draws ``candidates`` smoothed steering
plans (:func:`~ppl_ood.data.drive.candidate_plans`), and asks the posterior predictive for each
plan's distribution over time to collision (S samples of z, x and w;
:func:`~ppl_ood.inference.predictive.posterior_predictive`). It keeps the plan of lowest
predicted probability of a collision within the horizon and applies the paper's rule to it:

* if :math:`\mu - \beta\sigma < 2` s (for the deterministic family without a VAE,
  :math:`\sigma = 0`), the car stops and **asks for help**: the intervention is counted and a
  person puts the car at a fresh free pose (the recovery);
* otherwise it drives **one control step** of the plan (receding horizon). If that step
  collides the **crash** is counted and the car is put at a fresh free pose.

The drive reports crashes, interventions and the distance driven, and keeps, per decision, the
pose, the image, the chosen plan and its time-to-collision samples, for the animation of
:func:`ppl_ood.figures.closed_loop.drive_animation`. The simulator is the ground truth; the
planner never sees it (unlike :func:`ppl_ood.data.drive.drive`, whose oracle planner makes the
drives of the experiments' drive figure).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ppl_ood.data.drive import candidate_plans
from ppl_ood.inference.predictive import images_from_uint8, posterior_predictive
from ppl_ood.task import HORIZON

__all__ = ["ClosedLoopDrive", "DriveSummary", "risk_averse_drive", "DRIVE", "INTERVENE", "CRASH"]

#: Event codes per decision.
DRIVE, INTERVENE, CRASH = 0, 1, 2


@dataclass
class DriveSummary:
    """What one closed-loop drive did.

    Attributes:
        env: The environment.
        encoder: The encoder posterior (``amortized``: with the VAE; ``none``: without).
        family: The predictor family.
        decisions: Decisions made.
        crashes: Control steps that collided.
        interventions: Times the rule fired (the car stopped and asked for help).
        distance_m: Metres driven.
        crashes_per_100m, interventions_per_100m: The counts per 100 m driven (NaN when the
            car drove no metre; ``null`` in ``summary.json``, which is strict JSON).
        beta, threshold_s, candidates, samples, seed: The settings.
        seconds: Wall time.
    """

    env: str
    encoder: str
    family: str
    decisions: int
    crashes: int
    interventions: int
    distance_m: float
    crashes_per_100m: float
    interventions_per_100m: float
    beta: float
    threshold_s: float
    candidates: int
    samples: int
    seed: int
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict."""
        return asdict(self)


@dataclass
class ClosedLoopDrive:
    """One drive: per decision t of T.

    Attributes:
        poses: (T, 3) ``(x, y, yaw)`` where the decision was made.
        images: uint8 (T, 36, 64, 3) the camera image there.
        plans: float32 (T, 16) the chosen plan.
        ttc: float32 (T, S) its time-to-collision samples (s).
        events: int8 (T,) :data:`DRIVE`, :data:`INTERVENE` or :data:`CRASH`.
        summary: The :class:`DriveSummary`.
    """

    poses: np.ndarray
    images: np.ndarray
    plans: np.ndarray
    ttc: np.ndarray
    events: np.ndarray
    summary: DriveSummary
    extra: dict = field(default_factory=dict)

    @property
    def ttc_mean(self) -> np.ndarray:
        """(T,) mean time to collision of the chosen plan."""
        return self.ttc.mean(1)

    @property
    def ttc_std(self) -> np.ndarray:
        """(T,) its standard deviation over the S samples."""
        return self.ttc.std(1)


def risk_averse_drive(
    world: Any,
    vae: Any,
    fam: Any,
    *,
    env: str = "",
    encoder: str = "amortized",
    steps: int = 200,
    candidates: int = 8,
    beta: float = 1.0,
    threshold: float = 2.0,
    samples: int = 16,
    seed: int = 0,
    ttc: str = "expected",
    progress: bool = False,
) -> ClosedLoopDrive:
    """Drive ``steps`` decisions with the risk-averse planner (module docstring).

    The order of the draws of ``np.random.default_rng(seed)`` is fixed (start pose, then per
    decision the candidates, and a fresh pose after an intervention or a crash), and the
    predictive of decision t is seeded with ``seed + t``, so a seed gives one drive; with and
    without the VAE the drives start alike and part where their decisions first differ.

    Args:
        world: The :class:`~ppl_ood.sim.world.World`.
        vae: The VAE (``None`` with ``encoder="none"``).
        fam: The trained family.
        env: The environment's name (for the summary).
        encoder: ``amortized`` (with the VAE) or ``none`` (the predictor reads x*), or any
            registered encoder posterior.
        steps: Decisions (>= 1).
        candidates: Plans per decision (>= 1).
        beta: The rule's risk aversion (>= 0).
        threshold: Seconds: the car asks for help when mean - beta * std is below it.
        samples: S samples of the posterior predictive per plan.
        seed: The drive's seed.
        ttc: The time-to-collision method.
        progress: Show a tqdm bar.

    Returns:
        The :class:`ClosedLoopDrive`.
    """
    for name, value, low in (("steps", steps, 1), ("candidates", candidates, 1),
                             ("samples", samples, 2)):  # fmt: skip
        if int(value) != value or value < low:
            raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    if not beta >= 0 or not np.isfinite(beta):
        raise ValueError(f"beta: expected a finite number >= 0, got {beta!r}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    poses = np.zeros((steps, 3))
    images = np.zeros((steps, 36, 64, 3), dtype=np.uint8)
    plans = np.zeros((steps, HORIZON), dtype=np.float32)
    ttc_samples = np.zeros((steps, samples), dtype=np.float32)
    events = np.zeros(steps, dtype=np.int8)
    distance = 0.0
    torch.manual_seed(seed)
    with torch.no_grad():
        draws = fam.sample_weight_draws(samples)  # one set of weight draws for the drive
    pose = world.sample_free_pose(rng)
    for t in tqdm(range(steps), desc=f"drive {env} ({encoder})", disable=not progress):
        pose = np.asarray(pose).astype(np.float32).astype(np.float64)
        img = world.render(pose)  # (36, 64, 3)
        cands = candidate_plans(rng, candidates)  # (C, 16)
        x = images_from_uint8(img[None]).expand(candidates, -1, -1, -1)  # (C, 3, 36, 64)
        res = posterior_predictive(
            vae, fam, x, torch.as_tensor(cands), encoder=encoder, num_samples=samples,
            ttc=ttc, seed=seed + t, weight_draws=draws,
        )  # fmt: skip
        best = int(torch.argmin(res.mean_probs[:, -1]))  # lowest P(collision within 16 steps)
        mu, sd = float(res.ttc_mean[best]), float(res.ttc_std[best])
        poses[t], images[t], plans[t] = pose, img, cands[best]
        ttc_samples[t] = res.ttc[:, best].numpy()
        if mu - beta * sd < threshold:
            events[t] = INTERVENE  # stop, ask for help; a person moves the car
            pose = world.sample_free_pose(rng)
            continue
        roll = world.rollout(pose, cands[best])
        if roll.crash_step == 0:
            events[t] = CRASH
            pose = world.sample_free_pose(rng)
            continue
        distance += float(np.hypot(*(roll.poses[1, :2] - roll.poses[0, :2])))
        pose = roll.poses[1]
    crashes, interventions = int((events == CRASH).sum()), int((events == INTERVENE).sum())
    per = 100.0 / distance if distance > 0 else float("nan")
    summary = DriveSummary(
        env=env, encoder=encoder, family=getattr(fam, "family_name", type(fam).__name__),
        decisions=steps, crashes=crashes, interventions=interventions, distance_m=distance,
        crashes_per_100m=crashes * per, interventions_per_100m=interventions * per,
        beta=float(beta), threshold_s=float(threshold), candidates=candidates, samples=samples,
        seed=seed, seconds=time.perf_counter() - t0,
    )  # fmt: skip
    return ClosedLoopDrive(poses, images, plans, ttc_samples, events, summary)
