"""M8: PSO whose swarm is rebuilt by per-dimension B-spline interpolation (paper eq. 14–31)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.methods.bspline import resample
from optimizers.methods.pso import ParticleSwarm
from optimizers.registry import register
from optimizers.stack import BATCHED, ProblemStack

CHORDS = ("dimension", "particle")


def interpolated_candidates(swarm: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, count: int,
                            degree: int, uniform_share: float, chord: str = "dimension",
                            width: torch.Tensor | None = None) -> torch.Tensor:
    """Paper eq. 19–27 for all dimensions (and swarms) at once: ``swarm: (..., N, p)`` inside the bounds
    ``lower, upper: (..., p)`` → ``(..., count, p)`` inside them.

    Dimension ``j``'s curve passes through the particles' ``j``-th coordinates in swarm
    order (eq. 19); candidate ``m`` takes every curve at the ``m``-th of ``count`` evenly
    spaced parameters. ``chord``: ``"dimension"``, each curve over its own chord lengths
    ``|x(i+1, j) − x(i, j)|``; ``"particle"``, every curve over the Euclidean distances
    between consecutive particles, in coordinates scaled by ``width: (..., p)`` (the search box's,
    :attr:`optimizers.Problem.search_width`; ``None``: the bound ranges). The curves of every
    dimension of every swarm are one batch of :func:`optimizers.methods.bspline.resample`.
    """
    *lead, n, p = swarm.shape
    distances = None
    if chord == "particle":
        scaled = swarm / (upper - lower if width is None else width)[..., None, :]  # (..., N, p)
        steps = (scaled[..., 1:, :] - scaled[..., :-1, :]).norm(dim=-1)  # (..., N-1)
        distances = steps[..., None, :].expand(*lead, p, n - 1).reshape(-1, n - 1)  # (L·p, N-1)
    curves = resample(swarm.transpose(-1, -2).reshape(-1, n), count, degree, uniform_share, distances)  # (L·p, M)
    candidates = curves.reshape(*lead, p, count).transpose(-1, -2)  # (..., M, p)
    return torch.clamp(candidates, lower[..., None, :], upper[..., None, :])


@register("bipso", paper_id="M8", capabilities={"stochastic", "anytime", BATCHED})
@dataclass(frozen=True)
class BSplinePSO(ParticleSwarm):
    """B-spline interpolated PSO (BIPSO), paper eq. 14–31 and Table 3 lines 13–30.

    Per iteration: the PSO move of eq. 18 (as in ``pso``), then for every dimension ``j``
    the ``N`` particle coordinates are the data points ``Pt_j`` (eq. 19) of an interpolating
    B-spline over chord-length parameters (eq. 20–22, per dimension), solved from
    ``A C = Pt`` (eq. 26); the curves are sampled at ``M`` evenly spaced parameters
    (eq. 27), the ``M`` candidates evaluated together (eq. 28), and the best ``N`` become
    the swarm (eq. 29–30). Batched over the ``p`` dimensions (``optimizers.methods.bspline``:
    a ``(p, N, N)`` Cox–de Boor basis and one batched solve). Shared with ``pso``: the
    settings ``ω = 0.8, c1 = 1.2, c2 = 1.5, N = 100`` and eq. 14 start (±1 mm, ±1° around
    ``x0``; the cascade M9 starts it at the AMLM result, with a spread from that result's
    covariance, ``start_scale = "covariance"``), zero initial velocity, the
    ``±0.01·(ub − lb)`` velocity clamp, projection onto the bounds, the global best
    starting at ``x0`` and the stop rule on the mean personal best — see
    :class:`optimizers.methods.pso.ParticleSwarm`. Interpretations:

    * **Degree** ``degree = 3`` (cubic). Table 3 line 23 writes ``N_{b,0}``, degree 0, but
      a degree-0 B-spline is piecewise constant: it is not the smooth curve the text
      describes ("continuity in the search space"), and sampled at ``M`` parameters it only
      copies particle coordinates, never a value between them. The ``0`` is read as the
      degree symbol ``o`` of eq. 24–25; cubic is the usual choice.
      Only odd degrees are offered (the not-a-knot knot vector).
    * **Knot vector**: scipy's not-a-knot over the chord parameters (``make_interp_spline``'s
      default), which makes the curve pass through every particle coordinate (eq. 23).
    * **Chord lengths** (eq. 20: ``d_j = ||x(i+1, j) − x(i, j)||``, a "Euclidean distance"
      indexed by the dimension ``j``): ``chord = "dimension"`` (default) reads it per
      dimension, so each coordinate's curve has its own parameters and a candidate mixes
      coordinates that sit near different particles; ``chord = "particle"`` reads it as
      the distance between whole consecutive particles (coordinates scaled by the bound
      ranges, so mm and radians weigh alike), one parameterisation for every dimension,
      so the candidates lie on one curve through the swarm. Both are offered to compare.
    * **Degenerate chords**: equal consecutive coordinates (particles stuck on a bound, a
      collapsed dimension) give zero chord steps and a singular ``A``. Every parameter
      step is ``(1 − s)·chord share + s/(N − 1)`` with ``s = uniform_share = 0.01``, so the
      parameters are strictly increasing; a dimension whose coordinates are all equal
      gets uniform parameters and a constant curve.
    * **Evaluation points**: ``t_m`` evenly spaced over the whole knot range ``[0, 1]``, ends
      included (so the first and last particles' coordinates are sampled exactly).
    * The interpolated points are projected onto the bounds (cubic curves overshoot).
    * **Mapping of the kept swarm** (eq. 30 replaces the positions; the paper says nothing
      of velocities and personal bests): slot ``i`` takes the ``i``-th best candidate as its
      position and keeps its personal best, which eq. 16 then updates with that evaluated
      position. The velocity of every slot is reset to zero: a candidate is a new point
      (dimension ``j`` of it comes from curve ``j`` near whichever particles lie at that
      parameter), so the momentum of the particle that held slot ``i`` before the sort
      does not belong to it. Kept slot-wise instead (``keep_velocity=True``), the
      mismatched velocities act as noise that ``ω`` keeps alive, the swarm drifts at the
      velocity clamp and finds less on the synthetic tuning set (``docs/methods/bipso.md``;
      ``tests/test_bipso.py`` checks it). With zero velocities ``ω`` has no effect in the
      default mode.
    * The PSO-moved positions of eq. 18 are not evaluated themselves (as in Table 3, which
      evaluates only the interpolated points).
    * ``interpolated_points ≥ swarm_size`` is required (eq. 30 keeps the best ``N`` of ``M``).
    * **Global best elitist**: the best point ever evaluated (the start, the initial swarm,
      every interpolated candidate), not eq. 31's best of the current iteration alone,
      which could get worse; eq. 31's point is offered to it each iteration.
    * One **iteration** = one PSO move, one interpolation and ONE ``loss`` call on the
      ``(M, p)`` candidates (on the ``(K, M, p)`` candidates of a stack of problems). The initial swarm's
      evaluation (Table 3 line 15) comes before.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): as for :class:`~optimizers.methods.pso.ParticleSwarm`: the
      bests and the candidates kept by eq. 30 are by the mean robust cost.
    """

    interpolated_points: int = 100
    degree: int = 3
    uniform_share: float = 0.01
    keep_velocity: bool = False
    chord: str = "dimension"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.degree < 1 or self.degree % 2 == 0:
            raise ValueError(f"degree must be odd (not-a-knot knot vector), got {self.degree}")
        if self.swarm_size <= self.degree:
            raise ValueError(f"a degree-{self.degree} spline needs more than {self.degree} particles, "
                             f"got swarm_size={self.swarm_size}")
        if self.interpolated_points < self.swarm_size:
            raise ValueError(f"interpolated_points ({self.interpolated_points}) must be at least swarm_size "
                             f"({self.swarm_size}): eq. 30 keeps the best N of the M interpolated points")
        if not 0.0 < self.uniform_share <= 1.0:
            raise ValueError(f"uniform_share must be in (0, 1], got {self.uniform_share}")
        if self.chord not in CHORDS:
            raise ValueError(f"chord must be one of {', '.join(CHORDS)}, got {self.chord!r}")

    def reposition(self, stack: ProblemStack, moved: torch.Tensor, velocity: torch.Tensor, active: list[bool]):
        """Eq. 19–31: each moved swarm ``(K, N, p)`` is interpolated into ``M`` candidates, the best
        ``N`` of each are kept (``x (K, N, p), loss (K, N)``) and, by default, the velocities reset."""
        candidates = interpolated_candidates(moved, stack.lower, stack.upper, self.interpolated_points, self.degree,
                                             self.uniform_share, self.chord, width=stack.search_width)  # (K, M, p)
        candidate_loss = stack.loss(candidates, active)  # (K, M)  eq. 28
        kept = torch.argsort(candidate_loss, dim=-1, stable=True)[..., : self.swarm_size]  # (K, N)  eq. 29
        velocity = velocity if self.keep_velocity else torch.zeros_like(velocity)
        kept_points = candidates.gather(-2, kept[..., None].expand(*kept.shape, candidates.shape[-1]))  # (K, N, p)
        return kept_points, candidate_loss.gather(-1, kept), velocity  # eq. 30; eq. 31 in the global best
