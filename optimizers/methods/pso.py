"""M3: standard global-best particle swarm optimisation (paper eq. 14–18)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import Problem, Result, StopRule
from optimizers.progress import Progress
from optimizers.registry import register
from optimizers.scale import COVARIANCE, FIXED, Frame, check_start_scale
from optimizers.stack import BATCHED, ProblemStack, own_draws


def initial_swarm(problem: Problem, center: torch.Tensor, size: int, radius: torch.Tensor,
                  generator: torch.Generator) -> torch.Tensor:
    """Paper eq. 14: ``x = center + radius·(2·rand − 1)``, projected onto the bounds.

    ``center, radius: (p,)`` → ``(size, p)``, one uniform draw per particle and dimension.
    """
    u = torch.rand(size, problem.p, generator=generator, dtype=center.dtype, device=center.device)  # (S, p)
    return problem.clip(center + radius * (2.0 * u - 1.0))


def velocity_update(x: torch.Tensor, velocity: torch.Tensor, personal_best: torch.Tensor,
                    global_best: torch.Tensor, inertia: float, cognitive: float, social: float,
                    max_speed: torch.Tensor, r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
    """Paper eq. 18, first line, clamped to ``±max_speed``.

    ``x, velocity, personal_best, r1, r2: (..., S, p)``, ``global_best, max_speed: (..., 1, p)`` or ``(p,)`` →
    ``(..., S, p)``; ``r1, r2 ~ U(0, 1)`` are drawn per particle and dimension by the caller.
    """
    v = inertia * velocity + cognitive * r1 * (personal_best - x) + social * r2 * (global_best - x)  # (..., S, p)
    return torch.clamp(v, -max_speed, max_speed)


def update_personal_best(x: torch.Tensor, loss: torch.Tensor, best: torch.Tensor, best_loss: torch.Tensor):
    """Paper eq. 16: a particle's best moves to its position when that is strictly better.

    ``x, best: (..., S, p)``, ``loss, best_loss: (..., S)`` → the new ``(best, best_loss)``.
    """
    better = loss < best_loss  # (..., S)
    return torch.where(better[..., None], x, best), torch.where(better, loss, best_loss)


def update_global_best(candidates: torch.Tensor, losses: torch.Tensor, best: torch.Tensor,
                       best_loss: torch.Tensor):
    """Paper eq. 17, elitist: the best of the previous global best and ``candidates: (..., S, p)``.

    ``losses: (..., S)``, ``best: (..., p)``, ``best_loss: (...)`` → the new ``(best (..., p), best_loss (...))``;
    the first of equal candidates, and the previous best unless a candidate is strictly better.
    """
    index = losses.argmin(dim=-1, keepdim=True)  # (..., 1)
    loss = losses.gather(-1, index)[..., 0]  # (...)
    point = candidates.gather(-2, index[..., None].expand(*index.shape, candidates.shape[-1]))[..., 0, :]  # (..., p)
    better = loss < best_loss  # (...)
    return torch.where(better[..., None], point, best), torch.where(better, loss, best_loss)


def kept_where(active: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """``new`` for the active problems, ``old`` for the stopped ones: ``active: (K,)`` bool, ``new, old: (K, ...)``
    (a stopped problem's swarm is frozen as it stood when its rule stopped it)."""
    return torch.where(active.reshape(-1, *([1] * (new.ndim - 1))), new, old)


@register("pso", paper_id="M3", capabilities={"stochastic", "anytime", BATCHED})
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
      pin down (``docs/methods/pso.md``). ``covariance_factor = 1``, tuned as
      ``amlm>bipso:start_scale=covariance`` on the synthetic tuning set (:mod:`bench.experiment.tuning`;
      ``docs/methods/pso.md``). The linearisation costs one counted Jacobian and ``2k + 1`` residual evaluations
      before eq. 14.
    * The global best starts at ``x0`` itself, then is the best of it and the evaluated
      initial swarm: a swarm started at a good point (the cascade) never returns worse
      than its start, and the best agrees with the recorded trace.
    * Initial velocity zero (eq. 18 needs a ``V_0``; the paper gives none), so the first
      move is the social pull alone (every personal best is the particle itself).
    * Velocity clamp ``±max_speed_share·(ub − lb)`` per dimension, ``ub − lb`` the width of the search box
      (:attr:`optimizers.Problem.search_width`: the box but on a tracker's frame and tool, whose ±200 mm, ±180°
      bounds would let the swarm fly 40 times faster there); the paper names none.
      Without a clamp ``ω = 0.8, c1 + c2 = 2.7`` lets particles fly across the box.
      ``max_speed_share = 0.01`` (±0.1 mm on lengths and the anchor, ±0.16° on angles under
      the default bounds), tuned on the synthetic tuning set for M3 and M8 together (one value, so that they
      differ only by the interpolation; ``docs/methods/pso.md``).
    * ``r1, r2`` are drawn per particle and per dimension.
    * Positions are projected onto the bounds after each move; the velocity is kept.
    * Personal bests replace on strict improvement (eq. 16); the global best is elitist,
      the best point ever evaluated (eq. 17 over personal bests that never worsen).
    * One **iteration** = one velocity/position update of the whole swarm (eq. 18) and its
      evaluation, ONE ``loss`` call on the ``(N, p)`` swarm (on the ``(K, N, p)`` swarms of a stack of
      problems, :meth:`minimize_stack`), then eq. 16–17. The evaluation of the initial swarm (eq. 15) comes
      before the first iteration.
    * Stop rule: applied to the swarm's mean personal-best objective (``StopRule``): the
      global best of a swarm may rest for an iteration, which under the paper's rule
      (``tol = 1e-3`` mm², patience 1) would end the run at once; Table 3 runs its
      swarm for a fixed ``K2`` iterations, and the mean personal best keeps falling
      until the swarm has gathered.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): personal and global bests, and the stop rule's mean
      personal best, are by the mean robust cost; the moves are unchanged.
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

    def reposition(self, stack: ProblemStack, moved: torch.Tensor, velocity: torch.Tensor, active: list[bool]):
        """The swarms after the move of eq. 18: ``moved, velocity: (K, N, p)`` → ``(x (K, N, p), loss (K, N),
        velocity (K, N, p))``. Plain PSO evaluates the moved swarms; BIPSO rebuilds them here."""
        return moved, stack.loss(moved, active), velocity

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """The swarm on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """One swarm per problem of ``stack``, ``x0: (K, p)``: the ``K`` swarms move and are evaluated together
        (one ``loss`` call on ``(K, N, p)`` per iteration), each drawing from its own generator
        (:func:`optimizers.stack.own_draws`) and stopped by its own :class:`Progress`, frozen from then on."""
        start = stack.clip(x0)  # (K, p)
        progress = [Progress(problem, stop, start[k]) for k, problem in enumerate(stack.problems)]  # counts the start
        start_loss = start.new_tensor([own.best_loss for own in progress])  # (K,)
        radius = [self.radius(problem, start[k]) for k, problem in enumerate(stack.problems)]  # (p,) each
        max_speed = (self.max_speed_share * stack.search_width)[:, None]  # (K, 1, p)
        x = torch.stack([initial_swarm(problem, start[k], self.swarm_size, radius[k], generators[k])
                         for k, problem in enumerate(stack.problems)])  # (K, N, p)  eq. 14
        loss = stack.loss(x)  # (K, N)  eq. 15
        personal_best, personal_loss = x.clone(), loss.clone()
        global_best, global_loss = update_global_best(x, loss, start, start_loss)  # (K, p), (K,)
        for own, criterion in zip(progress, loss.mean(dim=-1).tolist()):
            own.start_criterion(criterion)
        velocity = torch.zeros_like(x)  # (K, N, p)
        active = [True] * stack.size
        while any(active):
            on = torch.tensor(active, device=x.device)
            r1, r2 = (own_draws(generators, tuple(x.shape[1:]), active, x) for _ in range(2))  # (K, N, p)
            moved_velocity = velocity_update(x, velocity, personal_best, global_best[:, None], self.inertia,
                                             self.cognitive, self.social, max_speed, r1, r2)
            moved, moved_loss, moved_velocity = self.reposition(stack, stack.clip(x + moved_velocity),
                                                                moved_velocity, active)  # eq. 18
            x, loss, velocity = (kept_where(on, new, old) for new, old in
                                 ((moved, x), (moved_loss, loss), (moved_velocity, velocity)))
            best, best_loss = update_personal_best(x, loss, personal_best, personal_loss)
            personal_best, personal_loss = kept_where(on, best, personal_best), kept_where(on, best_loss, personal_loss)
            best, best_loss = update_global_best(x, loss, global_best, global_loss)
            global_best, global_loss = kept_where(on, best, global_best), kept_where(on, best_loss, global_loss)
            losses, criteria = global_loss.tolist(), personal_loss.mean(dim=-1).tolist()
            for k, own in enumerate(progress):
                if active[k] and own.record(global_best[k], losses[k], criteria[k]):
                    active[k] = False
        return [own.result() for own in progress]
