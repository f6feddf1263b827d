"""What a set of measurements can tell about the parameters: rank, base parameters, observability,
uncertainty.

:func:`analyse` reads the Jacobian ``J: (m, p)`` of a measurement model at one parameter point
(the nominal, or a solution) and returns an :class:`Identifiability`:

* **Scaling.** Lengths are in mm and angles in radians, so ``J``'s columns are first scaled by
  each parameter's expected range (``scale: (p,)``, by default the half-widths of the search box,
  :meth:`kinematics.robot.ParameterLayout.search_bounds`: those of the bounds, ±5 mm / ±8° / ±5 mm, but
  on a tracker's frame and tool, whose bounds are ±200 mm, ±180° and which are scaled as the arm's):
  ``J_s = J·diag(scale)``. This is the parameter-range scaling of
  Hollerbach & Wampler (1996); the singular values of ``J_s`` are then mm of residual (in the
  ``√m``-summed sense) per full-range move, and the condition number compares like with like.
* **Rank and base parameters**, by QR with column pivoting of ``J_s`` (LAPACK ``geqp3`` through
  ``scipy.linalg.qr``, the way FIGAROH computes base parameters): ``J_s Π = Q R``; the numerical
  rank ``r`` is the number of ``|R_kk| > tolerance·|R_00|`` (``QR_TOLERANCE = 1e-8``, FIGAROH's
  ``tol_qr``). The first ``r`` pivoted columns are the *base* (independent) parameters; every
  other column is, to that tolerance, a combination of them, ``J_dep = J_base β`` with
  ``β = R₁₁⁻¹ R₁₂``. The base parameter that the data estimate is ``x_i + Σ_j β_ij x_j`` over the
  dependent ``j``, written out in parameter names by :meth:`Identifiability.combinations`
  (``β`` in physical units). A dependent parameter with ``β = 0`` has no effect at all
  (*unidentifiable*, e.g. ``δα6`` for a flange point on the last axis); one with ``β ≠ 0``
  enters only through a combination (*combination*, e.g. ``PEz`` with ``δd1``). Which member
  of a combination is called the base one is the pivoting's choice (the larger column).
* **Observability indices** over the base columns' singular values ``σ_1 ≥ … ≥ σ_r`` (Sun &
  Hollerbach 2008, "Observability index selection for robot calibration"): O1 = ``(σ_1⋯σ_r)^(1/r)
  / √m`` (Borm & Menq 1991), O2 = ``σ_r / σ_1`` (the inverse condition number, Driels & Pathre
  1990), O3 = ``σ_r`` (Nahvi, Hollerbach & Hayward 1994), O4 = ``σ_r² / σ_1`` (the noise
  amplification index, Nahvi & Hollerbach 1996). Larger is better for all four.
* **Uncertainty.** ``σ̂² = ||r||² / (m − r)`` from the residuals at the point (a solution), and
  ``Cov = σ̂² (JᵀJ)⁺``, the pseudo-inverse truncated at rank ``r`` and taken in the scaled
  coordinates (the minimum-norm gauge in units of the parameter ranges), then scaled back.
  Without residuals (the nominal point, where the residuals are the model's misfit, not noise)
  ``σ̂ = 1`` mm: the standard deviations are then per mm of measurement noise. The correlation
  matrix is ``Cov_ij / (std_i std_j)``, NaN for a parameter of zero variance. Two members of an
  exact combination show a correlation of ±1: only their combination is known.

``J`` comes from the measurement model (``CableModel.jacobian``, ``PositionModel.jacobian``),
so nothing here is specific to a robot or an instrument. Shapes: ``J: (m, p)``, ``r: (m,)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch

from kinematics.robot import ANGLE
from kinematics.roles import BASE, COMBINED, DEPENDENT, ROLES, UNIDENTIFIABLE  # noqa: F401  (its names)

QR_TOLERANCE = 1e-8
"""Relative tolerance on ``|R_kk| / |R_00|`` for the numerical rank (FIGAROH's default ``tol_qr``)."""
COEFFICIENT_TOLERANCE = 1e-6
"""A scaled combination coefficient ``|β_ij|`` below this is zero (dropped from the combination)."""


@dataclass(frozen=True)
class Identifiability:
    """The identifiability of ``p`` parameters from ``m`` measurements at one point (:func:`analyse`).

    ``scale: (p,)`` the column scaling; ``singular_values: (p,)`` of the scaled Jacobian,
    descending; ``base`` and ``dependent`` parameter indices (ascending); ``beta: (r, p − r)``
    the physical combination coefficients (rows: ``base``, columns: ``dependent``);
    ``covariance: (p, p)`` physical units (mm, rad); ``sigma`` the residual noise (mm) behind it,
    ``sigma_estimated`` whether it was estimated from residuals (else 1 mm); ``row_basis: (p, r)``
    an orthonormal basis of the scaled Jacobian's row space (the directions the data see).
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    rows: int
    scale: np.ndarray
    singular_values: np.ndarray
    base: tuple[int, ...]
    dependent: tuple[int, ...]
    beta: np.ndarray
    beta_scaled: np.ndarray
    covariance: np.ndarray
    sigma: float
    sigma_estimated: bool
    base_singular_values: np.ndarray
    row_basis: np.ndarray

    @property
    def p(self) -> int:
        return len(self.names)

    @property
    def rank(self) -> int:
        return len(self.base)

    @property
    def std(self) -> np.ndarray:
        """``(p,)`` standard deviations, mm and rad: ``σ̂·sqrt(diag((JᵀJ)⁺))``."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    @property
    def correlation(self) -> np.ndarray:
        """``(p, p)`` correlation of the estimates; NaN in the rows and columns of unidentifiable
        parameters (their variance is zero up to rounding, so any correlation would be noise)."""
        std = self.std
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = np.clip(self.covariance / np.outer(std, std), -1.0, 1.0)
        lost = np.array([role == UNIDENTIFIABLE for role in self.roles()])
        corr[lost, :] = np.nan
        corr[:, lost] = np.nan
        return corr

    @property
    def condition(self) -> float:
        """Condition number of the base columns (scaled), ``σ_1 / σ_r``."""
        sv = self.base_singular_values
        return float(sv[0] / sv[-1]) if len(sv) and sv[-1] > 0 else math.inf

    @property
    def observability(self) -> dict[str, float]:
        """O1–O4 of the base columns (module docstring)."""
        sv = self.base_singular_values
        if not len(sv) or sv[-1] <= 0:
            return {"O1": 0.0, "O2": 0.0, "O3": 0.0, "O4": 0.0}
        return {"O1": float(np.exp(np.log(sv).mean()) / math.sqrt(self.rows)), "O2": float(sv[-1] / sv[0]),
                "O3": float(sv[-1]), "O4": float(sv[-1] ** 2 / sv[0])}

    def roles(self) -> tuple[str, ...]:
        """One of :data:`ROLES` per parameter."""
        active = np.abs(self.beta_scaled) > COEFFICIENT_TOLERANCE  # (r, p − r)
        role = [""] * self.p
        for row, i in enumerate(self.base):
            role[i] = COMBINED if active[row].any() else BASE
        for column, j in enumerate(self.dependent):
            role[j] = DEPENDENT if active[:, column].any() else UNIDENTIFIABLE
        return tuple(role)

    def combinations(self, digits: int = 4) -> dict[str, str]:
        """Base parameter name → the combination it stands for (only those that absorb others),
        e.g. ``"dd1 + 1·PEz"``; coefficients in mm/mm, mm/rad, rad/mm as the names' units are."""
        active = np.abs(self.beta_scaled) > COEFFICIENT_TOLERANCE
        out = {}
        for row, i in enumerate(self.base):
            terms = [self.names[i]]
            for column, j in enumerate(self.dependent):
                if active[row, column]:
                    c = float(self.beta[row, column])
                    terms.append(f"{'−' if c < 0 else '+'} {abs(c):.{digits}g}·{self.names[j]}")
            if len(terms) > 1:
                out[self.names[i]] = " ".join(terms)
        return out

    def correlated_pairs(self, threshold: float = 0.95) -> list[tuple[str, str, float]]:
        """Pairs of base parameters whose estimates correlate beyond ``threshold`` (absolute value),
        strongest first. Members of exact combinations are not listed: :meth:`combinations` says it."""
        corr = self.correlation
        base = sorted(self.base)
        pairs = [(self.names[i], self.names[j], float(corr[i, j])) for a, i in enumerate(base) for j in base[a + 1:]
                 if np.isfinite(corr[i, j]) and abs(corr[i, j]) > threshold]
        return sorted(pairs, key=lambda pair: -abs(pair[2]))

    def describe(self) -> dict:
        """Plain data (JSON): rank, indices, base parameters and their combinations, per-parameter
        role and standard deviation (display units: mm and degrees)."""
        std = self.std
        display = [math.degrees(s) if k == ANGLE else s for s, k in zip(std.tolist(), self.kinds)]
        roles = self.roles()
        return {
            "rows": self.rows, "parameters": self.p, "rank": self.rank,
            "rank_tolerance": QR_TOLERANCE, "condition": self.condition, **self.observability,
            "sigma_mm": self.sigma, "sigma_estimated": self.sigma_estimated,
            "singular_values": self.singular_values.tolist(),
            "base": [self.names[i] for i in self.base],
            "unidentifiable": [n for n, r in zip(self.names, roles) if r == UNIDENTIFIABLE],
            "combinations": self.combinations(),
            "per_parameter": [{"name": n, "role": r, "std": s} for n, r, s in zip(self.names, roles, display)],
            "correlated_pairs": [{"a": a, "b": b, "correlation": c} for a, b, c in self.correlated_pairs()],
        }

    def text(self, title: str = "") -> str:
        """The analysis for a person: rank, indices, combinations, then one line per parameter."""
        obs = self.observability
        lines = [title] if title else []
        lines.append(f"rank {self.rank} of {self.p} parameters from {self.rows} measurements "
                     f"(QR with column pivoting, |R_kk| > {QR_TOLERANCE:g}·|R_00|, columns scaled by the bounds)")
        lines.append(f"condition number {self.condition:.4g}; O1 {obs['O1']:.4g}, O2 {obs['O2']:.4g}, "
                     f"O3 {obs['O3']:.4g} mm, O4 {obs['O4']:.4g} mm")
        lines.append("singular values (scaled, mm): " + " ".join(f"{v:.3g}" for v in self.singular_values))
        roles = self.roles()
        lost = [n for n, r in zip(self.names, roles) if r == UNIDENTIFIABLE]
        lines.append(f"unidentifiable (no effect on the measurements): {', '.join(lost) or 'none'}")
        combos = self.combinations()
        if combos:
            lines.append("estimable only as combinations (base parameter = what the data determine):")
            lines += [f"  {name} := {combo}" for name, combo in combos.items()]
        unit = f"mm of noise σ̂ = {self.sigma:.4g} mm" if self.sigma_estimated else "mm of measurement noise"
        lines.append(f"per parameter (std = σ̂·sqrt(diag((JᵀJ)⁺)), mm or degrees, per {unit}):")
        std = self.std
        for i, (name, kind, role) in enumerate(zip(self.names, self.kinds, roles)):
            s = math.degrees(std[i]) if kind == ANGLE else std[i]
            lines.append(f"  {name:<9} {role:<19} std {s:.4g}{'°' if kind == ANGLE else ' mm'}")
        pairs = self.correlated_pairs()
        if pairs:
            lines.append("correlations above 0.95 among base parameters: "
                         + ", ".join(f"{a}~{b} {c:+.3f}" for a, b, c in pairs))
        return "\n".join(lines)


def analyse(jacobian: torch.Tensor, names: tuple[str, ...], kinds: tuple[str, ...], scale: torch.Tensor,
            residuals: torch.Tensor | None = None, tolerance: float = QR_TOLERANCE) -> Identifiability:
    """The identifiability of ``J: (m, p)`` with column scaling ``scale: (p,)`` (module docstring);
    ``residuals: (m,)`` at the same point give the noise estimate (else ``σ̂ = 1`` mm)."""
    jac = jacobian.detach().to(torch.float64).cpu().numpy()
    m, p = jac.shape
    if len(names) != p or len(kinds) != p or scale.shape != (p,):
        raise ValueError(f"a Jacobian of {p} columns needs {p} names, kinds and scales")
    if not np.isfinite(jac).all():
        raise ValueError("the Jacobian holds non-finite values")
    s = scale.detach().to(torch.float64).cpu().numpy()
    scaled = jac * s  # (m, p)
    _, r_factor, pivots = scipy.linalg.qr(scaled, mode="economic", pivoting=True)  # (k, p), (p,)
    diagonal = np.abs(np.diag(r_factor))
    rank = int((diagonal > tolerance * diagonal[0]).sum()) if diagonal.size and diagonal[0] > 0 else 0
    independent, dependent = pivots[:rank], pivots[rank:]
    beta_scaled = scipy.linalg.solve_triangular(r_factor[:rank, :rank], r_factor[:rank, rank:]) if rank else \
        np.zeros((0, p))  # (r, p − r)
    order = np.argsort(independent)  # report in parameter order
    dep_order = np.argsort(dependent)
    independent, dependent = independent[order], dependent[dep_order]
    beta_scaled = beta_scaled[order][:, dep_order]
    beta = beta_scaled * s[independent][:, None] / s[dependent][None, :]  # physical: J_dep = J_base β
    _, sv, vt = np.linalg.svd(scaled, full_matrices=False)  # (k,), (k, p)
    full_sv = np.zeros(p)
    full_sv[: len(sv)] = sv
    base_sv = np.linalg.svd(scaled[:, independent], compute_uv=False) if rank else np.zeros(0)
    if residuals is not None and m > rank:
        res = residuals.detach().to(torch.float64).cpu().numpy()
        sigma, estimated = float(np.sqrt(np.square(res).sum() / (m - rank))), True
    else:
        sigma, estimated = 1.0, False
    v_r = vt[:rank].T / sv[:rank]  # (p, r)
    covariance = sigma**2 * (v_r @ v_r.T) * np.outer(s, s)  # (p, p), physical units
    return Identifiability(tuple(names), tuple(kinds), m, s, full_sv, tuple(int(i) for i in independent),
                           tuple(int(j) for j in dependent), beta, beta_scaled, covariance, sigma, estimated, base_sv,
                           vt[:rank].T.copy())


def model_identifiability(model, x: torch.Tensor, scale: torch.Tensor | None = None,
                          with_residuals: bool = False, free: tuple[bool, ...] | None = None) -> Identifiability:
    """:func:`analyse` of a measurement model (``layout``, ``jacobian``, ``residuals``) at ``x: (p,)``;
    ``scale`` defaults to the half-widths of the layout's search box (module docstring); ``with_residuals``
    estimates the noise from the residuals at ``x`` (do so at a solution, not at the nominal); ``free: (p,)``
    analyses only those columns (the parameters a masked problem estimates)."""
    if scale is None:
        scale = model.layout.search_scale(x)
    jac = model.jacobian(x[None])[0]  # (m, p)
    residuals = model.residuals(x[None])[0] if with_residuals else None
    if free is None:
        return analyse(jac, model.layout.names, model.layout.kinds, scale, residuals)
    columns = [i for i, f in enumerate(free) if f]
    return analyse(jac[:, columns], tuple(model.layout.names[i] for i in columns),
                   tuple(model.layout.kinds[i] for i in columns), scale[columns], residuals)
