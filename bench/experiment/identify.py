"""Identifiability for users: ``calbench identify``, the run's ``identify.csv`` and the warnings an
engineer needs before entering a calibrated table into a controller.

The analysis itself is :mod:`kinematics.identifiability` (rank, base parameters, observability,
uncertainty); this module applies it to data sets and cases, turns it into records, text and
JSON, and reads a solution for what it means:

* **on a bound**: within ``BOUND_SHARE`` of the box's width from a bound. The fit wanted to go
  further; the value is what the box allowed, and it probably absorbs an error the model lacks.
* **not significant**: a base parameter whose σ (σ̂·sqrt(diag((JᵀJ)⁺))) exceeds its estimate's
  distance from the start; the data cannot tell it from zero deviation.
* **correlated**: base parameters whose estimates correlate beyond ``CORRELATION_LIMIT``.
* **not identifiable / only combined**: parameters without effect, or determined only with others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bench.records import IdentifyRecord
from kinematics.robot import ANGLE, ParameterLayout
from kinematics.roles import COMBINED, DEPENDENT, UNIDENTIFIABLE

if TYPE_CHECKING:  # the module imports without torch: the report's readings of a solution (on_a_bound, ...)
    import torch

    from kinematics.identifiability import Identifiability

SHOWN = 8
"""At most this many names or combinations in one finding's sentence (the JSON lists them all)."""
_BOX = ParameterLayout(1)


def bound_half_width(name: str, kind: str) -> float:
    """The half-width of the default bounds of the kinematic parameter or anchor coordinate ``name`` of ``kind``
    (:meth:`kinematics.ParameterLayout.half_width`: the arm's ±5 mm, ±8°, the port's ±5 mm, a tracker's frame and
    tool ±200 mm, ±180°) in display units (mm, degrees), for reports that read the parameters from params.csv."""
    half = _BOX.half_width(name, kind)
    return math.degrees(half) if kind == ANGLE else half


BOUND_SHARE = 1e-3
"""A parameter within this share of its box's width from a bound is on the bound."""
CORRELATION_LIMIT = 0.95


def identify_records(case: int, point: str, ident: Identifiability) -> tuple[IdentifyRecord, ...]:
    """One :class:`IdentifyRecord` per parameter of ``ident``."""
    corr = ident.correlation
    base = list(ident.base)
    obs = ident.observability
    combos = ident.combinations()
    out = []
    for i, (name, kind, role) in enumerate(zip(ident.names, ident.kinds, ident.roles())):
        partners = [j for j in base if j != i and np.isfinite(corr[i, j])] if i in base else []
        j = max(partners, key=lambda k: abs(corr[i, k])) if partners else -1
        std = float(ident.std[i])
        out.append(IdentifyRecord(
            case=case, point=point, parameter=name, kind=kind, role=role, combination=combos.get(name, ""),
            std=math.degrees(std) if kind == ANGLE else std,
            max_corr=float(corr[i, j]) if j >= 0 else math.nan, max_corr_with=ident.names[j] if j >= 0 else "",
            rank=ident.rank, condition=ident.condition, o1=obs["O1"], o3=obs["O3"], sigma_mm=ident.sigma))
    return tuple(out)


@dataclass(frozen=True)
class Finding:
    """One finding about a solution: ``kind`` (``bound``, ``insignificant``, ``correlated``,
    ``unidentifiable``, ``combination``), the parameters, and the sentence for the engineer."""

    kind: str
    parameters: tuple[str, ...]
    text: str


MEANING = {
    "bound": "the fit pushed them to the box (±5 mm, ±8°): their values are what the bounds allowed, not what the "
             "arm has, and they probably absorb an error the model lacks (compliance, an encoder offset, the sensor); "
             "do not enter them one by one in a controller, and check the model before trusting them",
    "insignificant": "their estimates are smaller than their uncertainty: the data cannot tell them from the nominal; "
                     "entering them adds noise, and fixing them (--fix) costs little accuracy",
    "correlated": "their estimates move together: only their combination is determined, so the calibrated table "
                  "reproduces the measurements as a whole, but a single value of it means little and must not be "
                  "changed alone",
    "unidentifiable": "they have no effect on these measurements: their values are the start's (nominal), not "
                      "calibrated",
    "combination": "they enter only together with others (listed); the table holds one arbitrary split of that "
                   "combination, right for the measured quantity, not for the parameters one by one",
}


def on_a_bound(x, lower, upper):
    """``(p,)`` bool: within :data:`BOUND_SHARE` of the box's width from a bound; tensors or numpy arrays
    ``x, lower, upper: (p,)`` (a box of zero width: on the bound)."""
    width = upper - lower
    return ((x - lower) <= BOUND_SHARE * width) | ((upper - x) <= BOUND_SHARE * width)


def insignificant(role: str, std: float, change: float) -> bool:
    """A parameter the data do estimate (a base one) whose σ exceeds its change from the start."""
    return role not in (UNIDENTIFIABLE, DEPENDENT) and std > change


def solution_warnings(ident: Identifiability, x: torch.Tensor, x0: torch.Tensor, lower: torch.Tensor,
                      upper: torch.Tensor) -> list[Finding]:
    """What an engineer must know of the solution ``x: (p,)`` (started at ``x0``, box ``lower, upper``)
    given ``ident``, the identifiability at ``x`` with the noise of its residuals."""
    names, roles = ident.names, ident.roles()
    found = []
    bound = tuple(n for n, b in zip(names, on_a_bound(x, lower, upper).tolist()) if b)
    if bound:
        found.append(Finding("bound", bound, f"{len(bound)} of {len(names)} parameters on a bound "
                                             f"({listing(bound)}): {MEANING['bound']}"))
    change = (x - x0).abs().numpy()
    weak = tuple(n for i, n in enumerate(names) if insignificant(roles[i], float(ident.std[i]), float(change[i])))
    if weak:
        found.append(Finding("insignificant", weak, f"σ exceeds the estimate for {len(weak)} parameters "
                                                    f"({listing(weak)}): {MEANING['insignificant']}"))
    pairs = ident.correlated_pairs(CORRELATION_LIMIT)
    if pairs:
        shown = listing([f"{a}~{b} {c:+.3f}" for a, b, c in pairs])
        found.append(Finding("correlated", tuple(sorted({n for a, b, _ in pairs for n in (a, b)})),
                             f"correlations above {CORRELATION_LIMIT} ({shown}): {MEANING['correlated']}"))
    lost = tuple(n for n, r in zip(names, roles) if r == UNIDENTIFIABLE)
    if lost:
        found.append(Finding("unidentifiable", lost, f"not identifiable: {listing(lost)}: "
                                                     f"{MEANING['unidentifiable']}"))
    combos = ident.combinations()
    if combos:
        combined = tuple(n for n, r in zip(names, roles) if r in (COMBINED, DEPENDENT))
        shortest = sorted(combos.items(), key=lambda item: len(item[1]))
        found.append(Finding("combination", combined, f"{len(combined)} parameters only as combinations ("
                             + listing([f"{k} := {v}" for k, v in shortest], "; ") + f"): {MEANING['combination']}"))
    return found


def listing(items, separator: str = ", ") -> str:
    """The first :data:`SHOWN` of ``items`` and how many more."""
    items = list(items)
    more = f"{separator}and {len(items) - SHOWN} more" if len(items) > SHOWN else ""
    return separator.join(items[:SHOWN]) + more


@dataclass(frozen=True)
class Analysis:
    """``calbench identify``: the identifiability at the start and at a solution of one pose set."""

    rows: int
    start: Identifiability
    solution: Identifiability
    x: torch.Tensor
    warnings: tuple[Finding, ...]
    method: str
    status: str

    def describe(self) -> dict:
        return {"rows": self.rows, "method": self.method, "status": self.status, "start": self.start.describe(),
                "solution": self.solution.describe(),
                "warnings": [{"kind": w.kind, "parameters": list(w.parameters), "text": w.text}
                             for w in self.warnings]}

    def text(self, title: str) -> str:
        parts = [self.start.text(f"{title}: at the start (nominal DH, port fitted)"), "",
                 self.solution.text(f"{title}: at the solution of {self.method} ({self.status})")]
        if self.warnings:
            parts += ["", "warnings:"] + [f"- {w.text}" for w in self.warnings]
        return "\n".join(parts)


def analyse_poses(model, spec: str, stop, seed: int, limits) -> Analysis:
    """Fits ``spec`` on ``model`` (a measurement model: :class:`~kinematics.CableModel` or one with
    extensions) from the nominal start (as a case does) and analyses both points."""
    # deferred: the reports read identify's names and limits without torch; the analysis loads the solver
    from kinematics.identifiability import model_identifiability
    from optimizers import Problem, make
    from optimizers.run import run_one

    x0 = model.start()
    problem = Problem.from_model(model, x0)
    outcome = run_one(make(spec), problem, stop, seed, limits)
    if not outcome.usable or outcome.result is None:
        raise ValueError(f"{spec} {outcome.status}: {outcome.message}")
    x = outcome.result.x
    at_solution = model_identifiability(model, x, with_residuals=True)
    found = solution_warnings(at_solution, x, x0, problem.lower, problem.upper)
    return Analysis(len(model.poses), model_identifiability(model, x0), at_solution, x, tuple(found), spec,
                    outcome.status)
