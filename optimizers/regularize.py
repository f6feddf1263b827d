"""Tikhonov regularisation toward the nominal (``--regularize λ``): a :class:`~optimizers.problem.Problem` with
prior rows appended to its residuals.

Few poses, or poses that excite some parameters little, leave directions of the parameter vector that the data
determine poorly: least squares then moves the parameters far along them for a small gain on the training rows
(noise fitted as geometry), and the calibrated table carries large, cancelling deviations. Tikhonov regularisation
(ridge regression; FIGAROH's calibration appends ``√λ·(x − x_nominal)`` to its residuals the same way) adds a cost
on the distance from the nominal robot::

    C(x) = Σ_i r_i(x)² + λ Σ_{j ∈ R} ((x_j − x̄_j) / s_j)²

with ``r`` the problem's residuals (mm; the robust residuals ``r̃`` under ``--loss``, :mod:`optimizers.robust`, so
the data term is then the robust cost), ``x̄`` the nominal (the problem's start), ``R`` the regularised parameters
(the bench chooses them: :func:`bench.tasks.regularized.regularized_parameters`) and ``s_j`` a scale per kind
(:data:`SCALES`): **1 mm for lengths and the anchor, 1 mrad for angles**. The scales make a length and an angle
commensurate at the tool: on an arm of about half a metre, one mrad about a joint moves the tool by about 0.5 mm,
so with these scales a deviation of either kind costs about what the tool displacement it causes would; they are
also of the order of an industrial arm's real geometric deviations (0.1–1 mm, 0.1–1 mrad), so ``λ`` reads directly
as a prior: with measurement noise ``σ`` (mm) the cost is the negative log posterior, up to the factor ``1/σ²``,
of independent priors ``x_j − x̄_j ~ N(0, (σ·s_j/√λ)²)``. For example ``σ = 0.05`` mm and a prior spread of
1 mm and 1 mrad give ``λ = σ² = 0.0025``; ``λ = 1`` lets one millimetre of deviation cost as much as one
millimetre of residual. ``λ`` does not scale with the number of rows, as a prior does not.

The transform: :func:`regularized_problem` returns the problem whose residuals are ``[r(x), √λ·(x_R − x̄_R)/s_R]``
(``m + k`` rows, ``k = |R|``) with the Jacobian ``[J; √λ·E/s]`` (``E`` picks the columns of ``R``), so every method
minimises ``C`` through the one interface, unchanged (its :meth:`~optimizers.problem.Problem.loss` is ``C/(m + k)``,
the same minimiser). What that means for each family:

* **Least squares** (LM, AMLM, VSLM, the LM stage of LM-BAS and of the cascades): the Gauss–Newton step of the
  augmented system solves ``(JᵀJ + λS⁻² + μD) δ = −(Jᵀr + λS⁻²(x − x̄))`` (``S = diag(s)`` on ``R``, zero
  elsewhere; ``μD`` the method's own damping): the normal matrix is the regularised one, and the minimiser is the
  regularised least-squares solution, not LM's damping, which only shapes the path.
* **Swarms and evolution strategies** (PSO, BIPSO, CMA-ES, BAS): candidates are ranked by the mean regularised cost.
* **Filters** (EKF, UKF): the prior rows are measurements like the data rows, pseudo-measurements of
  ``x_R − x̄_R`` (the standard way to put a prior into a Kalman filter's updates): the EKF updates on each of them in
  each pass as on each data row, with the same noise ``R``, so a prior row has the weight that ``λ`` gives it in
  ``C`` relative to a data row; the UKF's measurement vector holds them. Their own prior (``P0``) stays as it is.

The validation RMSE and the truth metrics are computed by the bench on plain residuals, never on the prior rows.
:class:`RegularizedStackedModel` does the same for a stack of problems (each its own nominal), so a stacked run
minimises what the looped run does. ``λ = 0`` returns the problem itself (the identity). Shapes follow the inputs
(any leading dimensions), and so do dtype and device.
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

SCALES = {"length": 1.0, "angle": 1e-3, "anchor": 1.0}
"""The scale ``s`` of each kind of parameter (mm; rad for angles): module docstring."""


@dataclass(frozen=True)
class Tikhonov:
    """The regularisation weight ``λ ≥ 0`` (``--regularize``), validated; ``0`` leaves every problem as it is."""

    weight: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.weight, bool) or not (isinstance(self.weight, (int, float)) and math.isfinite(self.weight)
                                                 and self.weight >= 0):
            raise ValueError(f"--regularize takes a finite weight λ ≥ 0, got {self.weight!r}")

    @property
    def is_off(self) -> bool:
        return self.weight == 0

    def describe(self) -> dict:
        """As plain data: the weight and the scales (calibration.json)."""
        return {"regularize": self.weight, "scale_length_mm": SCALES["length"], "scale_angle_mrad":
                SCALES["angle"] * 1e3, "scale_anchor_mm": SCALES["anchor"]}

    def problem(self, problem: Problem, chosen: Tensor | None = None) -> Problem:
        """:func:`regularized_problem` of ``problem`` toward its start, over the parameters ``chosen`` ((p,) bool;
        ``None``: all)."""
        return regularized_problem(problem, self.weight, chosen)

    def stacked(self, model, nominal: Tensor, kinds: tuple[str, ...], chosen: Tensor | None = None):
        """A stacked measurement model (or ``None``) with the prior rows of each problem toward its row of
        ``nominal: (K, p)``: the model itself when off."""
        if model is None or self.is_off:
            return model
        index, weights = prior_weights(self.weight, kinds, chosen, nominal)
        return RegularizedStackedModel(model, nominal, index, weights)


def prior_weights(weight: float, kinds: tuple[str, ...], chosen: Tensor | None,
                  like: Tensor) -> tuple[Tensor, Tensor]:
    """The regularised columns ``(k,)`` long and their row weights ``√λ/s_j`` ``(k,)`` (``like``'s dtype and
    device); a ``ValueError`` for a kind without a scale."""
    unknown = sorted({kind for kind in kinds if kind not in SCALES})
    if unknown:
        raise ValueError(f"--regularize: no scale for parameters of kind {', '.join(unknown)} (known: "
                         f"{', '.join(SCALES)})")
    picked = torch.ones(len(kinds), dtype=torch.bool) if chosen is None else torch.as_tensor(chosen).bool().cpu()
    index = torch.nonzero(picked).flatten().to(like.device)
    scales = torch.tensor([SCALES[kinds[j]] for j in index.tolist()], dtype=like.dtype, device=like.device)
    return index, math.sqrt(weight) / scales


def prior_rows(x: Tensor, nominal: Tensor, index: Tensor, weights: Tensor) -> Tensor:
    """``√λ·(x_R − x̄_R)/s_R``: ``x: (..., p)``, ``nominal`` broadcastable to it → ``(..., k)``."""
    return (x[..., index] - nominal[..., index]) * weights


def prior_jacobian(x: Tensor, index: Tensor, weights: Tensor) -> Tensor:
    """The prior rows' Jacobian ``(..., k, p)`` at ``x: (..., p)``: ``weights`` at ``(i, index_i)``, else 0."""
    block = x.new_zeros(len(index), x.shape[-1])
    block[torch.arange(len(index), device=x.device), index] = weights
    return block.expand(*x.shape[:-1], *block.shape)


def regularized_problem(problem: Problem, weight: float, chosen: Tensor | None = None) -> Problem:
    """The problem whose residuals are ``problem``'s followed by the prior rows toward ``problem.x0`` over the
    parameters ``chosen`` (module docstring), with the matching Jacobian, ``linearize_fn`` and ``restrict_fn`` (a
    row index ``≥ m`` is prior row ``index − m``); the same bounds, start, names and counters. ``weight = 0``: the
    problem itself."""
    Tikhonov(weight)  # validates
    if weight == 0:
        return problem
    nominal = problem.x0
    index, weights = prior_weights(weight, problem.kinds, chosen, nominal)
    data_rows: list[int] = []  # the parent's residual count m, found on the first restriction

    def functions(residual_fn: Callable, jacobian_fn: Callable | None, linearize_fn: Callable | None,
                  prior: Tensor | None = None):
        picked, scale = (index, weights) if prior is None else (index[prior], weights[prior])

        def linearize(x: Tensor) -> tuple[Tensor, Tensor]:
            if linearize_fn is not None:
                r, jac = linearize_fn(x)
            else:
                r = residual_fn(x)
                jac = jacobian_fn(x) if jacobian_fn is not None else batched_jacobian(residual_fn, x)
            return (torch.cat([r, prior_rows(x, nominal, picked, scale)], dim=-1),
                    torch.cat([jac, prior_jacobian(x, picked, scale)], dim=-2))

        def residuals(x: Tensor) -> Tensor:
            return torch.cat([residual_fn(x), prior_rows(x, nominal, picked, scale)], dim=-1)

        return residuals, (lambda x: linearize(x)[1]), linearize

    def restrict(rows: Tensor):
        if not data_rows:
            data_rows.append(problem.residual_fn(nominal[None]).shape[-1])
        m = data_rows[0]
        rows = torch.as_tensor(rows, dtype=torch.long, device=nominal.device)
        data, prior = rows[rows < m], rows[rows >= m] - m
        if len(prior) and len(data) and not bool((rows[:len(data)] < m).all()):
            raise ValueError("a restriction of a regularised problem lists its data rows before its prior rows")
        if len(data) == 0:  # prior rows alone (a filter's update on one of them)
            def none(x: Tensor) -> Tensor:
                return x.new_zeros(*x.shape[:-1], 0)

            return functions(none, lambda x: x.new_zeros(*x.shape[:-1], 0, x.shape[-1]), None, prior)
        parent = problem.restricted(data)
        return functions(parent.residual_fn, parent.jacobian_fn, parent.linearize_fn, prior)

    residual_fn, jacobian_fn, linearize_fn = functions(problem.residual_fn, problem.jacobian_fn, problem.linearize_fn)
    return replace(problem, residual_fn=residual_fn, jacobian_fn=jacobian_fn, linearize_fn=linearize_fn,
                   restrict_fn=restrict)


@dataclass(frozen=True, eq=False)
class RegularizedStackedModel:
    """A stacked measurement model (:class:`optimizers.stack.StackedModel`) with each problem's prior rows appended:
    one kernel call for every problem of a stack, then the prior rows toward ``nominal: (K, p)``. ``index``,
    ``weights``: the regularised columns and ``√λ/s`` (:func:`prior_weights`); ``prior``: the prior rows kept by
    :meth:`rows` (``None``: all); ``data_rows``: the model's residual count ``m`` where known."""

    model: Any  # a StackedModel: residuals, linearize, rows, problems
    nominal: Tensor
    index: Tensor
    weights: Tensor
    prior: Tensor | None = None
    data_rows: int | None = None

    def _picked(self) -> tuple[Tensor, Tensor]:
        return (self.index, self.weights) if self.prior is None else (self.index[self.prior], self.weights[self.prior])

    def residuals(self, x: Tensor) -> Tensor:
        index, weights = self._picked()
        return torch.cat([self.model.residuals(x), prior_rows(x, self.nominal[:, None], index, weights)], dim=-1)

    def linearize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        r, jac = self.model.linearize(x)
        index, weights = self._picked()
        return (torch.cat([r, prior_rows(x, self.nominal[:, None], index, weights)], dim=-1),
                torch.cat([jac, prior_jacobian(x, index, weights)], dim=-2))

    def rows(self, index: Tensor) -> RegularizedStackedModel:
        """The model on the residual rows ``index`` of every problem, data rows first (``≥ m``: prior rows)."""
        m = self.data_rows
        if m is None:
            m = int(self.model.residuals(self.nominal[:, None]).shape[-1])
        index = torch.as_tensor(index, dtype=torch.long, device=self.nominal.device)
        data, prior = index[index < m], index[index >= m] - m
        kept = prior if self.prior is None else self.prior[prior]
        return replace(self, model=self.model.rows(data), prior=kept, data_rows=len(data))

    def problems(self, index: Tensor) -> RegularizedStackedModel:
        return replace(self, model=self.model.problems(index), nominal=self.nominal[index])


def normal_condition(jac: Tensor, kinds: tuple[str, ...]) -> float:
    """The condition number of a problem's normal matrix ``J̃ᵀJ̃`` at a solution, ``jac: (m, p)`` the Jacobian of its
    residuals (a regularised problem's, prior rows included: ``J̃ᵀJ̃ = JᵀJ + λS⁻²``), in the scaled coordinates
    ``x_j/s_j`` of the prior (:data:`SCALES`), where the regularisation adds ``λ`` to the diagonal of the regularised
    parameters; ``inf`` for a singular matrix (the plain normal matrix of unidentifiable parameters)."""
    scales = torch.tensor([SCALES.get(kind, 1.0) for kind in kinds], dtype=jac.dtype, device=jac.device)
    scaled = jac * scales
    eig = torch.linalg.eigvalsh(scaled.T @ scaled)
    smallest, largest = float(eig[0]), float(eig[-1])
    return largest / smallest if smallest > largest * 1e-15 else math.inf
