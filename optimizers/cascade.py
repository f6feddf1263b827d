"""Two-stage methods as plain composition: ``Cascade(first, second, split)``.

The first stage runs with ``round(split · max_iter)`` iterations from ``x0``; the
second starts at the first stage's best and gets the rest of the budget (the paper:
"the former iteration runs 30 times, followed by the latter iteration running 30
times"). Each stage applies the stop rule on its own, so a first stage that
converges early hands over early, and its unused iterations are not given to the
second stage (the paper's fixed 30 + 30). The trace is the two traces joined;
the second stage's start (the first stage's best) appears once.

On a stack of problems (:meth:`Cascade.minimize_stack`, and the bench's :func:`optimizers.run.run_stack`) a stage
that is :func:`batched` runs on the stack, the other problem by problem.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from optimizers.problem import FAILED, Optimizer, Problem, Result, StopRule
from optimizers.progress import ANYTIME
from optimizers.stack import BATCHED, ProblemStack


def batched(method: object) -> bool:
    """Whether ``method`` runs on a stack of problems itself: it declares :data:`~optimizers.stack.BATCHED` and has a
    ``minimize_stack`` (a cascade never does, :attr:`Cascade.capabilities`: :func:`optimizers.run.runs_stacked`
    asks its stages)."""
    return BATCHED in getattr(method, "capabilities", frozenset()) and hasattr(method, "minimize_stack")


def on_stack(method: Optimizer, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
             generators: Sequence[torch.Generator]) -> list[Result]:
    """``method`` on every problem of ``stack`` from ``x0: (K, p)``, each with its own generator: one
    ``minimize_stack`` call where it is :func:`batched`, else ``minimize`` problem by problem."""
    if batched(method):
        return method.minimize_stack(stack, x0, stop, list(generators))  # type: ignore[attr-defined]
    return [method.minimize(problem, x0[k], stop, generator)
            for k, (problem, generator) in enumerate(zip(stack.problems, generators))]


def sub_stack(stack: ProblemStack, chosen: Sequence[int], members: Sequence[Problem] | None = None) -> ProblemStack:
    """The problems ``chosen`` (indices into ``stack``) as a stack of their own, with their part of its stacked model;
    ``members``: the problems to put in their places (copies of them, e.g. with other counters), else theirs."""
    problems = tuple(stack.problems[k] for k in chosen) if members is None else tuple(members)
    if stack.model is None or list(chosen) == list(range(stack.size)):
        return ProblemStack(problems, stack.model)
    index = torch.tensor(list(chosen), device=stack.problems[0].x0.device)
    return ProblemStack(problems, stack.model.problems(index))


@dataclass(frozen=True)
class Cascade:
    """Runs ``first`` then ``second`` from its best, splitting the iteration budget."""

    first: Optimizer
    second: Optimizer
    split: float = 0.5

    paper_id = None

    def __post_init__(self) -> None:
        if not 0.0 < self.split < 1.0:
            raise ValueError(f"cascade split must be in (0, 1), got {self.split}")

    @property
    def name(self) -> str:
        """``first>second`` from the stages' names (a registered subclass such as
        ``amlm-bipso`` has its registered name as a class attribute instead); a stage that
        is not registered goes by its class name."""
        first, second = (getattr(stage, "name", type(stage).__name__) for stage in (self.first, self.second))
        return f"{first}>{second}"

    @property
    def capabilities(self) -> frozenset[str]:
        """Stochastic if either stage is; exact if the second stage is (a stage that declares
        none has none); never anytime, since the stages split the stop rule's budget
        (:data:`~optimizers.progress.ANYTIME`), and never batched, whatever its stages (a registered cascade may
        declare its own capabilities): :func:`optimizers.run.runs_stacked` asks its stages, and where either is
        :func:`batched` the bench runs the cascade on a stack of problems, that stage on the stack
        (:meth:`minimize_stack`, :func:`optimizers.run.run_stack`)."""
        first: frozenset[str] = getattr(self.first, "capabilities", frozenset())
        second: frozenset[str] = getattr(self.second, "capabilities", frozenset())
        return ((first | second) - {"exact", ANYTIME, BATCHED}) | (second & {"exact"})

    def stage_rules(self, stop: StopRule) -> tuple[StopRule, StopRule]:
        """Each stage's rule: ``round(split · max_iter)`` iterations (at least one each) and, under
        the budget rule, the same share of the pose evaluations (:meth:`StopRule.split`)."""
        return stop.split(self.split)

    def budgets(self, stop: StopRule) -> tuple[int, int]:
        """The iterations of each stage."""
        first, second = self.stage_rules(stop)
        return first.max_iter, second.max_iter

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        first_rule, second_rule = self.stage_rules(stop)
        first = self.first.minimize(problem, x0, first_rule, generator)
        if first.status == FAILED:
            return first
        second = self.second.minimize(problem, first.x, second_rule, generator)
        return self.join(first, second)

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """The cascade on every problem of ``stack``, ``x0: (K, p)``: the first stage on the stack, then the second
        on the stack of the problems whose first stage did not fail, from their first stage's best, each problem
        with its own generator as its first stage left it (each stage in one ``minimize_stack`` call where it is
        :func:`batched`, else problem by problem, :func:`on_stack`). The ``k``-th result is :meth:`minimize` on
        problem ``k`` alone, to the rounding of the batched stages."""
        first_rule, second_rule = self.stage_rules(stop)
        results = on_stack(self.first, stack, x0, first_rule, generators)
        going = [k for k, first in enumerate(results) if first.status != FAILED]
        if going:
            seconds = on_stack(self.second, sub_stack(stack, going), torch.stack([results[k].x for k in going]),
                               second_rule, [generators[k] for k in going])
            for k, second in zip(going, seconds):
                results[k] = self.join(results[k], second)
        return results

    @staticmethod
    def join(first: Result, second: Result) -> Result:
        """The two-stage result of a first stage's ``first`` and the second stage's ``second``, run from its best."""
        return Result(
            x=second.x,
            trace=torch.cat([first.trace, second.trace[1:]]),
            loss_trace=torch.cat([first.loss_trace, second.loss_trace[1:]]),
            iterations=first.iterations + second.iterations,
            residual_evals=first.residual_evals + second.residual_evals,
            jacobian_evals=first.jacobian_evals + second.jacobian_evals,
            status=second.status,
            message=f"stage 1: {first.message}; stage 2: {second.message}",
            stages=first.stages + second.stages,
            costs=_joined(first.costs, second.costs),
            times=_joined(first.times, second.times),
        )


def _joined(first: tuple, second: tuple) -> tuple:
    """A per-iteration running total over two stages (the second's start appears once); empty
    when either stage did not keep it."""
    if not first or not second:
        return ()
    return first + tuple(first[-1] + v for v in second[1:])
