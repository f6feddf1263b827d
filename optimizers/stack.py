"""A stack of problems of one shape, evaluated as one (DESIGN.md, "One torch path, batched across problems").

The cases of a table, the repeats of a case, the cells of a sweep that share their size and model: ``K``
:class:`~optimizers.problem.Problem` s with the same parameter names and residual count. Work is batched by
leading dimensions, outermost first: problems, then candidates, then poses, so ``x: (K, B, p)`` gives
``(K, B, m)`` residuals in one kinematics call where the model can stack (the bench hands the stacked model,
e.g. :class:`kinematics.measurement.StackedCableModel`), and the members' own functions looped and stacked where
it cannot. Each member keeps its own data, bounds, start and counters.

A method that runs on a stack declares the capability :data:`BATCHED` and a
``minimize_stack(stack, x0, stop, generators) -> list[Result]`` beside its one-case ``minimize``; each problem
stops under its own rule, and a finished problem is frozen by the ``active`` mask of the evaluations (it is no
longer evaluated, its counters stop, its state is no longer updated); its place in the stack stays.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import torch

from optimizers.problem import Problem

Tensor = torch.Tensor

BATCHED = "batched"
"""The capability of a method with a ``minimize_stack(stack, x0: (K, p), stop, generators) -> list[Result]``
whose ``k``-th result is ``minimize`` on problem ``k`` alone, to rounding (the conformance kit checks it: 1e-9
relative on a deterministic method). The bench then runs the cases of such a method as one stack
(:func:`optimizers.run.run_stack`); a method that declares nothing is looped over them."""


STACK_PROBLEMS = 64
"""The most problems a runner puts in one stack (:func:`stack_capacity`). Past a few dozen problems the per-call
overhead a stack shares is already small against its arithmetic (a stack of 50 EKF problems on 96 poses spends
most of a row update in the kernels), while a larger stack is a longer task that leaves other workers idle at the
end of a sweep and makes the progress bar coarse."""

STACK_BYTES = 1 << 28
"""The memory a runner lets one stack's largest tensor take (:func:`stack_capacity`): the stacked Jacobian of a
linearization, ``K·N·p`` float64 values (256 MiB)."""


def stack_capacity(poses: int, parameters: int) -> int:
    """How many problems of ``poses`` residual rows and ``parameters`` parameters a runner stacks at most: at most
    :data:`STACK_PROBLEMS`, and few enough that their stacked Jacobian ``(K, 1, N, p)`` float64 stays within
    :data:`STACK_BYTES` (at least one). The harness (the cases and repeats of a table) and the sweep (its cells that
    share a shape) split larger stacks evenly."""
    per_problem = 8 * max(1, poses) * max(1, parameters)
    return max(1, min(STACK_PROBLEMS, STACK_BYTES // per_problem))


def even_pieces(count: int, capacity: int) -> list[slice]:
    """``count`` problems in as few stacks of at most ``capacity`` as can hold them, of sizes that differ by at most
    one (10 in stacks of at most 4: 4, 3, 3)."""
    pieces = -(-count // max(1, capacity))
    bounds = [count * piece // pieces for piece in range(pieces + 1)] if count else [0]
    return [slice(start, end) for start, end in zip(bounds, bounds[1:])]


class StackedModel(Protocol):
    """A measurement model of ``K`` problems evaluated as one (e.g. :class:`kinematics.measurement.StackedCableModel`):
    ``residuals: (K, B, p) -> (K, B, m)``, ``linearize: (K, B, p) -> ((K, B, m), (K, B, m, p))``, ``rows(index)``
    the same model on a subset of every problem's residual rows, ``problems(index)`` on a subset of the problems."""

    def residuals(self, x: Tensor) -> Tensor: ...

    def linearize(self, x: Tensor) -> tuple[Tensor, Tensor]: ...

    def rows(self, index: Tensor) -> StackedModel: ...

    def problems(self, index: Tensor) -> StackedModel: ...


@dataclass(frozen=True, eq=False)
class ProblemStack:
    """``K`` problems of one shape with a leading problem dimension.

    ``problems``: the members (equal names, kinds and residual counts); each counts its own evaluations.
    ``model``: their stacked model (one kernel call for every problem, :class:`StackedModel`); where it is
    ``None`` the members' own functions run one after the other (:meth:`Problem.residuals`,
    :meth:`Problem.restricted`), which is what a stacked model computes, to rounding.

    Every evaluation takes ``active: (K,)`` bool (default: all): only the active problems are evaluated and
    count it (the stacked model on the sub-stack of the active ones, kept for the next call with the same set;
    the rows of the others are zero), so that problems that have stopped cost nothing while the others run on.
    Shapes: ``lower, upper, x0: (K, p)``.
    """

    problems: tuple[Problem, ...]
    model: StackedModel | None = None
    _subset: dict[tuple[int, ...], StackedModel] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.problems:
            raise ValueError("a stack needs at least one problem")
        first = self.problems[0]
        for k, problem in enumerate(self.problems[1:], start=1):
            if problem.names != first.names or problem.kinds != first.kinds:
                raise ValueError(f"problem {k} of the stack has other parameters than problem 0")

    @classmethod
    def of(cls, problems: Sequence[Problem], model: StackedModel | None = None) -> ProblemStack:
        """The stack of ``problems``; ``model``: their stacked measurement model, or ``None`` for the looped
        path."""
        return cls(tuple(problems), model)

    @property
    def size(self) -> int:
        """``K``, the number of problems."""
        return len(self.problems)

    @property
    def p(self) -> int:
        return self.problems[0].p

    @property
    def names(self) -> tuple[str, ...]:
        return self.problems[0].names

    @property
    def kinds(self) -> tuple[str, ...]:
        return self.problems[0].kinds

    @cached_property
    def lower(self) -> Tensor:
        """``(K, p)``, stacked once (a swarm clips to it every iteration); read only."""
        return torch.stack([problem.lower for problem in self.problems])

    @cached_property
    def upper(self) -> Tensor:
        """``(K, p)``, stacked once; read only."""
        return torch.stack([problem.upper for problem in self.problems])

    @cached_property
    def search_width(self) -> Tensor:
        """``(K, p)`` the widths of the problems' search boxes (:attr:`optimizers.Problem.search_width`: what a
        method scales its search by), stacked once; read only."""
        return torch.stack([problem.search_width for problem in self.problems])

    @property
    def x0(self) -> Tensor:
        return torch.stack([problem.x0 for problem in self.problems])  # (K, p)

    def _active(self, active: Sequence[bool] | None) -> list[bool]:
        return [True] * self.size if active is None else list(active)

    def _check(self, x: Tensor) -> None:
        if x.ndim != 3 or x.shape[0] != self.size or x.shape[2] != self.p:
            raise ValueError(f"parameters must have shape ({self.size}, B, {self.p}), got {tuple(x.shape)}")

    def residuals(self, x: Tensor, active: Sequence[bool] | None = None) -> Tensor:
        """``x: (K, B, p)`` → ``(K, B, m)`` mm; evaluated and counted for the active problems."""
        self._check(x)
        mask = self._active(active)
        if self.model is None:
            return self._looped(x, mask, lambda problem, xk: (problem.residuals(xk),))[0]
        r = self._stacked(x, mask, lambda model, xs: (model.residuals(xs),))[0]
        for problem, on in zip(self.problems, mask):
            if on:
                problem.counts.residuals += x.shape[1]
                problem.counts.poses += r.shape[1] * r.shape[2]
        return r

    def loss(self, x: Tensor, active: Sequence[bool] | None = None) -> Tensor:
        """Mean squared residual, paper eq. 8: ``x: (K, B, p)`` → ``(K, B)`` mm²."""
        return self.residuals(x, active).square().mean(dim=-1)

    def linearize(self, x: Tensor, active: Sequence[bool] | None = None) -> tuple[Tensor, Tensor]:
        """Residuals and Jacobian at ``x: (K, B, p)``: ``(K, B, m)``, ``(K, B, m, p)`` (counted as both)."""
        self._check(x)
        mask = self._active(active)
        if self.model is None:
            r, jac = self._looped(x, mask, lambda problem, xk: problem.linearize(xk))
            return r, jac
        r, jac = self._stacked(x, mask, lambda model, xs: model.linearize(xs))
        for problem, on in zip(self.problems, mask):
            if on:
                problem.counts.add_linearisations(x.shape[1], r.shape[1] * r.shape[2])
        return r, jac

    def jacobian(self, x: Tensor, active: Sequence[bool] | None = None) -> Tensor:
        """The Jacobian at ``x: (K, B, p)``: ``(K, B, m, p)``, counted as a Jacobian alone (as
        :meth:`Problem.jacobian`; the stacked model's :meth:`~StackedModel.linearize`, its residuals dropped)."""
        self._check(x)
        mask = self._active(active)
        if self.model is None:
            return self._looped(x, mask, lambda problem, xk: (problem.jacobian(xk),))[0]
        jac = self._stacked(x, mask, lambda model, xs: (model.linearize(xs)[1],))[0]
        for problem, on in zip(self.problems, mask):
            if on:
                problem.counts.jacobians += x.shape[1]
                problem.counts.jacobian_rows += jac.shape[1] * jac.shape[2]
        return jac

    def _stacked(self, x: Tensor, mask: list[bool],
                 evaluate: Callable[[StackedModel, Tensor], tuple[Tensor, ...]]) -> tuple[Tensor, ...]:
        """``evaluate(model, x)`` of the stacked model, on the sub-stack of the active problems when some are not
        (zeros for those); the sub-stack's model is kept for the next call with the same active set."""
        assert self.model is not None
        if all(mask):
            return evaluate(self.model, x)
        chosen = tuple(k for k, on in enumerate(mask) if on)
        if not chosen:
            raise ValueError("no active problem in the stack")
        index = torch.tensor(chosen, device=x.device)
        if chosen not in self._subset:
            self._subset.clear()  # one set is kept: a method's active set shrinks (an LM's retries ask for a
            # part of it in between: a few index operations to build again)
            self._subset[chosen] = self.model.problems(index)
        parts = evaluate(self._subset[chosen], x[index])
        outs = []
        for part in parts:
            full = part.new_zeros(self.size, *part.shape[1:])
            full[index] = part
            outs.append(full)
        return tuple(outs)

    def _looped(self, x: Tensor, mask: list[bool],
                evaluate: Callable[[Problem, Tensor], tuple[Tensor, ...]]) -> tuple[Tensor, ...]:
        """``evaluate(problem, x[k])`` (a tuple of tensors) of each active problem, each part stacked over the
        problems; zeros for the inactive ones."""
        outs = {k: evaluate(problem, x[k]) for k, (problem, on) in enumerate(zip(self.problems, mask)) if on}
        if not outs:
            raise ValueError("no active problem in the stack")
        template = next(iter(outs.values()))
        return tuple(torch.stack([outs[k][part] if k in outs else torch.zeros_like(template[part])
                                  for k in range(self.size)]) for part in range(len(template)))

    def clip(self, x: Tensor) -> Tensor:
        """Projects ``x: (K, p)`` or ``(K, B, p)`` onto each problem's bounds."""
        lower, upper = self.lower, self.upper
        if x.ndim == 3:
            lower, upper = lower[:, None, :], upper[:, None, :]
        return torch.clamp(x, lower, upper)

    def restricted(self, rows: Tensor) -> ProblemStack:
        """The same stack on a subset of every problem's residual rows, ``rows: (k,)``; shares the counters."""
        members = tuple(problem.restricted(rows) for problem in self.problems)
        return ProblemStack(members, None if self.model is None else self.model.rows(rows))

def own_draws(generators: Sequence[torch.Generator], shape: tuple[int, ...], active: Sequence[bool],
              like: Tensor) -> Tensor:
    """``U(0, 1)`` draws of ``shape`` for every problem of a stack from its own generator: ``(K, *shape)``, zeros
    for the inactive problems, whose generators are not drawn from.

    Each problem draws exactly what it would draw alone (the same calls on its generator in the same order), so a
    stochastic method's cell does not depend on which other problems share its stack, beyond the rounding of the
    batched arithmetic. That costs one generator call per problem (a loop over ``K``; one generator for the
    whole stack would tie each cell's stream to its neighbours)."""
    return torch.stack([torch.rand(shape, generator=generator, dtype=like.dtype, device=like.device) if on
                        else like.new_zeros(shape) for generator, on in zip(generators, active)])


def own_normal_draws(generators: Sequence[torch.Generator], shapes: Sequence[tuple[int, ...]], active: Sequence[bool],
                     like: Tensor) -> Tensor:
    """``N(0, 1)`` draws for every problem of a stack from its own generator, under :func:`own_draws`' rule (each
    problem draws exactly what it would draw alone, the same calls in the same order; the generators of the inactive
    problems are not drawn from): problem ``k`` draws ``shapes[k]``, and the draws are stacked into ``(K, *largest)``
    (``largest`` the largest size of each dimension over the shapes), zero past each problem's own shape (problems
    whose searches have different sizes, e.g. search frames of different ranks) and for the inactive problems."""
    largest = tuple(max(sizes) for sizes in zip(*shapes))
    return torch.stack([
        pad(torch.randn(shape, generator=generator, dtype=like.dtype, device=like.device), largest) if on
        else like.new_zeros(largest) for generator, shape, on in zip(generators, shapes, active)])


def pad(x: Tensor, shape: tuple[int, ...]) -> Tensor:
    """``x`` zero-padded at the end of each dimension to ``shape`` (each size at least ``x``'s)."""
    widths = [width for have, want in zip(reversed(x.shape), reversed(shape)) for width in (0, want - have)]
    return torch.nn.functional.pad(x, widths)
