"""``calibrate --regularize λ``: which parameters the prior holds toward the nominal, and the effect it had.

:mod:`optimizers.regularize` appends the prior rows ``√λ·(x_j − x̄_j)/s_j`` to a problem; the bench chooses the
parameters ``j`` (:func:`regularized_parameters`): **the robot's own geometry**, whose nominal the robot file gives
(DH deviations; a chain's MDH, Hayati or joint-origin parameters), and not the measurement setup, whose start is a
pre-fit or a convention rather than a nominal: the cable port (pre-fitted to the lengths), the tracker's base frame
(pre-fitted), the reflector's tool point (``--tool``, or zero where the marker's place is unknown), and the
measurement-model extensions (session offsets, drift, scale, compliance). FIGAROH regularises the same way, the
kinematic parameters without the base and tool frames. Fixed parameters (``--params``, ``--fix``) take no rows.

The effect (:class:`RegularizationEffect`, calibration.json's ``regularization``, and the command's summary): the
same calibration fitted without the prior, on the same rows and folds, set beside the regularised one: the
held-out RMSE (the hold-out's, or the folds' pooled: plain residuals, never the prior rows), the parameters'
distance from the nominal (the scaled norm ``‖(x_R − x̄_R)/s_R‖``, and the largest length and angle deviation)
and the condition number of each fit's normal matrix at its solution in the prior's scaled coordinates
(:func:`optimizers.regularize.normal_condition`: ``JᵀJ`` against ``JᵀJ + λS⁻²``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from kinematics import ParameterLayout
from optimizers import ParameterMask, Problem
from optimizers.regularize import SCALES, Tikhonov, normal_condition

FRAME_PREFIXES = ("base_", "tool_")
"""The parameter groups of the measurement setup's frames (:mod:`kinematics.chain`): never regularised."""


def regularized_parameters(layout: ParameterLayout, mask: ParameterMask) -> torch.Tensor:
    """``(free,)`` bool over the free parameters of ``mask``: those the prior holds (module docstring)."""
    robot = [j < layout.n_kinematic and not layout.names[j].startswith(FRAME_PREFIXES) for j in range(layout.size)]
    return torch.tensor([robot[j] for j in mask.free_indices], dtype=torch.bool)


def distance_from_nominal(x: torch.Tensor, nominal: torch.Tensor, layout: ParameterLayout,
                          mask: ParameterMask) -> dict:
    """How far the calibrated ``x: (p,)`` lies from the ``nominal: (p,)`` over the regularised parameters: the
    scaled norm ``‖(x_R − x̄_R)/s_R‖`` (:data:`optimizers.regularize.SCALES`), the largest length deviation (mm)
    and the largest angle deviation (degrees)."""
    free = torch.tensor(list(mask.free_indices), dtype=torch.long)
    chosen = free[regularized_parameters(layout, mask)].tolist()
    delta = [(layout.kinds[j], float(x[j] - nominal[j])) for j in chosen]
    scaled = math.sqrt(sum((value / SCALES[kind]) ** 2 for kind, value in delta))
    lengths = [abs(value) for kind, value in delta if kind != "angle"]
    angles = [abs(value) for kind, value in delta if kind == "angle"]
    return {"scaled_norm": scaled, "max_length_mm": max(lengths, default=0.0),
            "max_angle_deg": math.degrees(max(angles, default=0.0)), "parameters": len(chosen)}


def condition(problem: Problem, x_free: torch.Tensor) -> float | None:
    """The condition number of ``problem``'s normal matrix at its solution ``x_free: (free,)`` (``None`` when
    singular: JSON has no infinity); the problem's own functions, its counters untouched."""
    jac = problem.jacobian_fn(x_free[None]) if problem.jacobian_fn is not None else None
    if jac is None:
        return None
    value = normal_condition(jac[0].detach(), problem.kinds)
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class RegularizationEffect:
    """The regularised fit (``weight`` λ) beside the same fit without the prior: for each, ``after`` (the held-out
    metrics, mm, as calibration.json's ``after``), ``distance`` (:func:`distance_from_nominal`) and ``condition``
    (the normal matrix's, ``None`` where singular)."""

    weight: float
    regularized: dict
    plain: dict

    def describe(self) -> dict:
        """calibration.json's ``regularization``."""
        return {**Tikhonov(self.weight).describe(), "with": self.regularized, "without": self.plain,
                "held_out_rmse_change_mm": self.regularized["after"]["rmse"] - self.plain["after"]["rmse"]}

    def words(self, evaluated_on: str) -> str:
        """One line for the command's output."""
        def shown(fit: dict) -> str:
            cond = "singular" if fit["condition"] is None else f"{fit['condition']:.3g}"
            d = fit["distance"]
            return (f"RMSE {fit['after']['rmse']:.4f} mm, distance from the nominal {d['scaled_norm']:.3g} (max "
                    f"{d['max_length_mm']:.3g} mm, {d['max_angle_deg']:.3g}°), condition {cond}")

        return (f"--regularize {self.weight:g} ({evaluated_on}): with it {shown(self.regularized)}; without it "
                f"{shown(self.plain)}")


def fit_summary(after: dict, distance: dict, condition_number: float | None) -> dict:
    """One side of :class:`RegularizationEffect`."""
    return {"after": after, "distance": distance, "condition": condition_number}
