"""M3: standard global-best particle swarm optimisation (paper eq. 14–18)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import Problem, Progress, Result, StopRule
from optimizers.registry import register
from optimizers.scale import COVARIANCE, FIXED, Frame, check_start_scale


def initial_swarm(problem: Problem, center: torch.Tensor, size: int, radius: torch.Tensor,
                  generator: torch.Generator) -> torch.Tensor:
    """Paper eq. 14: ``x = center + radius·(2·rand − 1)``, projected onto the bounds.

    ``center, radius: (p,)`` → ``(size, p)``, one uniform draw per particle and dimension.
    """
    u = torch.rand(size, problem.p, generator=generator, dtype=center.dtype)  # (S, p)
    return problem.clip(center + radius * (2.0 * u - 1.0))


def velocity_update(x: torch.Tensor, velocity: torch.Tensor, personal_best: torch.Tensor,
                    global_best: torch.Tensor, inertia: float, cognitive: float, social: float,
                    max_speed: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Paper eq. 18, first line, clamped to ``±max_speed``.

    ``x, velocity, personal_best: (S, p)``, ``global_best, max_speed: (p,)`` → ``(S, p)``;
    ``r1, r2 ~ U(0, 1)`` drawn per particle and dimension.
    """
    r1 = torch.rand(x.shape, generator=generator, dtype=x.dtype)  # (S, p)
    r2 = torch.rand(x.shape, generator=generator, dtype=x.dtype)  # (S, p)
    v = inertia * velocity + cognitive * r1 * (personal_best - x) + social * r2 * (global_best - x)  # (S, p)
    return torch.clamp(v, -max_speed, max_speed)


def update_personal_best(x: torch.Tensor, loss: torch.Tensor, best: torch.Tensor, best_loss: torch.Tensor):
    """Paper eq. 16: a particle's best moves to its position when that is strictly better.

    ``x, best: (S, p)``, ``loss, best_loss: (S,)`` → the new ``(best, best_loss)``.
    """
    better = loss < best_loss  # (S,)
    return torch.where(better[:, None], x, best), torch.where(better, loss, best_loss)


def update_global_best(candidates: torch.Tensor, losses: torch.Tensor, best: torch.Tensor, best_loss: float):
    """Paper eq. 17, elitist: the best of the previous global best and ``candidates: (S, p)``.

    ``losses: (S,)``, ``best: (p,)`` → the new ``(best (p,), best_loss)``.
    """
    i = int(torch.argmin(losses))
    if float(losses[i]) < best_loss:
        return candidates[i].clone(), float(losses[i])
    return best, best_loss


@register("pso", paper_id="M3", capabilities={"stochastic", "anytime"})
@dataclass(frozen=True)
class ParticleSwarm:
    """Standard global-best PSO, paper eq. 14–18 (inertia, cognitive and social terms).

    Settings are the paper's BIPSO values (Table 3: ``ω = 0.8, c1 = 1.2, c2 = 1.5, N = 100``)
    so that M3 and M8 differ only by the interpolation. Interpretations:

    * Initial swarm, eq. 14: ``x = x0 + r·(2·rand − 1)`` with ``r`` = ±``init_radius_mm`` on
      lengths and the anchor and ±``init_radius_deg`` on angles. Eq. 14 writes
      ``(ub − lb)``, but the text under it gives the range as ±1 mm and ±1°, so ``r`` is
      read as that half-width (the full box ``ub − lb`` would scatter the swarm over
      ±10 mm / ±16°, beyond the bounds). Particles are projected onto the bounds. That is
      ``start_scale = "fixed"``, the default. A swarm that refines another method's estimate
      (M9's second stage) takes ``start_scale = "covariance"``: ``r`` is ``covariance_factor``
      times each parameter's conditional standard deviation ``σ̂/||J_j||`` in the
      least-squares fit at ``x0`` (:meth:`optimizers.scale.Frame.axis_steps`; 0 for a
      parameter the data do not see, which then stays put), so that the initial particles
      are as far from ``x0`` as the estimate's own statistical error. The conditional rather
      than the marginal deviation, because eq. 14 draws each dimension independently: the
      marginal ones of correlated parameters scatter the swarm along directions the data
      pin down (tried on the tuning set with the former clamp of 0.05: the stage improved on
      its start in 3 of 20 cases with the marginal deviations, 19 of 20 with the conditional).
      ``covariance_factor = 1`` tuned as ``amlm>bipso:start_scale=covariance`` on the
      synthetic tuning set (:mod:`bench.tuning`, training RMSE, the paper's stop rule) over
      {0.1, 0.3, 1, 3}: 1.0252, 1.0190, **1.0106**, 1.0108 (AMLM alone 1.0302). The linearisation costs one
      counted Jacobian and ``2k + 1`` residual evaluations before eq. 14.
    * The global best starts at ``x0`` itself, then is the best of it and the evaluated
      initial swarm: a swarm started at a good point (the cascade) never returns worse
      than its start, and the best agrees with the recorded trace.
    * Initial velocity zero (eq. 18 needs a ``V_0``; the paper gives none), so the first
      move is the social pull alone (every personal best is the particle itself).
    * Velocity clamp ``±max_speed_share·(ub − lb)`` per dimension; the paper names none.
      Without a clamp ``ω = 0.8, c1 + c2 = 2.7`` lets particles fly across the box.
      ``max_speed_share = 0.01`` (±0.1 mm on lengths and the anchor, ±0.16° on angles under
      the default bounds), tuned on the synthetic tuning set (training RMSE, the paper's stop
      rule) over {0.005, 0.01, 0.02, 0.05, 0.1, 0.2} for M3 and M8 together (one value, so
      that they differ only by the interpolation): M3 1.88, 1.87, 2.02, 2.07, 2.12, 2.20;
      M8 2.73, 2.58, 2.49, 2.85, 2.98, 3.26; the geometric mean of the two 2.27, **2.20**,
      2.24, 2.43, 2.52, 2.68. (The former 0.05 had been chosen on the conformance kit's
      noise-free problem.)
    * ``r1, r2`` are drawn per particle and per dimension.
    * Positions are projected onto the bounds after each move; the velocity is kept.
    * Personal bests replace on strict improvement (eq. 16); the global best is elitist,
      the best point ever evaluated (eq. 17 over personal bests that never worsen).
    * One **iteration** = one velocity/position update of the whole swarm (eq. 18) and its
      evaluation, ONE ``problem.loss`` call on the ``(N, p)`` swarm, then eq. 16–17. The
      evaluation of the initial swarm (eq. 15) comes before the first iteration.
    * Stop rule: applied to the swarm's mean personal-best objective (``StopRule``): the
      global best of a swarm may rest for an iteration, which under the paper's rule
      (``tol = 1e-3`` mm², patience 1) would end the run at once; Table 3 runs its
      swarm for a fixed ``K2`` iterations, and the mean personal best keeps falling
      until the swarm has gathered.
    """

    swarm_size: int = 100
    inertia: float = 0.8
    cognitive: float = 1.2
    social: float = 1.5
    init_radius_mm: float = 1.0
    init_radius_deg: float = 1.0
    max_speed_share: float = 0.01
    start_scale: str = FIXED
    covariance_factor: float = 1.0

    def __post_init__(self) -> None:
        check_start_scale("pso", self.start_scale, self.covariance_factor)
        if self.swarm_size < 1:
            raise ValueError(f"swarm_size must be at least 1, got {self.swarm_size}")
        if self.max_speed_share <= 0:
            raise ValueError(f"max_speed_share must be positive, got {self.max_speed_share}")

    def radius(self, problem: Problem, x: torch.Tensor) -> torch.Tensor:
        """``(p,)`` half-widths of eq. 14's initial spread around ``x: (p,)``."""
        if self.start_scale == COVARIANCE:
            return Frame.covariance(problem, x, self.covariance_factor).axis_steps()
        return problem.by_kind(self.init_radius_mm, self.init_radius_deg)

    def reposition(self, problem: Problem, moved: torch.Tensor, velocity: torch.Tensor):
        """The swarm after the move of eq. 18: ``moved, velocity: (N, p)`` → ``(x (N, p), loss (N,),
        velocity (N, p))``. Plain PSO evaluates the moved swarm; BIPSO rebuilds it here."""
        return moved, problem.loss(moved), velocity

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        start = problem.clip(x0)
        progress = Progress(problem, stop, start)
        radius = self.radius(problem, start)  # (p,)
        max_speed = self.max_speed_share * (problem.upper - problem.lower)  # (p,)
        x = initial_swarm(problem, start, self.swarm_size, radius, generator)  # (N, p)  eq. 14
        loss = problem.loss(x)  # (N,)  eq. 15
        personal_best, personal_loss = x.clone(), loss.clone()
        global_best, global_loss = update_global_best(x, loss, progress.best_x, progress.best_loss)
        progress.start_criterion(float(loss.mean()))
        velocity = torch.zeros_like(x)  # (N, p)
        while True:
            velocity = velocity_update(x, velocity, personal_best, global_best, self.inertia, self.cognitive,
                                       self.social, max_speed, generator)
            x, loss, velocity = self.reposition(problem, problem.clip(x + velocity), velocity)  # eq. 18
            personal_best, personal_loss = update_personal_best(x, loss, personal_best, personal_loss)
            global_best, global_loss = update_global_best(x, loss, global_best, global_loss)
            if progress.record(global_best, global_loss, float(personal_loss.mean())):
                break
        return progress.result()
