"""Identifiability (kinematics.identifiability) against cases derived by hand.

A planar 3R arm (all α = 0, d = 0) with a distance sensor whose port lies in the arm's plane:
the flange and the port stay in the plane z = 0, so a first-order change of the flange height or
of the port height does not change any distance (the unit vector from port to flange has no z
component). Every ``d_i`` and ``α_i`` (which move the flange along z) and ``PEz`` therefore have
a zero column: 7 unidentifiable parameters. Of the 8 planar ones (a1..a3, θ1..θ3, PEx, PEy),
turning the whole arm about the base z axis together with the port leaves every distance
unchanged: ``n = (δθ1 = 1, δPEx = −PEy, δPEy = PEx)`` spans the null space among them. So the
rank is 15 − 7 − 1 = 7 and the one dependent parameter ``j`` of ``n`` enters as ``x_i − (n_i /
n_j) x_j`` in the base parameters ``i`` of ``n``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bench.data.datasets import load_dataset
from kinematics import CableModel, DHTable, ParameterLayout, PoseSet
from kinematics.identifiability import BASE, COMBINED, DEPENDENT, UNIDENTIFIABLE, analyse, model_identifiability
from kinematics.simulate import random_joint_angles

PLANAR = DHTable.from_degrees("planar 3R", a=(400, 300, 150), d=(0, 0, 0), alpha_deg=(0, 0, 0),
                              theta_offset_deg=(0, 0, 0))
PORT = (600.0, -250.0, 0.0)


def planar_model(n: int = 40) -> tuple[CableModel, torch.Tensor]:
    q = random_joint_angles(n, ((-120, 120),) * 3, torch.Generator().manual_seed(3))
    x = ParameterLayout(3).x0(torch.tensor(PORT, dtype=torch.float64))
    return CableModel(PoseSet.from_angles(PLANAR, q), torch.ones(n, dtype=torch.float64)), x  # L: no effect on J


def test_planar_3r_rank_and_base_parameters_match_the_closed_form():
    model, x = planar_model()
    ident = model_identifiability(model, x)
    names = model.layout.names
    roles = dict(zip(names, ident.roles()))
    lost = {"dd1", "dd2", "dd3", "dalpha1", "dalpha2", "dalpha3", "PEz"}
    assert ident.rank == 7
    assert {n for n, r in roles.items() if r == UNIDENTIFIABLE} == lost
    planar = ["da1", "da2", "da3", "dtheta1", "dtheta2", "dtheta3", "PEx", "PEy"]
    assert {n for n in planar if roles[n] == BASE} == {"da1", "da2", "da3", "dtheta2", "dtheta3"}
    null = {"dtheta1": 1.0, "PEx": -PORT[1], "PEy": PORT[0]}  # rotation about the base z axis
    dependent = [n for n in null if roles[n] == DEPENDENT]
    assert len(dependent) == 1 and all(roles[n] == COMBINED for n in null if n not in dependent)
    j = dependent[0]
    column = ident.dependent.index(names.index(j))
    for i in (n for n in null if n != j):
        row = ident.base.index(names.index(i))
        assert ident.beta[row, column] == pytest.approx(-null[i] / null[j], rel=1e-9)
    combo = ident.combinations()
    assert all(j in combo[i] for i in null if i != j)


def test_planar_3r_covariance_and_correlation():
    """Exact combination members correlate at ±1 (only their sum is known); the pinv covariance
    has the null direction removed: ``Cov · n = 0``."""
    model, x = planar_model()
    ident = model_identifiability(model, x)
    names = model.layout.names
    n = np.zeros(len(names))
    n[names.index("dtheta1")], n[names.index("PEx")], n[names.index("PEy")] = 1.0, -PORT[1], PORT[0]
    scale = ident.scale
    n_scaled = n / scale  # null vector in the scaled coordinates
    assert np.abs((ident.covariance / np.outer(scale, scale)) @ n_scaled).max() < 1e-9 * np.abs(ident.covariance).max()
    assert ident.std[names.index("dalpha1")] == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(ident.correlation[names.index("dd1"), names.index("da1")])


def test_noise_estimate_scales_the_standard_deviations():
    model, x = planar_model()
    jac = model.jacobian(x[None])[0]
    scale = torch.ones(len(x), dtype=torch.float64)
    unit = analyse(jac, model.layout.names, model.layout.kinds, scale)
    residuals = torch.full((jac.shape[0],), 0.1, dtype=torch.float64)
    noisy = analyse(jac, model.layout.names, model.layout.kinds, scale, residuals)
    sigma = math.sqrt(jac.shape[0] * 0.01 / (jac.shape[0] - 7))
    assert noisy.sigma == pytest.approx(sigma) and not unit.sigma_estimated
    assert noisy.std == pytest.approx(sigma * unit.std, rel=1e-12)


def test_irb120_cable_rank_and_known_dependencies(robotcali_new):
    dataset = load_dataset(robotcali_new)
    """On the real poses at the nominal: δα6 and δθ6 (flange on the last axis, a6 = 0) have no
    effect; δd1 trades with the port height, δd2 with δd3 (parallel z axes), δθ1 with the port
    turned about the base z axis."""
    model = CableModel(dataset.poses(), dataset.lengths)
    ident = model_identifiability(model, model.start())
    roles = dict(zip(model.layout.names, ident.roles()))
    assert ident.rank == 20
    assert {n for n, r in roles.items() if r == UNIDENTIFIABLE} == {"dalpha6", "dtheta6"}
    combos = " ; ".join(f"{k} = {v}" for k, v in ident.combinations().items())
    for pair in (("dd1", "PEz"), ("dd2", "dd3"), ("dtheta1", "PEx")):
        assert any(pair[0] in c and pair[1] in c for c in combos.split(" ; ")), (pair, combos)
    assert ident.observability["O3"] > 0 and ident.condition > 1e3


def test_a_zero_jacobian_has_rank_zero():
    jac = torch.zeros(10, 3, dtype=torch.float64)
    ident = analyse(jac, ("a", "b", "c"), ("length",) * 3, torch.ones(3, dtype=torch.float64))
    assert ident.rank == 0 and set(ident.roles()) == {UNIDENTIFIABLE}
    assert ident.observability["O1"] == 0.0 and math.isinf(ident.condition)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="names"):
        analyse(torch.ones(4, 2, dtype=torch.float64), ("a",), ("length",), torch.ones(2))
    with pytest.raises(ValueError, match="non-finite"):
        analyse(torch.full((4, 1), math.nan), ("a",), ("length",), torch.ones(1))


def test_identify_records_are_recomputable_from_the_run_folder(tmp_path):
    """identify.csv's optimum rows follow from optimum.csv's point and cases.csv's training rows."""
    import pandas as pd

    from bench.cli.main import main
    from bench.data.datasets import synthetic_dataset

    out = tmp_path / "run"
    assert main(["run", "--methods", "lm", "--cases", "2", "--out", str(out), "--quiet"]) == 0
    optimum = pd.read_csv(out / "optimum.csv").set_index("case")
    cases = pd.read_csv(out / "cases.csv")
    identify = pd.read_csv(out / "identify.csv", keep_default_na=False, na_values=[""])
    data = synthetic_dataset()
    for case in (0, 1):
        rows = torch.tensor(cases[(cases.case == case) & (cases.role == "train")]["sample"].to_numpy())
        model = CableModel(data.poses(rows), data.lengths[rows])
        x = model.layout.from_display(torch.tensor(optimum.loc[case, list(model.layout.names)].to_numpy(float)))
        ident = model_identifiability(model, x, with_residuals=True)
        written = identify[(identify.case == case) & (identify.point == "optimum")].set_index("parameter")
        assert int(written["rank"].iloc[0]) == ident.rank
        std = [math.degrees(s) if k == "angle" else s for s, k in zip(ident.std, model.layout.kinds)]
        a = written.loc[list(model.layout.names), "std"].to_numpy(float)
        # the pseudo-inverse in near-null directions carries rounding of order eps·cond² (cond ~1e7 here)
        bad = ~np.isclose(a, std, rtol=1e-3, atol=1e-6)
        assert not bad.any(), (case, [(n, u, v) for n, u, v, b in zip(model.layout.names, a, std, bad) if b])
