"""Robust fits (``--loss``, ``--loss-scale``): a :class:`~optimizers.problem.Problem` whose residuals are robust.

The losses are ``scipy.optimize.least_squares``'s, with its names and its scale convention: for a residual ``r``
(mm) and the scale ``s`` (mm, scipy's ``f_scale``), ``z = (r/s)²`` and the cost of the residual is ``s²·ρ(z)``, with
``ρ(0) = 0`` and ``ρ'(0) = 1`` (so that a residual well inside ``s`` costs ``r²``, as in plain least squares):

* ``linear``: ``ρ(z) = z``, plain least squares;
* ``soft_l1``: ``ρ(z) = 2(√(1+z) − 1)``, a smooth L1: quadratic inside ``s``, linear in ``|r|`` beyond;
* ``huber``: ``ρ(z) = z`` for ``z ≤ 1``, ``2√z − 1`` beyond: the same, with a kink in ``ρ''`` at ``|r| = s``;
* ``cauchy``: ``ρ(z) = ln(1 + z)``: the influence of a residual falls to zero far beyond ``s`` (not convex).

The transform, not a reweighting inside each method. :func:`robust_problem` gives the problem whose residuals are
``r̃ = r·q(z)``, ``q(z) = √(ρ(z)/z)`` (``q(0) = 1``), i.e. ``r̃ = s·sign(r)·√ρ(z)``, so that ``r̃² = s²ρ(z)``: the
problem's mean-square :meth:`~optimizers.problem.Problem.loss` is the mean robust cost (mm², twice scipy's ``cost``
over the number of residuals), and every method (the LM family, the swarms, the filters) minimises the robust
objective through the one interface, unchanged. Its Jacobian is the chain rule's, ``J̃ = diag(g) J`` with
``g = dr̃/dr = ρ'(z)/q(z)``, finite everywhere (``g → 1`` as ``r → 0``), and the same holds for its ``linearize_fn``
and its ``restrict_fn`` (the transform is element-wise, so it commutes with taking rows: the filters' measurement
updates see the robust residual of each measurement).

What that makes of Levenberg–Marquardt: at each linearisation the Gauss–Newton model of ``‖r̃‖²`` has the exact
robust gradient ``J̃ᵀr̃ = Jᵀ diag(ρ') r`` and the normal matrix ``J̃ᵀJ̃ = Jᵀ diag(w) J`` with the weights
``w = ρ'²·z/ρ``, so each step is a reweighted Gauss–Newton step with weights ``w`` recomputed at every linearisation:
iteratively reweighted least squares (Triggs, McLauchlan, Hartley and Fitzgibbon, "Bundle adjustment — a modern
synthesis", 2000, §4.3, the robustified residual ``√ρ``). For the four losses ``ρ' + 2zρ'' ≤ w ≤ ρ'`` and ``w > 0``
(``ρ`` is concave in ``z`` with ``ρ(0) = 0``, so ``zρ' ≤ ρ``; the lower bound checked numerically): the curvature of a
large residual's term lies between the classic IRLS weight ``ρ'`` and Triggs's second-order correction
``ρ' + 2zρ''``, which scipy's trf uses (``scale_for_robust_loss_function``, clipped there where it turns negative,
as for ``cauchy``), and it is never negative, so no clipping is needed. The price: far beyond the scale, where ``ρ``
grows like ``√z`` (``soft_l1``, ``huber``), ``r̃ ∝ √|r|`` is concave and its Gauss–Newton step is up to twice the IRLS
step, which the damping takes back, so a robust LM needs more iterations than a plain one. The stationary points,
hence the minimiser, are those of ``Σ s²ρ(zᵢ)`` whatever the weighting, which is what the tests compare with scipy's.

Element-wise, as scipy is: a tracker's x, y and z of one pose are three residuals, each robustified alone. Shapes
follow the inputs (any leading dimensions: problems, candidates), and so do dtype and device.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import torch

from kinematics.jacobian import batched_jacobian
from optimizers.problem import Problem

Tensor = torch.Tensor

LINEAR, SOFT_L1, HUBER, CAUCHY = "linear", "soft_l1", "huber", "cauchy"
LOSSES = (LINEAR, SOFT_L1, HUBER, CAUCHY)
"""The losses (``--loss``), named as ``scipy.optimize.least_squares`` names them."""


def rho(z: Tensor, loss: str) -> tuple[Tensor, Tensor]:
    """scipy's ``ρ(z)`` and ``ρ'(z)`` of ``loss`` at ``z = (r/s)² ≥ 0`` (any shape)."""
    if loss == LINEAR:
        return z, torch.ones_like(z)
    if loss == SOFT_L1:
        t = torch.sqrt(1 + z)
        return 2 * z / (t + 1), 1 / t  # 2(√(1+z) − 1) without its cancellation near 0
    if loss == HUBER:
        root = torch.sqrt(z)
        inside = z <= 1
        return torch.where(inside, z, 2 * root - 1), torch.where(inside, torch.ones_like(z), 1 / root.clamp_min(1))
    if loss == CAUCHY:
        return torch.log1p(z), 1 / (1 + z)
    raise ValueError(f"loss (--loss) must be one of {', '.join(LOSSES)}, got {loss!r}")


def shrink(z: Tensor, loss: str) -> tuple[Tensor, Tensor]:
    """``q(z) = √(ρ(z)/z)`` (``q(0) = 1``) and ``g(z) = ρ'(z)/q(z)``: ``r̃ = q·r`` and ``dr̃/dr = g``."""
    if loss == LINEAR:
        one = torch.ones_like(z)
        return one, one
    if loss == SOFT_L1:
        t = torch.sqrt(1 + z)
        q = torch.sqrt(2 / (t + 1))
        return q, 1 / (t * q)
    if loss == HUBER:
        root = torch.sqrt(z)
        outside = z > 1
        big = torch.where(outside, root, torch.ones_like(z))  # √z where z > 1, else 1 (no 0/0 below)
        q = torch.where(outside, torch.sqrt((2 * big - 1) / big.square()), torch.ones_like(z))
        return q, torch.where(outside, 1 / (big * q), torch.ones_like(z))
    if loss == CAUCHY:
        positive = z > 0
        safe = torch.where(positive, z, torch.ones_like(z))
        q = torch.where(positive, torch.sqrt(torch.log1p(safe) / safe), torch.ones_like(z))
        return q, 1 / ((1 + z) * q)
    raise ValueError(f"loss (--loss) must be one of {', '.join(LOSSES)}, got {loss!r}")


def robust_cost(r: Tensor, loss: str, scale: float) -> Tensor:
    """The robust cost ``s²ρ((r/s)²)`` of each residual of ``r`` (mm²; any shape); ``sum / 2`` is scipy's
    ``cost``."""
    return scale**2 * rho((r / scale).square(), loss)[0]


def robust_residuals(r: Tensor, loss: str, scale: float) -> Tensor:
    """``r̃ = r·q((r/s)²)``, whose square is the robust cost of each residual (any shape)."""
    if loss == LINEAR:
        return r
    return r * shrink((r / scale).square(), loss)[0]


def robust_linearized(r: Tensor, jac: Tensor, loss: str, scale: float) -> tuple[Tensor, Tensor]:
    """``(r̃, J̃)`` from residuals ``r: (..., m)`` and their Jacobian ``jac: (..., m, p)``: ``J̃ = g[..., None]·J``,
    the chain rule's."""
    if loss == LINEAR:
        return r, jac
    q, g = shrink((r / scale).square(), loss)
    return r * q, g[..., None] * jac


@dataclass(frozen=True)
class RobustLoss:
    """A loss and its scale (``--loss``, ``--loss-scale`` in mm), validated; ``linear`` leaves every problem as it
    is (the scale is then unused)."""

    name: str = LINEAR
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.name not in LOSSES:
            raise ValueError(f"loss (--loss) must be one of {', '.join(LOSSES)}, got {self.name!r}")
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"loss scale (--loss-scale) must be a positive finite number of mm, got {self.scale}")

    @property
    def is_linear(self) -> bool:
        return self.name == LINEAR

    def describe(self) -> dict:
        """As plain data: ``{"loss": name, "loss_scale": mm}`` (the run's protocol, a cache key)."""
        return {"loss": self.name, "loss_scale": self.scale}

    def problem(self, problem: Problem) -> Problem:
        """:func:`robust_problem` of ``problem`` with this loss."""
        return robust_problem(problem, self.name, self.scale)

    def stacked(self, model):
        """A stacked measurement model (:class:`optimizers.stack.StackedModel`, or ``None``) whose residuals are
        robust: the model itself when linear."""
        return model if model is None or self.is_linear else RobustStackedModel(model, self.name, self.scale)


def robust_problem(problem: Problem, loss: str, scale: float) -> Problem:
    """The problem whose residuals are ``problem``'s robust residuals ``r̃`` (module docstring), with the matching
    Jacobian, ``linearize_fn`` and ``restrict_fn``; the same bounds, start, names and counters. ``linear``: the
    problem itself (the identity transform)."""
    RobustLoss(loss, scale)  # validates
    if loss == LINEAR:
        return problem

    def functions(residual_fn: Callable, jacobian_fn: Callable | None, linearize_fn: Callable | None):
        def residuals(x: Tensor) -> Tensor:
            return robust_residuals(residual_fn(x), loss, scale)

        def linearize(x: Tensor) -> tuple[Tensor, Tensor]:
            if linearize_fn is not None:
                r, jac = linearize_fn(x)
            else:
                r = residual_fn(x)
                jac = jacobian_fn(x) if jacobian_fn is not None else batched_jacobian(residual_fn, x)
            return robust_linearized(r, jac, loss, scale)

        def jacobian(x: Tensor) -> Tensor:
            return linearize(x)[1]

        return residuals, jacobian, linearize

    restrict = None
    if problem.restrict_fn is not None:
        parent_restrict = problem.restrict_fn

        def restrict(rows: Tensor):
            return functions(*parent_restrict(rows))

    residual_fn, jacobian_fn, linearize_fn = functions(problem.residual_fn, problem.jacobian_fn, problem.linearize_fn)
    return replace(problem, residual_fn=residual_fn, jacobian_fn=jacobian_fn, linearize_fn=linearize_fn,
                   restrict_fn=restrict)


@dataclass(frozen=True, eq=False)
class RobustStackedModel:
    """A stacked measurement model (:class:`optimizers.stack.StackedModel`) with robust residuals: one kernel call
    for every problem of a stack, then the element-wise transform."""

    model: Any  # a StackedModel: residuals, linearize, rows, problems
    loss: str
    scale: float

    def residuals(self, x: Tensor) -> Tensor:
        return robust_residuals(self.model.residuals(x), self.loss, self.scale)

    def linearize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        r, jac = self.model.linearize(x)
        return robust_linearized(r, jac, self.loss, self.scale)

    def rows(self, index: Tensor) -> RobustStackedModel:
        return replace(self, model=self.model.rows(index))

    def problems(self, index: Tensor) -> RobustStackedModel:
        return replace(self, model=self.model.problems(index))
