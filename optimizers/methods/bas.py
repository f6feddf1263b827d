"""Beetle antennae search, BAS (Jiang & Li 2017): the refinement stage of M6."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.methods.pso import kept_where, update_global_best
from optimizers.problem import Problem, Result, StopRule
from optimizers.progress import Progress
from optimizers.registry import register
from optimizers.scale import COVARIANCE, FIXED, Frame, check_start_scale
from optimizers.stack import BATCHED, ProblemStack, own_normal_draws, pad


@register("bas", capabilities={"stochastic", "anytime", BATCHED})
@dataclass(frozen=True)
class BeetleAntennaeSearch:
    """Beetle antennae search of Jiang & Li (2017), elitist, optionally several directions at once.

    The beetle at ``x`` draws a random unit direction ``b``, smells with its antennae at
    ``x ± d·b`` and moves ``x ← x − δ·b·sign(f(x + d·b) − f(x − d·b))``, towards the better
    antenna; then ``δ ← decay·δ`` and ``d = antenna_ratio·δ`` (DESIGN.md: 0.95 and 1/5).
    Interpretations (the M6 paper is not at hand):

    * Scaled coordinates: ``b`` is a unit vector (Gaussian draw, normalised) in the
      coordinates ``u`` of a :class:`~optimizers.scale.Frame`, ``x = x0 + basis @ u``; δ and
      d are lengths in ``u`` and δ starts at 1. ``start_scale``:

      - ``"fixed"`` (stand-alone, the default): one coordinate per parameter, one unit is
        ``step_length`` mm for lengths and the anchor and ``step_angle_deg`` for angles
        (``problem.by_kind``), so the first move has norm 0.5 mm / 0.05° (0.05° at the
        IRB 120's ~500 mm reach moves the flange ~0.4 mm: both kinds weigh alike). Tuned on
        the synthetic tuning set (:mod:`bench.experiment.tuning`, training RMSE, the paper's stop rule)
        over 0.1, 0.3, 0.5, 1, 3 mm (the angle a tenth in degrees): 3.58, 3.47, **3.34**,
        3.55, 3.67.
      - ``"covariance"`` (the second stage of M6): the frame of the least-squares covariance
        at the start (:meth:`~optimizers.scale.Frame.covariance`), one unit of ``u`` being
        ``covariance_factor`` standard deviations of the estimate, correlations included,
        the unobservable directions left out: the beetle probes at the scale of the first
        stage's remaining error. The fixed 0.5 mm / 0.05° probes next to a converged LM
        solution were all uphill, and M6 returned LM's parameters bit for bit in 10 of 10
        synthetic cases. ``covariance_factor = 0.3`` tuned as ``lm>bas:start_scale=covariance``
        (training RMSE) over {0.1, 0.3, 1, 3}: 0.95284, **0.95179**, 0.95181, 0.95191 (LM
        alone 0.95327: next to a converged LM solution little is left to find). The
        linearisation costs one counted Jacobian and ``2k + 1`` residual evaluations.
    * Batched: both antennae and both possible moves ``x ∓ δ·b`` are evaluated in one
      ``problem.loss`` call (4 rows per direction; the sequential form needs 3 in two calls),
      then the BAS rule picks the move; ``sign = 0`` (equal antennae) leaves the beetle in place. On a stack of
      problems (:meth:`minimize_stack`) the beetles of all problems probe in one ``loss`` call on
      ``(K, 4·directions, p)``; each draws its directions from its own generator as it would alone, so that its
      run is the run alone to rounding, and stops under its own rule.
    * ``directions = 1`` (the default) is the plain BAS. With ``directions = k > 1`` the beetle
      draws ``k`` directions per iteration, applies the BAS rule to each in the same batch
      and takes the move with the lowest objective (a multi-direction "improved" BAS).
    * Elitist: the beetle follows the BAS rule even uphill, but the result is the best
      point ever evaluated (antennae and moves included); every point is projected onto the
      box first.
    * One **iteration** = one antennae probe and move (``4·directions`` evaluations).
    * Robust loss (``--loss``, :mod:`optimizers.robust`): the antennae compare the mean robust cost; nothing else
      changes.
    """

    step_length: float = 0.5
    step_angle_deg: float = 0.05
    decay: float = 0.95
    antenna_ratio: float = 0.2
    directions: int = 1
    start_scale: str = FIXED
    covariance_factor: float = 0.3

    def __post_init__(self) -> None:
        if not (self.step_length > 0 and self.step_angle_deg > 0):
            raise ValueError(f"bas: initial steps must be > 0, got {self.step_length} mm, {self.step_angle_deg}°")
        if not (0 < self.decay <= 1 and self.antenna_ratio > 0 and self.directions >= 1):
            raise ValueError(
                f"bas: need 0 < decay ≤ 1, antenna_ratio > 0, directions ≥ 1; got decay={self.decay}, "
                f"antenna_ratio={self.antenna_ratio}, directions={self.directions}"
            )
        check_start_scale("bas", self.start_scale, self.covariance_factor)

    def frame(self, problem: Problem, x: torch.Tensor) -> Frame:
        """The search coordinates at the start ``x: (p,)``: per-kind steps or the local covariance."""
        if self.start_scale == COVARIANCE:
            return Frame.covariance(problem, x, self.covariance_factor)
        return Frame.diagonal(x, problem.by_kind(self.step_length, self.step_angle_deg))

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """The beetle on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """One beetle per problem of ``stack``, ``x0: (K, p)``: the ``K`` beetles probe together (one ``loss`` call
        on ``(K, 4·directions, p)`` per iteration), each in its own frame (measured per problem at its start, the
        bases stacked ``(K, p, k)``, zero past a frame's own ``k``), drawing from its own generator
        (:func:`optimizers.stack.own_normal_draws`) and stopped by its own :class:`Progress`, frozen from then on."""
        x = stack.clip(x0)  # (K, p)
        progress = [Progress(problem, stop, x[k]) for k, problem in enumerate(stack.problems)]  # counts the start
        frames = [self.frame(problem, x[k]) for k, problem in enumerate(stack.problems)]
        shapes = [(self.directions, frame.k) for frame in frames]
        widest = max(frame.k for frame in frames)
        basis = torch.stack([pad(frame.basis, (stack.p, widest)) for frame in frames])  # (K, p, k)
        loss = best_loss = x.new_tensor([own.best_loss for own in progress])  # (K,)
        best_x = x
        delta = 1.0
        active = [True] * stack.size
        while any(active):
            on = torch.tensor(active, device=x.device)
            b = own_normal_draws(generators, shapes, active, x)  # (K, n, k)
            norm = b.norm(dim=-1, keepdim=True)  # (K, n, 1); 0 for the stopped problems
            b = b / torch.where(norm > 0, norm, 1.0)  # unit directions in each frame's coordinates
            moved, moved_loss, points, losses = self.probe(stack, x, loss, (delta * b) @ basis.mT, active)
            x, loss = kept_where(on, moved, x), kept_where(on, moved_loss, loss)
            lowest, lowest_loss = update_global_best(points, losses, best_x, best_loss)  # elitist
            best_x, best_loss = kept_where(on, lowest, best_x), kept_where(on, lowest_loss, best_loss)
            delta *= self.decay
            bests = best_loss.tolist()
            for k, own in enumerate(progress):
                if active[k] and own.record(best_x[k], bests[k]):
                    active[k] = False
        return [own.result() for own in progress]

    def probe(self, stack: ProblemStack, x: torch.Tensor, loss: torch.Tensor, move: torch.Tensor,
              active: list[bool]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One antennae probe of every beetle at ``x: (K, p)`` (its objective ``loss: (K,)``) along the moves
        ``move: (K, n, p)``: the antennae ``x ± antenna_ratio·move`` and the moves ``x ∓ move`` of all are one
        ``loss`` call on ``(K, 4n, p)``. Returns where the BAS rule takes each beetle and its objective
        (``(K, p)``, ``(K,)``: the best of its ``n`` moves), and the points evaluated with their objectives
        (``(K, 4n, p)``, ``(K, 4n)``)."""
        n = move.shape[1]
        here = x[:, None]  # (K, 1, p)
        antenna = self.antenna_ratio * move  # (K, n, p)
        points = stack.clip(torch.cat([here + antenna, here - antenna, here - move, here + move], dim=1))  # (K, 4n, p)
        losses = stack.loss(points, active)  # (K, 4n)
        right, left, minus, plus = losses.reshape(-1, 4, n).unbind(dim=1)  # (K, n) each
        go_minus, go_plus = right > left, right < left  # (K, n): the right antenna smells worse, go along −b
        moved = torch.where(go_minus[..., None], points[:, 2 * n : 3 * n],
                            torch.where(go_plus[..., None], points[:, 3 * n :], here))  # (K, n, p)
        moved_loss = torch.where(go_minus, minus, torch.where(go_plus, plus, loss[:, None]))  # (K, n)
        choice = moved_loss.argmin(dim=-1, keepdim=True)  # (K, 1)
        beetle = moved.gather(1, choice[..., None].expand(-1, 1, x.shape[-1]))[:, 0]  # (K, p)
        return beetle, moved_loss.gather(1, choice)[:, 0], points, losses
