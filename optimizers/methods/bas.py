"""Beetle antennae search, BAS (Jiang & Li 2017): the refinement stage of M6."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import Problem, Result, StopRule
from optimizers.progress import Progress
from optimizers.registry import register
from optimizers.scale import COVARIANCE, FIXED, Frame, check_start_scale


@register("bas", capabilities={"stochastic", "anytime"})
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
      then the BAS rule picks the move; ``sign = 0`` (equal antennae) leaves the beetle in place.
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
        x = problem.clip(x0)
        progress = Progress(problem, stop, x)
        loss = best_loss = progress.best_loss
        best_x = x
        frame = self.frame(problem, x)
        n = self.directions
        delta = 1.0
        while True:
            b = torch.randn(n, frame.k, generator=generator, dtype=x.dtype)
            b = b / b.norm(dim=1, keepdim=True)  # (n, k) unit directions in the frame's coordinates
            move = delta * b @ frame.basis.T  # (n, p)
            antenna = self.antenna_ratio * move  # (n, p)
            points = problem.clip(torch.cat([x + antenna, x - antenna, x - move, x + move]))  # (4n, p)
            losses = problem.loss(points)  # (4n,)
            right, left, minus, plus = losses.reshape(4, n)  # (n,) each
            go_minus = (right > left)[:, None]  # (n, 1): the right antenna smells worse, go along −b
            go_plus = (right < left)[:, None]  # (n, 1)
            moved = torch.where(go_minus, points[2 * n : 3 * n], torch.where(go_plus, points[3 * n :], x))  # (n, p)
            moved_loss = torch.where(go_minus[:, 0], minus, torch.where(go_plus[:, 0], plus, loss))  # (n,)
            choice = int(moved_loss.argmin())
            x, loss = moved[choice], float(moved_loss[choice])
            lowest = int(losses.argmin())
            if float(losses[lowest]) < best_loss:
                best_x, best_loss = points[lowest], float(losses[lowest])
            delta *= self.decay
            if progress.record(best_x, best_loss):
                break
        return progress.result()
