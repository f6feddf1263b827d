"""The contract between the bench and every identification method (DESIGN.md, "The plug-in contract").

``Problem`` is one training set seen as a black box ``x: (B, p) -> residuals (B, m)``
with bounds, a start and names/kinds; ``StopRule`` is the paper's stop criterion;
``Progress`` is the one place that applies it and records the trace; ``Result``
is what every method returns.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import torch

from kinematics.jacobian import batched_jacobian
from optimizers.status import CONVERGED, FAILED, MAX_ITER, STALLED, STATUSES  # noqa: F401  (the plug-in API's names)
from optimizers.stop import (  # noqa: F401  (the plug-in API's names)
    BUDGET,
    BUDGET_EVALS,
    BUDGET_RULES,
    BUDGET_SECONDS,
    PAPER,
    RELATIVE,
    STOP_RULES,
    StopRule,
)

Tensor = torch.Tensor


@dataclass
class EvaluationCounts:
    """Parameter sets evaluated: each row of a ``(B, p)`` batch counts once."""

    residuals: int = 0
    jacobians: int = 0
    poses: int = 0  # residual rows computed (B × m): a cost measure that is fair to row-wise filters
    jacobian_rows: int = 0  # Jacobian rows computed (B × m)

    def add_linearisations(self, points: int, rows: int) -> None:
        """Counts ``points`` parameter sets whose residuals and Jacobian were computed together, ``rows`` rows of
        each."""
        self.residuals += points
        self.poses += rows
        self.jacobians += points
        self.jacobian_rows += rows

    @property
    def cost(self) -> int:
        """Pose evaluations spent: residual rows plus Jacobian rows (the budget rule's currency;
        an analytic Jacobian row of the cable model costs about one residual row here)."""
        return self.poses + self.jacobian_rows


class _RowFunctions:
    """The functions of a subset of a problem's residual rows (:meth:`Problem.restricted`), ``restrict_fn(rows)``
    called on the first use: ``residuals: (B, p) -> (B, k)``; ``jacobian`` and ``linearize`` the subset's own where
    it has them, else forward-mode autodiff of its residuals (what :class:`Problem` does without them)."""

    def __init__(self, restrict_fn: Callable[[Tensor], tuple[Callable, Callable | None, Callable | None]],
                 rows: Tensor) -> None:
        self._restrict = restrict_fn
        self._rows = rows
        self._built: tuple[Callable, Callable | None, Callable | None] | None = None

    def _functions(self) -> tuple[Callable, Callable | None, Callable | None]:
        if self._built is None:
            self._built = self._restrict(self._rows)
        return self._built

    def residuals(self, x: Tensor) -> Tensor:
        return self._functions()[0](x)

    def jacobian(self, x: Tensor) -> Tensor:
        residual_fn, jacobian_fn, _ = self._functions()
        return jacobian_fn(x) if jacobian_fn is not None else batched_jacobian(residual_fn, x)

    def linearize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        linearize_fn = self._functions()[2]
        return linearize_fn(x) if linearize_fn is not None else (self.residuals(x), self.jacobian(x))


@dataclass(frozen=True, eq=False)
class Problem:
    """One training set of a calibration case; built by the bench, read by methods.

    ``residual_fn: (B, p) -> (B, m)`` (mm); ``jacobian_fn: (B, p) -> (B, m, p)``,
    forward-mode autodiff of ``residual_fn`` when not given. ``lower, upper, x0: (p,)``.
    ``linearize_fn: (B, p) -> ((B, m), (B, m, p))`` gives both at once where the model can
    do so cheaper (:meth:`linearize`). ``restrict_fn(rows: (k,) long) -> (residual_fn,
    jacobian_fn, linearize_fn)`` gives the functions of a subset of the residual rows (for
    filters that update one measurement at a time); :meth:`restricted` uses it. Only ``counts`` changes: it
    counts the evaluations.

    ``search_lower, search_upper: (p,)``: the *search box*, the scale of a search (``None``: the box itself). The box
    is where a parameter may go; the search box is where the start's error is expected to lie, and every method
    that takes a scale from the bounds takes it from here (:attr:`search_width`): the swarms' velocity clamp and
    chord scaling (PSO, BIPSO), the filters' prior, the covariance frame's cap. A measurement model's problem
    (:meth:`from_model`) has the layout's (:meth:`kinematics.robot.ParameterLayout.search_bounds`): the box itself
    but on a tracker's frame and tool, whose bounds are wide (±200 mm, ±180°) and whose search box is the arm's.

    Args:
        names, kinds: the parameters' names and kinds (``"length"``, ``"angle"``), ``p`` of each.
        lower, upper, x0: the box and the start, ``(p,)``.
        residual_fn, jacobian_fn, linearize_fn, restrict_fn: the model, as above.
        search_lower, search_upper: the search box, ``(p,)`` or ``None`` (the box).

    Returns (of the methods): :meth:`residuals` ``(B, m)`` mm, :meth:`loss` ``(B,)`` mm², :meth:`jacobian`
    ``(B, m, p)``, each counted in ``counts``.

    >>> import torch
    >>> from optimizers import Problem
    >>> target = torch.tensor([1.0, 2.0], dtype=torch.float64)
    >>> problem = Problem(names=("a", "b"), kinds=("length", "length"), lower=-10 * torch.ones(2, dtype=torch.float64),
    ...                   upper=10 * torch.ones(2, dtype=torch.float64), x0=torch.zeros(2, dtype=torch.float64),
    ...                   residual_fn=lambda x: x - target)
    >>> problem.loss(problem.x0[None])
    tensor([2.5000], dtype=torch.float64)
    >>> problem.jacobian(problem.x0[None]).shape, problem.counts.residuals
    (torch.Size([1, 2, 2]), 1)
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    lower: Tensor
    upper: Tensor
    x0: Tensor
    residual_fn: Callable[[Tensor], Tensor]
    jacobian_fn: Callable[[Tensor], Tensor] | None = None
    restrict_fn: Callable[[Tensor], tuple[Callable, Callable | None, Callable | None]] | None = None
    linearize_fn: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None
    counts: EvaluationCounts = field(default_factory=EvaluationCounts)
    search_lower: Tensor | None = None
    search_upper: Tensor | None = None

    def __post_init__(self) -> None:
        p = len(self.names)
        if len(self.kinds) != p:
            raise ValueError(f"{p} names but {len(self.kinds)} kinds")
        for label in ("lower", "upper", "x0", "search_lower", "search_upper"):
            value = getattr(self, label)
            if value is not None and value.shape != (p,):
                raise ValueError(f"{label} must have shape ({p},), got {tuple(value.shape)}")
        if (self.search_lower is None) != (self.search_upper is None):
            raise ValueError("give both search_lower and search_upper, or neither (the box)")
        if not bool((self.lower <= self.upper).all()):
            bad = [self.names[i] for i in torch.nonzero(self.lower > self.upper).flatten().tolist()]
            raise ValueError(f"lower bound above upper bound for {', '.join(bad)}")

    @property
    def p(self) -> int:
        return len(self.names)

    @property
    def search_box(self) -> tuple[Tensor, Tensor]:
        """``(p,), (p,)``: the search box (class docstring), the box itself unless given."""
        if self.search_lower is None or self.search_upper is None:
            return self.lower, self.upper
        return self.search_lower, self.search_upper

    @property
    def search_width(self) -> Tensor:
        """``(p,)`` the width of the search box: what a method scales its search by (the box's width unless given)."""
        lower, upper = self.search_box
        return upper - lower

    def _check(self, x: Tensor) -> None:
        if x.ndim != 2 or x.shape[1] != self.p:
            raise ValueError(f"parameters must have shape (B, {self.p}), got {tuple(x.shape)}")

    def residuals(self, x: Tensor) -> Tensor:
        """``x: (B, p)`` → ``(B, m)`` mm."""
        self._check(x)
        r = self.residual_fn(x)
        self.counts.residuals += x.shape[0]
        self.counts.poses += r.numel()
        return r

    def loss(self, x: Tensor) -> Tensor:
        """Mean squared residual, paper eq. 8: ``x: (B, p)`` → ``(B,)`` mm²."""
        return self.residuals(x).square().mean(dim=-1)

    def jacobian(self, x: Tensor) -> Tensor:
        """``x: (B, p)`` → ``(B, m, p)``."""
        self._check(x)
        jac = self.jacobian_fn(x) if self.jacobian_fn is not None else batched_jacobian(self.residual_fn, x)
        self.counts.jacobians += x.shape[0]
        self.counts.jacobian_rows += jac.shape[0] * jac.shape[1]
        return jac

    def linearize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Residuals and Jacobian at ``x: (B, p)``: ``(B, m)``, ``(B, m, p)`` (counted as both)."""
        if self.linearize_fn is None:
            return self.residuals(x), self.jacobian(x)
        self._check(x)
        r, jac = self.linearize_fn(x)
        self.counts.add_linearisations(x.shape[0], r.numel())
        return r, jac

    def clip(self, x: Tensor) -> Tensor:
        """Projects ``(..., p)`` onto the bounds."""
        return torch.clamp(x, self.lower, self.upper)

    def by_kind(self, length: float, angle_deg: float, anchor: float | None = None) -> Tensor:
        """``(p,)`` per-parameter value by kind: mm for lengths and the anchor, degrees for angles
        (converted to radians here). ``anchor`` defaults to ``length``."""
        per_kind = {"length": length, "angle": math.radians(angle_deg), "anchor": length if anchor is None else anchor}
        return torch.tensor([per_kind[k] for k in self.kinds], dtype=self.x0.dtype, device=self.x0.device)

    def restricted(self, rows: Tensor) -> Problem:
        """The same problem on a subset of the residual rows, ``rows: (k,)``; shares the counters.

        The subset's model (``restrict_fn(rows)``) is built on the first evaluation, not here: a filter restricts a
        stack to each of its rows (:meth:`optimizers.stack.ProblemStack.restricted`, ``K × N`` members), whose
        stacked model evaluates them all while the members' own functions are never called."""
        if self.restrict_fn is None:
            full_fn = self.residual_fn
            return replace(self, residual_fn=lambda x: full_fn(x)[:, rows], jacobian_fn=None, linearize_fn=None)
        functions = _RowFunctions(self.restrict_fn, rows)
        return replace(self, residual_fn=functions.residuals, jacobian_fn=functions.jacobian,
                       linearize_fn=functions.linearize, restrict_fn=None)

    @classmethod
    def from_model(cls, model, x0: Tensor) -> Problem:
        """A problem from a measurement model (``layout``, ``residuals``, ``jacobian``, ``subset``, and
        ``residual_rows`` where a data row gives several residuals, as in ``kinematics.measurement``),
        starting at ``x0: (p,)`` with the layout's default bounds and search box around it
        (:meth:`kinematics.robot.ParameterLayout.bounds`: ±5 mm, ±8°, anchor ±5 mm, frames ±200 mm, ±180°)."""
        lower, upper = model.layout.bounds(x0)
        search_lower, search_upper = model.layout.search_bounds(x0)

        def restrict(rows):  # residual rows: the data rows of a model with one residual per row
            sub = model.residual_rows(rows) if hasattr(model, "residual_rows") else model.subset(rows)
            return sub.residuals, sub.jacobian, getattr(sub, "linearize", None)

        return cls(model.layout.names, model.layout.kinds, lower, upper, x0, model.residuals, model.jacobian, restrict,
                   getattr(model, "linearize", None), search_lower=search_lower, search_upper=search_upper)

    def masked(self, mask: ParameterMask) -> Problem:
        """The problem over the free parameters of ``mask`` alone, the fixed ones held at their
        values in ``mask``: a method sees ``p = mask.free_count`` through the same interface, and
        :meth:`ParameterMask.embed` maps its result back. Shares the counters."""
        if mask.size != self.p:
            raise ValueError(f"a mask of {mask.size} parameters does not fit a problem of {self.p}")
        free = list(mask.free_indices)
        embed = mask.embed

        def functions(residual_fn, jacobian_fn, linearize_fn):
            def residuals(x):
                return residual_fn(embed(x))

            def jacobian(x):
                full = jacobian_fn(embed(x)) if jacobian_fn is not None else batched_jacobian(residual_fn, embed(x))
                return full[..., free]

            def linearize(x):
                r, jac = linearize_fn(embed(x))
                return r, jac[..., free]

            return residuals, jacobian, None if linearize_fn is None else linearize

        restrict = None
        if self.restrict_fn is not None:
            parent_restrict = self.restrict_fn

            def restrict(rows):
                return functions(*parent_restrict(rows))

        residual_fn, jacobian_fn, linearize_fn = functions(self.residual_fn, self.jacobian_fn, self.linearize_fn)
        return Problem(tuple(self.names[i] for i in free), tuple(self.kinds[i] for i in free), self.lower[free],
                       self.upper[free], self.x0[free], residual_fn, jacobian_fn, restrict, linearize_fn, self.counts,
                       *self._search(lambda bound: bound[free]))

    def widened(self, scale: float) -> Problem:
        """The same problem with the box scaled by ``scale`` around ``x0`` (each side's distance from the start
        times ``scale``; ``math.inf``: no bounds at all), and a given search box with it (by a finite ``scale``: the
        box study's ``box-x10`` searches as a box ten times the default did; without bounds the search box stays).
        Shares the counters."""
        if not scale > 0:
            raise ValueError(f"a box scale must be positive, got {scale}")
        if math.isinf(scale):
            infinite = torch.full_like(self.x0, math.inf)
            return replace(self, lower=-infinite, upper=infinite)
        search_lower, search_upper = self._search(lambda bound: self.x0 + scale * (bound - self.x0))
        return replace(self, lower=self.x0 - scale * (self.x0 - self.lower),
                       upper=self.x0 + scale * (self.upper - self.x0), search_lower=search_lower,
                       search_upper=search_upper)

    def fresh(self) -> Problem:
        """The same problem with zeroed counters and its own copies of ``x0``, the bounds and the search box, so
        a method that edits them in place cannot reach the next one (:func:`optimizers.run.run_one`)."""
        search_lower, search_upper = self._search(torch.clone)
        return replace(self, x0=self.x0.clone(), lower=self.lower.clone(), upper=self.upper.clone(),
                       counts=EvaluationCounts(), search_lower=search_lower, search_upper=search_upper)

    def _search(self, change: Callable[[Tensor], Tensor]) -> tuple[Tensor | None, Tensor | None]:
        """A given search box with ``change`` applied to each side, ``(None, None)`` where none is given."""
        if self.search_lower is None or self.search_upper is None:
            return None, None
        return change(self.search_lower), change(self.search_upper)


@dataclass(frozen=True, eq=False)
class ParameterMask:
    """Which parameters a method estimates (``free: (p,)`` bool) and the values of the fixed ones
    (``values: (p,)``, usually the start ``x0``): the parameter masks of ``--fix``, ``--free`` and
    ``--params base`` (:meth:`Problem.masked`)."""

    free: tuple[bool, ...]
    values: Tensor

    def __post_init__(self) -> None:
        if self.values.shape != (len(self.free),):
            raise ValueError(f"a mask of {len(self.free)} parameters needs {len(self.free)} values")
        if not any(self.free):
            raise ValueError("every parameter is fixed: nothing is left to estimate")

    @classmethod
    def everything(cls, values: Tensor) -> ParameterMask:
        return cls((True,) * values.shape[0], values)

    @property
    def size(self) -> int:
        return len(self.free)

    @property
    def free_indices(self) -> tuple[int, ...]:
        return tuple(i for i, f in enumerate(self.free) if f)

    @property
    def free_count(self) -> int:
        return sum(self.free)

    @property
    def is_full(self) -> bool:
        return all(self.free)

    def embed(self, x: Tensor) -> Tensor:
        """``x: (..., k)`` free parameters → ``(..., p)`` with the fixed ones at their values."""
        if self.is_full:
            return x
        full = self.values.to(x.dtype).expand(*x.shape[:-1], self.size).clone()  # (..., p)
        full[..., list(self.free_indices)] = x
        return full


@dataclass(frozen=True)
class Result:
    """What a method returns.

    ``x: (p,)`` the best parameters; ``trace: (iterations + 1, p)`` the best-so-far
    parameters after each iteration, row 0 the start; ``loss_trace: (iterations + 1,)``
    their training objective (mm²); evaluation counts as in :class:`EvaluationCounts`;
    ``status`` one of ``STATUSES``; ``message`` says why it stopped or failed;
    ``stages`` the iterations spent in each stage (one entry unless a cascade);
    ``costs`` and ``times`` (``iterations + 1`` entries, or empty when a method does not
    keep them; :class:`Progress` does) the evaluations spent (a Jacobian row counted as its ``p``
    columns, the ``budget`` rule's unit) and the seconds elapsed up to each iteration, for
    convergence curves against work rather than iterations.
    """

    x: Tensor
    trace: Tensor
    loss_trace: Tensor
    iterations: int
    residual_evals: int
    jacobian_evals: int
    status: str
    message: str
    stages: tuple[int, ...] = ()
    costs: tuple[int, ...] = ()
    times: tuple[float, ...] = ()

    def to(self, device: torch.device | str) -> Result:
        """The result with its tensors on ``device`` (the bench brings a GPU run's result to the CPU, where its
        records are computed)."""
        return replace(self, x=self.x.to(device), trace=self.trace.to(device), loss_trace=self.loss_trace.to(device))


@runtime_checkable
class Optimizer(Protocol):
    """A method is a frozen dataclass of hyper-parameters with this one method.

    Class attributes set by :func:`optimizers.registry.register`: ``name``; optional
    ``paper_id`` (``"M1"``…) and ``capabilities`` (a frozenset of strings used by the
    conformance kit: ``"stochastic"`` when the generator is used, ``"exact"`` when the
    method converges to the exact optimum of a noise-free, well-conditioned problem).
    """

    def minimize(self, problem: Problem, x0: Tensor, stop: StopRule, generator: torch.Generator) -> Result: ...
