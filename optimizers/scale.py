"""Search scales taken from the point a stage starts at: the local least-squares covariance.

A cascade hands its second stage a point only (:class:`~optimizers.cascade.Cascade`), so a
second stage that is to search at the scale of the first stage's remaining error must
measure that scale itself, at its start ``x0``. The linearisation there gives the usual
least-squares covariance of the parameters (e.g. Seber & Wild, *Nonlinear Regression*, 1989, §2.1)::

    Σ = σ̂² (JᵀJ)⁺,   σ̂² = ||r||² / (m − rank J)

with ``J: (m, p)`` the Jacobian and ``r: (m,)`` the residuals at ``x0`` (one counted
:meth:`Problem.linearize` call). The pseudo-inverse, because cable data leave directions
unobservable (``δα6`` has a zero column; at the nominal parameters six of the 27 directions
do not change the cable lengths at all): they get zero variance, so a stage that searches
with ``Σ`` leaves them where the first stage put them. The rank is decided on the Jacobian
with unit column norms, so that the units (mm, radians) do not decide it. A parameter that
the box holds (on a bound, the descent direction pointing out of the box) is not part of the
estimate's uncertainty: its column is left out, as for an active constraint.

A :class:`Frame` is a stage's search coordinates ``u: (k,)`` with ``x = origin + basis @ u``:
either per-parameter constants (:meth:`Frame.diagonal`, the stand-alone methods' fixed
scales) or ``basis = Σ^{1/2}`` (:meth:`Frame.covariance`), in which one unit of ``u`` is one
standard deviation of the least-squares estimate, correlations included.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import Problem

FIXED, COVARIANCE = "fixed", "covariance"
START_SCALES = (FIXED, COVARIANCE)


def check_start_scale(method: str, start_scale: str, factor: float) -> None:
    """Raises ``ValueError`` unless ``start_scale`` is one of :data:`START_SCALES` and ``factor > 0``."""
    if start_scale not in START_SCALES:
        raise ValueError(f"{method}: start_scale must be one of {', '.join(START_SCALES)}, got {start_scale!r}")
    if not factor > 0:
        raise ValueError(f"{method}: covariance_factor must be > 0, got {factor}")


@dataclass(frozen=True)
class Frame:
    """Search coordinates: ``x = origin + basis @ u``.

    ``origin: (p,)``, ``basis: (p, k)``, ``inverse: (k, p)`` a left inverse of the basis
    (``inverse @ basis = I`` when no row of the basis is zero), which maps a point off the
    frame's span (a projected one) to the coordinates of a point near it.
    """

    origin: torch.Tensor
    basis: torch.Tensor
    inverse: torch.Tensor

    @property
    def k(self) -> int:
        return self.basis.shape[1]

    def to_x(self, u: torch.Tensor) -> torch.Tensor:
        """``u: (..., k)`` → ``(..., p)``."""
        return self.origin + u @ self.basis.T

    def to_u(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (..., p)`` → ``(..., k)``."""
        return (x - self.origin) @ self.inverse.T

    @classmethod
    def diagonal(cls, origin: torch.Tensor, scale: torch.Tensor) -> Frame:
        """One coordinate per parameter, ``scale: (p,) > 0`` of them per unit."""
        return cls(origin, torch.diag(scale), torch.diag(1.0 / scale))

    def axis_steps(self) -> torch.Tensor:
        """``(p,)``: the move along each parameter alone, the others held, that is one unit of ``u``
        in the frame's metric (``1 / ||inverse[:, j]||``; 0 for a parameter the frame leaves alone).

        For :meth:`covariance` it is the conditional standard deviation ``σ̂ / ||J_j||``, times the
        factor: the per-parameter spread whose independent draws raise ``||r||²`` as much, on
        average, as draws from ``Σ`` (``Σ_j s_j² (JᵀJ)_jj = p σ̂²``), where the marginal
        ``sqrt(Σ_jj)`` would raise it by the condition number of the correlations."""
        norms = self.inverse.norm(dim=0)  # (p,)
        return torch.where(norms > 0, 1.0 / torch.where(norms > 0, norms, 1.0), 0.0)

    @classmethod
    def covariance(cls, problem: Problem, x: torch.Tensor, factor: float = 1.0) -> Frame:
        """``basis = factor · Σ^{1/2}`` at ``x: (p,)`` (module docstring), ``k = rank J`` coordinates,
        one per identifiable direction, then checked against the objective along each direction.

        * Capped at the box: a direction whose move of ``factor`` standard deviations takes a
          parameter farther than half the width of its search box (its bounds but on a tracker's
          frame and tool, :attr:`Problem.search_width`; a poorly identified direction
          can cross the whole box) is shortened until it does not. Shortening a direction as a
          whole keeps it one the data hardly see; shortening parameters one by one would not.
        * Checked: the linear model predicts the loss at ``x ± basis_i`` to rise by
          ``||J basis_i||² / m`` on average; where the actual rise (a second difference, one
          batched :meth:`Problem.loss` call on the ``2k`` points) is larger, the model is
          nonlinear at that scale (the poorly identified directions: angles moved by degrees)
          and the direction is shortened by ``sqrt(predicted / actual)``.

        Costs one linearisation and ``2k`` loss evaluations, counted. A zero residual gives a
        zero basis (nothing left to search for), and so does a Jacobian that is zero once the
        held parameters are left out (then ``k = 1``).
        """
        r, jac = (t[0] for t in problem.linearize(x[None]))  # (m,), (m, p)
        gradient = jac.T @ r  # (p,)  half the gradient of ||r||²
        held = ((x <= problem.lower) & (gradient > 0)) | ((x >= problem.upper) & (gradient < 0))  # (p,)
        jac = torch.where(held, 0.0, jac)  # (m, p): a parameter the box holds is not searched
        norms = jac.norm(dim=0)  # (p,)
        unit = torch.where(norms > 0, 1.0 / torch.where(norms > 0, norms, 1.0), 0.0)  # (p,)
        _, singular, vh = torch.linalg.svd(jac * unit, full_matrices=False)  # (q,), (q, p)
        kept = singular > max(jac.shape) * torch.finfo(jac.dtype).eps * float(singular.max())  # (q,)
        if not bool(kept.any()):
            return cls(x, torch.zeros_like(jac[:1]).T, torch.zeros_like(jac[:1]))
        singular, directions = singular[kept], vh[kept]  # (k,), (k, p) orthonormal rows
        sigma = (float(r.square().sum()) / max(jac.shape[0] - len(singular), 1)) ** 0.5  # σ̂
        root = unit[:, None] * directions.T / singular  # (p, k): (JᵀJ)⁺ = root rootᵀ
        move = factor * sigma * root.abs()  # (p, k)
        half_width = (problem.search_width / 2)[:, None].expand_as(move)  # (p, k)  the search box's
        room = torch.where(move > half_width, half_width / torch.where(move > 0, move, 1.0), 1.0)  # (p, k)
        length = factor * sigma * room.min(dim=0).values  # (k,)
        ends = problem.clip(torch.cat([x + (root * length).T, x - (root * length).T]))  # (2k, p)
        actual = problem.loss(ends).reshape(2, -1).mean(dim=0) - r.square().mean()  # (k,)
        predicted = (jac @ (root * length)).square().mean(dim=0)  # (k,)
        length = length * torch.where(actual > predicted, (predicted / torch.where(actual > 0, actual, 1.0)).sqrt(),
                                      1.0)  # (k,)
        inverse_length = torch.where(length > 0, 1.0 / torch.where(length > 0, length, 1.0), 0.0)  # (k,)
        return cls(x, root * length, (inverse_length * singular)[:, None] * directions * norms)
