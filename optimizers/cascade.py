"""Two-stage methods as plain composition: ``Cascade(first, second, split)``.

The first stage runs with ``round(split · max_iter)`` iterations from ``x0``; the
second starts at the first stage's best and gets the rest of the budget (the paper:
"the former iteration runs 30 times, followed by the latter iteration running 30
times"). Each stage applies the stop rule on its own, so a first stage that
converges early hands over early, and its unused iterations are not given to the
second stage (the paper's fixed 30 + 30). The trace is the two traces joined;
the second stage's start (the first stage's best) appears once.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import FAILED, Optimizer, Problem, Result, StopRule
from optimizers.progress import ANYTIME
from optimizers.stack import BATCHED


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
        (:data:`~optimizers.progress.ANYTIME`), and never batched: the cascade has no ``minimize_stack`` of its own
        (:func:`optimizers.run.runs_stacked` says when its first stage runs on a stack)."""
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
