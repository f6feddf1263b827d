"""When a method stops: :class:`StopRule`, a protocol choice the same for every method.

Torch-free, as :mod:`optimizers.status` is, so that a report built where torch is not loaded (a figure worker,
:mod:`bench.experiment.processes`) words the rules; :mod:`optimizers.problem` re-exports it."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from optimizers.status import CONVERGED, MAX_ITER

PAPER, RELATIVE, BUDGET = "paper", "relative", "budget"
STOP_RULES = (PAPER, RELATIVE, BUDGET)


@dataclass(frozen=True)
class StopRule:
    """When a method stops: a protocol choice, the same for every method (``rule``).

    * ``"paper"`` ("Experimental verifications"; the default): stop when the objective
      (training mean squared residual, mm²) fell by less than ``tol`` over the last
      ``patience`` iterations, or after ``max_iter`` iterations. ``patience = 1`` is the
      paper's rule (consecutive iterations); a method may measure the fall over a longer
      window of its own (CMA-ES: 10 generations).
    * ``"relative"``: stop when the objective fell by less than ``rtol`` of its value over
      the last ``window`` iterations, one window for every method (a method's own
      patience is not used), or after ``max_iter``. Scale-free: the same rule on data with
      0.01 mm noise and on data with 2 mm misfit.
    * ``"budget"``: stop when the method has spent ``budget`` pose evaluations (the COCO
      way: a residual row and a Jacobian row count one each, :attr:`EvaluationCounts.cost`),
      or after ``max_iter`` iterations (a safety cap). The last iteration may overshoot
      the budget by its own cost; the spend is recorded.

    "The objective" is the best so far for a single-point method. A population's best
    may rest for several iterations while the population still closes in on it, and
    the paper's swarm (Table 3) runs its fixed ``K2`` iterations; so population methods
    apply the rule to the population's mean personal-best objective, which falls
    monotonically and settles only when the whole population has converged (they pass
    it as the ``criterion`` of :meth:`Progress.record`; each says so in its docstring).
    What an "iteration" is, each method's docstring says.
    """

    tol: float = 1e-3
    max_iter: int = 60
    patience: int = 1
    rule: str = PAPER
    rtol: float = 1e-4
    window: int = 5
    budget: int = 0

    def __post_init__(self) -> None:
        if self.rule not in STOP_RULES:
            raise ValueError(f"stop rule must be one of {', '.join(STOP_RULES)}, got {self.rule!r}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be at least 1, got {self.max_iter}")
        if not math.isfinite(self.tol) or self.tol < 0 or self.patience < 1:
            raise ValueError("tol must be a finite number ≥ 0 and patience ≥ 1, "
                             f"got tol={self.tol}, patience={self.patience}")
        if not math.isfinite(self.rtol) or not 0 <= self.rtol < 1 or self.window < 1:
            raise ValueError(f"rtol must be in [0, 1) and window ≥ 1, got rtol={self.rtol}, window={self.window}")
        if self.rule == BUDGET and self.budget < 1:
            raise ValueError(f"the budget rule needs a budget of at least 1 pose evaluation, got {self.budget}")

    @classmethod
    def relative(cls, rtol: float = 1e-4, window: int = 5, max_iter: int = 400) -> StopRule:
        """The relative rule with its defaults: 0.01 % over 5 iterations, at most 400 iterations."""
        return cls(rule=RELATIVE, rtol=rtol, window=window, max_iter=max_iter)

    @classmethod
    def fixed_budget(cls, budget: int = 50_000, max_iter: int = 100_000) -> StopRule:
        """The budget rule: ``budget`` pose evaluations per method and case (default 5·10⁴: five
        iterations of a 100-particle swarm on 96 poses, about 130 LM iterations or 260 EKF passes)."""
        return cls(rule=BUDGET, budget=budget, max_iter=max_iter)

    def with_max_iter(self, max_iter: int) -> StopRule:
        return replace(self, max_iter=max_iter)

    def split(self, share: float) -> tuple[StopRule, StopRule]:
        """The rules of two stages that share this one (a cascade): the iteration budget, and
        under the budget rule the pose evaluations too, split ``share : 1 − share`` (at least
        one each)."""
        if self.max_iter < 2:
            raise ValueError(f"a cascade needs a budget of at least 2 iterations, got {self.max_iter}")
        first = min(max(1, round(share * self.max_iter)), self.max_iter - 1)
        stages = [replace(self, max_iter=first), replace(self, max_iter=self.max_iter - first)]
        if self.rule == BUDGET:
            if self.budget < 2:
                raise ValueError(f"a cascade needs a budget of at least 2 pose evaluations, got {self.budget}")
            spend = min(max(1, round(share * self.budget)), self.budget - 1)
            stages = [replace(stages[0], budget=spend), replace(stages[1], budget=self.budget - spend)]
        return stages[0], stages[1]

    def paper_window(self, patience: int | None = None) -> int:
        """The iterations over which the paper rule measures the fall: its own ``patience``, or a method's longer
        one (``patience``)."""
        return max(self.patience, patience or 1)

    def reason(self, objective: list[float], patience: int | None = None, spent: int = 0) -> str | None:
        """``objective[k]`` is the objective after ``k`` iterations (``[0]`` at the start);
        ``patience``: a method's own longer window, if it declares one (``Progress``; paper
        rule only); ``spent``: the pose evaluations spent so far (budget rule)."""
        k = len(objective) - 1
        if self.rule == PAPER:
            window = self.paper_window(patience)
            if k >= window and objective[k - window] - objective[k] < self.tol:
                return CONVERGED
        elif self.rule == RELATIVE:
            if k >= self.window and objective[k - self.window] - objective[k] <= self.rtol * objective[k - self.window]:
                return CONVERGED
        elif spent >= self.budget:
            return MAX_ITER
        if k >= self.max_iter:
            return MAX_ITER
        return None

    def describe(self) -> dict:
        """The rule as plain data (records, manifests): only the settings that apply to it."""
        if self.rule == PAPER:
            return {"rule": PAPER, "tol": self.tol, "max_iter": self.max_iter, "patience": self.patience}
        if self.rule == RELATIVE:
            return {"rule": RELATIVE, "rtol": self.rtol, "window": self.window, "max_iter": self.max_iter}
        return {"rule": BUDGET, "budget": self.budget, "max_iter": self.max_iter}

    def sentence(self) -> str:
        """The rule in words (reports)."""
        if self.rule == PAPER:
            return (f"paper rule: the objective falls by less than {self.tol:g} mm² over {self.patience} "
                    f"iteration(s), or {self.max_iter} iterations")
        if self.rule == RELATIVE:
            return (f"relative rule: the objective falls by less than {self.rtol:g} of itself over {self.window} "
                    f"iterations, or {self.max_iter} iterations")
        return f"budget rule: {self.budget:,} pose evaluations per method and case (cap {self.max_iter} iterations)"
