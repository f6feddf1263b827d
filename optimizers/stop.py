"""When a method stops: :class:`StopRule`, a protocol choice the same for every method.

Torch-free, as :mod:`optimizers.status` is, so that a report built where torch is not loaded (a figure worker,
:mod:`bench.experiment.processes`) words the rules; :mod:`optimizers.problem` re-exports it."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from optimizers.status import CONVERGED, MAX_ITER

PAPER, RELATIVE, BUDGET = "paper", "relative", "budget"
BUDGET_EVALS, BUDGET_SECONDS = "budget-evals", "budget-seconds"
BUDGET_RULES = (BUDGET, BUDGET_EVALS, BUDGET_SECONDS)
STOP_RULES = (PAPER, RELATIVE, *BUDGET_RULES)

WEIGHTED_BUDGET = 300_000
"""The default of the ``"budget"`` rule: 300,000 evaluations with a Jacobian row counted as its columns' worth, about
3,100 full residual evaluations of a 96-pose case, i.e. 115 per parameter of the 27 (COCO states budgets per
dimension). It gives a 100-particle swarm 31 iterations on 96 poses, the LM about 110 and the EKF about 110 passes:
the swarm gets five times or more the iterations of the former count of a Jacobian row as one evaluation, under which
LM-family methods and filters got dozens of iterations for the swarm's five."""
EVALS_BUDGET = 50_000
"""The default of the ``"budget-evals"`` rule (a Jacobian row counts one): the budget of the former ``"budget"``."""
SECONDS_BUDGET = 1.0
"""The default of the ``"budget-seconds"`` rule: one second of the method's CPU time per case."""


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
    * ``"budget"``: stop when the method has spent ``budget`` evaluations, a residual row counting one and a
      Jacobian row counting its ``p`` columns (what the row costs a method that has no derivative: ``p`` residual
      evaluations by finite differences), or after ``max_iter`` iterations (a safety cap). The default budget rule,
      because it is fair to the derivative-free methods: counting a 27-column Jacobian row as one evaluation gave
      a swarm 5 iterations where the LM got dozens (:data:`WEIGHTED_BUDGET`).
    * ``"budget-evals"``: the same with a Jacobian row counting one (:attr:`EvaluationCounts.cost`; the count
      before the weighted one, and the cost of an analytic Jacobian row of the cable model in kernel time).
    * ``"budget-seconds"``: the same in seconds of the method's CPU time (:func:`optimizers.progress.clock`). The
      cost that the user pays, but a measurement: the same command on the same machine can stop at another
      iteration, so its records are not reproducible bit for bit.

    Under every budget rule the last iteration may overshoot the budget by its own cost; the spend is recorded.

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
    budget: float = 0

    def __post_init__(self) -> None:
        if self.rule not in STOP_RULES:
            raise ValueError(f"stop rule must be one of {', '.join(STOP_RULES)}, got {self.rule!r}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter (--max-iter) must be at least 1, got {self.max_iter}")
        if not math.isfinite(self.tol) or self.tol < 0 or self.patience < 1:
            raise ValueError("tol (--tol) must be a finite number ≥ 0 and patience (--patience) ≥ 1, "
                             f"got tol={self.tol}, patience={self.patience}")
        if not math.isfinite(self.rtol) or not 0 <= self.rtol < 1 or self.window < 1:
            raise ValueError(f"rtol (--rtol) must be in [0, 1) and window (--window) ≥ 1, got rtol={self.rtol}, "
                             f"window={self.window}")
        if self.is_budget and not (math.isfinite(self.budget) and self.budget > 0):
            raise ValueError(f"the {self.rule} rule needs a positive, finite budget (--{self.rule}), got {self.budget}")
        if self.rule in (BUDGET, BUDGET_EVALS) and self.budget != int(self.budget):
            raise ValueError(f"the {self.rule} rule counts whole evaluations, got a budget of {self.budget} "
                             f"(--{self.rule})")

    @property
    def is_budget(self) -> bool:
        """Whether the rule stops on a budget (:data:`BUDGET_RULES`)."""
        return self.rule in BUDGET_RULES

    def spend(self, residual_rows: int, jacobian_rows: int, parameters: int, seconds: float) -> float:
        """What a method has spent in this budget rule's unit, from the rows it evaluated, the parameters ``p`` of
        its problem and its CPU seconds (0 for a rule without a budget)."""
        if self.rule == BUDGET:
            return residual_rows + parameters * jacobian_rows
        if self.rule == BUDGET_EVALS:
            return residual_rows + jacobian_rows
        if self.rule == BUDGET_SECONDS:
            return seconds
        return 0.0

    @property
    def unit(self) -> str:
        """The unit of the budget, in words."""
        return {BUDGET: "evaluations (a Jacobian row counts its columns)", BUDGET_EVALS: "pose evaluations",
                BUDGET_SECONDS: "CPU seconds"}.get(self.rule, "")

    @classmethod
    def from_description(cls, doc: dict) -> StopRule:
        """The rule of :meth:`describe`'s dict (its ``unit``, where there is one, is the rule's own)."""
        doc = dict(doc)
        unit = doc.pop("unit", None)
        rule = cls(**doc)
        if unit is not None and unit != rule.describe().get("unit"):
            raise ValueError(f"the {rule.rule} rule has no unit {unit!r}")
        return rule

    @classmethod
    def relative(cls, rtol: float = 1e-4, window: int = 5, max_iter: int = 400) -> StopRule:
        """The relative rule with its defaults: 0.01 % over 5 iterations, at most 400 iterations."""
        return cls(rule=RELATIVE, rtol=rtol, window=window, max_iter=max_iter)

    @classmethod
    def fixed_budget(cls, budget: float | None = None, max_iter: int = 100_000, rule: str = BUDGET) -> StopRule:
        """A budget rule (``rule`` of :data:`BUDGET_RULES`): ``budget`` in its unit per method and case (default:
        :data:`WEIGHTED_BUDGET`, :data:`EVALS_BUDGET` or :data:`SECONDS_BUDGET`)."""
        default = {BUDGET: WEIGHTED_BUDGET, BUDGET_EVALS: EVALS_BUDGET, BUDGET_SECONDS: SECONDS_BUDGET}
        if rule not in default:
            raise ValueError(f"a budget rule is one of {', '.join(BUDGET_RULES)}, got {rule!r}")
        return cls(rule=rule, budget=default[rule] if budget is None else budget, max_iter=max_iter)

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
        if self.rule == BUDGET_SECONDS:
            stages = [replace(stages[0], budget=share * self.budget),
                      replace(stages[1], budget=(1 - share) * self.budget)]
        elif self.is_budget:
            if self.budget < 2:
                raise ValueError(f"a cascade needs a budget of at least 2 evaluations, got {self.budget}")
            spend = min(max(1, round(share * self.budget)), int(self.budget) - 1)
            stages = [replace(stages[0], budget=spend), replace(stages[1], budget=int(self.budget) - spend)]
        return stages[0], stages[1]

    def paper_window(self, patience: int | None = None) -> int:
        """The iterations over which the paper rule measures the fall: its own ``patience``, or a method's longer
        one (``patience``)."""
        return max(self.patience, patience or 1)

    def reason(self, objective: list[float], patience: int | None = None, spent: float = 0) -> str | None:
        """``objective[k]`` is the objective after ``k`` iterations (``[0]`` at the start);
        ``patience``: a method's own longer window, if it declares one (``Progress``; paper
        rule only); ``spent``: what the method has spent so far in the budget's unit (budget rules, :meth:`spend`)."""
        k = len(objective) - 1
        if self.rule == PAPER:
            window = self.paper_window(patience)
            if k >= window and objective[k - window] - objective[k] < self.tol:
                return CONVERGED
        elif self.rule == RELATIVE:
            if k >= self.window and objective[k - self.window] - objective[k] <= self.rtol * objective[k - self.window]:
                return CONVERGED
        elif self.is_budget and spent >= self.budget:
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
        unit = {"unit": "jacobian-weighted"} if self.rule == BUDGET else {}
        return {"rule": self.rule, "budget": self.budget, **unit, "max_iter": self.max_iter}

    def sentence(self) -> str:
        """The rule in words (reports)."""
        if self.rule == PAPER:
            return (f"paper rule: the objective falls by less than {self.tol:g} mm² over {self.patience} "
                    f"iteration(s), or {self.max_iter} iterations")
        if self.rule == RELATIVE:
            return (f"relative rule: the objective falls by less than {self.rtol:g} of itself over {self.window} "
                    f"iterations, or {self.max_iter} iterations")
        if self.rule == BUDGET:
            return (f"budget rule: {self.budget:,.0f} evaluations per method and case, a residual row counting one "
                    f"and a Jacobian row its columns' worth (what it costs a derivative-free method), so that the "
                    f"swarms are not charged one evaluation for what a derivative-based method gets for one "
                    f"(cap {self.max_iter} iterations)")
        if self.rule == BUDGET_EVALS:
            return (f"budget rule in pose evaluations: {self.budget:,.0f} residual or Jacobian rows per method and "
                    f"case, a Jacobian row counting one (cap {self.max_iter} iterations)")
        return (f"budget rule in seconds: {self.budget:g} s of the method's CPU time per method and case (a "
                f"measurement: not reproducible bit for bit; cap {self.max_iter} iterations)")


def default_rules() -> tuple[StopRule, ...]:
    """Every rule of :data:`STOP_RULES` with its defaults, in that order: the CLI's (``--stop``, ``--rankings``) and a
    sweep file's defaults."""
    return (StopRule(), StopRule.relative(), *(StopRule.fixed_budget(rule=rule) for rule in BUDGET_RULES))
