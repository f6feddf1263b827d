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
        none has none)."""
        first: frozenset[str] = getattr(self.first, "capabilities", frozenset())
        second: frozenset[str] = getattr(self.second, "capabilities", frozenset())
        return ((first | second) - {"exact"}) | (second & {"exact"})

    def budgets(self, stop: StopRule) -> tuple[int, int]:
        """The iterations of each stage: ``round(split · max_iter)``, at least one each."""
        if stop.max_iter < 2:
            raise ValueError(f"a cascade needs a budget of at least 2 iterations, got {stop.max_iter}")
        first = min(max(1, round(self.split * stop.max_iter)), stop.max_iter - 1)
        return first, stop.max_iter - first

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        first_budget, second_budget = self.budgets(stop)
        first = self.first.minimize(problem, x0, stop.with_max_iter(first_budget), generator)
        if first.status == FAILED:
            return first
        second = self.second.minimize(problem, first.x, stop.with_max_iter(second_budget), generator)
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
        )
