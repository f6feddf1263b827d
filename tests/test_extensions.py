"""Measurement-model extensions (kinematics.extensions) and calbench diagnose (bench.tasks.diagnose).

Each extension recovers its own planted effect on noise-free synthetic data, and leaves the
plain model's fit unchanged when the effect is absent; diagnose finds a planted per-session
offset in a file without a session column.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import Dataset, detect_sessions, load_dataset
from bench.experiment.case_models import case_models
from bench.reporting.report import diagnosis_lines
from bench.tasks.diagnose import ONLY_INSIDE, choose, diagnose, fit
from kinematics import IRB120, DHTable, PoseSet
from kinematics.extensions import ExtendedCableModel, RowContext, parse_model
from kinematics.fk import CandidateTerms, point_kernel
from kinematics.jacobian import batched_jacobian
from kinematics.simulate import random_joint_angles, random_truth
from kinematics.truth import aligned_rmse
from optimizers.testing import WIDE_RANGES_DEG

ROWS, SESSION_ROWS = 240, 20


def planted(names: tuple[str, ...], values: dict[str, float], sessions: bool = True) -> tuple[Dataset, torch.Tensor]:
    """Noise-free readings of a random IRB 120 on wide-range poses in sessions of 20 consecutive rows,
    made by the extended model itself with the true DH deviations, port and ``values`` (by name)."""
    generator = torch.Generator().manual_seed(5)
    truth = random_truth(IRB120, generator)
    q = random_joint_angles(ROWS, WIDE_RANGES_DEG, generator)
    groups = tuple(f"s{i // SESSION_ROWS}" for i in range(ROWS)) if sessions else ()
    data = Dataset("planted", q, torch.ones(ROWS, dtype=torch.float64), IRB120, groups=groups,
                   group_source="column" if sessions else "none")
    rows = torch.arange(ROWS)
    model = ExtendedCableModel(data.poses(), data.lengths, names, RowContext.of(data.poses(), groups, rows, ROWS))
    x = torch.cat([truth.x, torch.zeros(model.layout.size - truth.x.numel(), dtype=torch.float64)])
    for name, value in values.items():
        x[model.layout.names.index(name)] = value
    lengths = model.predicted(x[None])[0]
    return dataclasses.replace(data, lengths=lengths), x


OFFSETS = {f"offset[s{k}]": 0.3 * math.sin(1.7 * k) + 0.5 for k in range(ROWS // SESSION_ROWS)}
EFFECTS = {
    "group": OFFSETS,
    "drift": {"length_zero": 0.4, "length_drift": 0.8},
    "scale": {"length_scale": 1.5},
    "compliance": {"compliance2": math.radians(0.3), "compliance3": math.radians(-0.2)},
    "tool": {"tool_x": 3.0, "tool_y": -2.0, "tool_z": 12.0},
}


@pytest.mark.parametrize("extension", sorted(set(EFFECTS) - {"scale"}))
def test_each_extension_recovers_its_planted_effect(extension):
    data, truth = planted((extension,), EFFECTS[extension])
    everything = torch.arange(ROWS)
    plain, _ = case_models(data, everything, everything[:1])
    extended, _ = case_models(data, everything, everything[:1], f"cable+{extension}")
    _, plain_loss = fit(plain)
    x, loss = fit(extended)
    assert math.sqrt(loss) < 1e-4 < math.sqrt(plain_loss)  # the plain model cannot describe it
    if extension == "tool":  # t trades with δa6, δθ6, δd6: the attachment point itself is recovered
        assert aligned_rmse(tool_points(extended, x), tool_points(extended, truth)) < 1e-3
        return
    for name, value in EFFECTS[extension].items():
        estimate = float(x[extended.layout.names.index(name)])
        assert estimate == pytest.approx(value, abs=1e-3 * max(1.0, abs(value))), name


def tool_points(model: ExtendedCableModel, x: torch.Tensor) -> np.ndarray:
    """``(N, 3)`` the cable attachment point of ``x: (p,)`` at the model's poses, mm."""
    terms = CandidateTerms.of(model.poses.robot, x[None])
    where = model.layout.names.index("tool_x")
    px, py, pz = point_kernel(terms, model.poses.cos_theta, model.poses.sin_theta, x[None, where:where + 3])
    return torch.stack([px[0], py[0], pz[0]], dim=-1).numpy()


def test_a_length_scale_is_the_arm_scaled_and_recovered_when_the_lengths_are_known():
    """Scaling every reading by (1 + k) is scaling the whole arm and the port: the plain model fits
    it exactly with its length deviations (a gauge of the cable problem, which identify shows as a
    combination). With the DH lengths held at their truth the scale is recovered."""
    from kinematics.identifiability import model_identifiability
    from optimizers import ParameterMask, Problem
    from optimizers.bounded import solve_bounded

    data, truth = planted(("scale",), EFFECTS["scale"])
    everything = torch.arange(ROWS)
    plain, _ = case_models(data, everything, everything[:1])
    _, plain_loss = fit(plain)
    assert math.sqrt(plain_loss) < 1e-6
    extended, _ = case_models(data, everything, everything[:1], "cable+scale")
    roles = dict(zip(extended.layout.names, model_identifiability(extended, truth).roles()))
    assert roles["length_scale"] != "base"
    lengths_known = tuple(not n.startswith(("da", "dd")) for n in extended.layout.names)
    start = torch.cat([truth[:24], extended.start()[24:]])
    problem = Problem.from_model(extended, start).masked(ParameterMask(lengths_known, start))
    x, loss = solve_bounded(problem, problem.x0, ftol=1e-14, max_iter=300)
    assert math.sqrt(loss) < 1e-6
    assert float(x[problem.names.index("length_scale")]) == pytest.approx(1.5, abs=1e-4)


@pytest.mark.parametrize("extension", sorted(EFFECTS))
def test_an_absent_effect_leaves_the_plain_fit_unchanged(extension):
    """Without the effect the extended model predicts held-out rows as the plain one does, and an
    identifiable extension's parameters stay at zero (a scale or a tool offset trades with the DH
    lengths, so only their predictions are compared)."""
    data, _ = planted((), {})
    train, test = torch.arange(0, ROWS, 3), torch.tensor([i for i in range(ROWS) if i % 3])
    plain, plain_check = case_models(data, train, test)
    extended, extended_check = case_models(data, train, test, f"cable+{extension}")
    x_plain, _ = fit(plain)
    x, _ = fit(extended)
    plain_rmse = float(plain_check.residuals(x_plain[None]).square().mean().sqrt())
    extended_rmse = float(extended_check.residuals(x[None]).square().mean().sqrt())
    assert plain_rmse < 1e-5 and extended_rmse < 1e-4
    if extension not in ("scale", "tool"):
        extra = x[extended.layout.n_base:]
        assert float(extra.abs().max()) < 1e-4, dict(zip(extended.layout.names[extended.layout.n_base:],
                                                         extra.tolist()))


@pytest.mark.parametrize("spec", ["cable+scale+group+drift", "cable+tool+group", "cable+compliance+scale"])
def test_jacobians_match_autodiff(spec):
    """Closed form (length steps, a tool point) or autodiff over the geometry (compliance), for two
    points at once, on training rows and on rows of sessions without training rows (the mean)."""
    data, _ = planted((), {})
    train, check = case_models(data, torch.arange(0, 120, 2), torch.arange(1, ROWS, 7), spec)
    start = train.start()
    x = torch.stack([start, start]) + 0.1 * torch.rand(2, train.layout.size, generator=torch.Generator().manual_seed(2),
                                                       dtype=torch.float64)
    for model in (train, check):
        assert torch.allclose(model.jacobian(x), batched_jacobian(model.residuals, x), rtol=0, atol=1e-9)


def test_unseen_sessions_get_the_mean_offset():
    data, _ = planted((), {})
    train_rows = torch.arange(0, 100)  # sessions s0..s4
    _, check = case_models(data, train_rows, torch.arange(200, 240), "cable+group")
    assert (check.context.session == -1).all()
    x = torch.zeros(1, check.layout.size, dtype=torch.float64)
    x[0, 27:] = torch.arange(5, dtype=torch.float64)  # offsets 0..4 -> mean 2
    x[0, 24:27] = 1000.0
    plain = check.base.residuals(x[:, :27])
    assert torch.allclose(check.residuals(x) - plain, torch.full_like(plain, 2.0))


def test_bad_model_specs_are_refused():
    with pytest.raises(ValueError, match="unknown model extension"):
        parse_model("cable+wobble")
    with pytest.raises(ValueError, match="must start with 'cable'"):
        parse_model("tool")
    with pytest.raises(ValueError, match="twice"):
        parse_model("cable+tool+tool")


def write_sessions_file(path, offsets_mm: float) -> np.ndarray:
    """A CSV without a session column: sessions of 15 rows that share q4..q6, each with its own
    encoder offset (RobotCali-like), readings from a random true arm with 0.02 mm noise."""
    generator = torch.Generator().manual_seed(11)
    truth = random_truth(IRB120, generator)
    q = random_joint_angles(300, WIDE_RANGES_DEG, generator)
    q[:, 3:] = q[::15, 3:].repeat_interleave(15, dim=0)  # the wrist held in each session
    data = Dataset("sessions", q, torch.ones(300, dtype=torch.float64), IRB120)
    rows = torch.arange(300)
    labels = tuple(f"s{i // 15}" for i in range(300))
    model = ExtendedCableModel(data.poses(), data.lengths, ("group",), RowContext.of(data.poses(), labels, rows, 300))
    x = torch.cat([truth.x, offsets_mm * torch.randn(20, generator=generator, dtype=torch.float64)])
    lengths = model.predicted(x[None])[0] + 0.02 * torch.randn(300, generator=generator, dtype=torch.float64)
    table = np.column_stack([np.degrees(q.numpy()).round(6), lengths.numpy()])
    np.savetxt(path, table, delimiter=",", header="q1,q2,q3,q4,q5,q6,L", comments="", fmt="%.9f")
    return table


def test_diagnose_finds_a_planted_session_offset_without_a_session_column(tmp_path):
    path = tmp_path / "sessions.csv"
    write_sessions_file(path, offsets_mm=1.0)
    data = load_dataset(str(path))
    assert data.group_source == "detected" and len(set(data.groups)) == 20
    found = diagnose(data, folds=3, candidates=("cable", "cable+group", "cable+scale"))
    session = [t for t in found.tests if t.against == "session"]
    assert session and all(t.finds_structure for t in session)
    assert found.chosen == "cable+group" and found.chosen_for_protocol == "cable+group"
    by_model = {c.model: c for c in found.candidates}
    assert by_model["cable+group"].cv_rmse < 0.1 < by_model["cable"].cv_rmse
    # chosen by the session protocol: each session holds the wrist still, so the plain model's geometry soaks up
    # the offsets and transfers worse to a new session than the geometry fitted beside them
    basis = found.describe()["chosen_by"]
    assert (basis["chosen"]["score"], basis["chosen_for_protocol"]["score"]) == ("cv_rmse_grouped",
                                                                                  "session_protocol_rmse")
    assert by_model["cable+group"].cv_rmse_grouped < 0.95 * by_model["cable"].cv_rmse_grouped
    assert not by_model["cable+group"].helps_only_inside_sessions
    assert f"No candidate {ONLY_INSIDE}." in found.markdown("s")


def repeated_programme(poses: int = 15, sessions: int = 10) -> Dataset:
    """The same ``poses`` (random, wide) measured in each of ``sessions`` sessions, each with its own encoder
    offset (N(0, 0.3) mm), noise-free. The offsets minus their mean are orthogonal to the plain model's Jacobian
    (every session has the same rows), so they leave its geometry alone: a per-session offset fits the rows of
    known sessions exactly and predicts a new session no better than the plain model."""
    generator = torch.Generator().manual_seed(5)
    truth = random_truth(IRB120, generator)
    q = random_joint_angles(poses, WIDE_RANGES_DEG, generator).repeat(sessions, 1)
    n = poses * sessions
    labels = tuple(f"s{i // poses}" for i in range(n))
    data = Dataset("programme", q, torch.ones(n, dtype=torch.float64), IRB120, groups=labels, group_source="column")
    model = ExtendedCableModel(data.poses(), data.lengths, ("group",), RowContext.of(data.poses(), labels,
                                                                                     torch.arange(n), n))
    x = torch.cat([truth.x, 0.3 * torch.randn(sessions, generator=generator, dtype=torch.float64)])
    return dataclasses.replace(data, lengths=model.predicted(x[None])[0])


@pytest.fixture(scope="module")
def programme_diagnosis():
    return diagnose(repeated_programme(), folds=3, candidates=("cable", "cable+group"))


def test_an_offset_that_only_helps_inside_known_sessions_is_not_chosen(programme_diagnosis):
    found = programme_diagnosis
    plain, group = found.candidates
    assert group.cv_rmse < 0.05 * plain.cv_rmse  # random folds: the known sessions' offsets
    assert choose(list(found.candidates), "cv_rmse") == "cable+group"  # what random folds alone would choose
    assert group.cv_rmse_grouped > 0.95 * plain.cv_rmse_grouped  # a new session: no gain
    assert group.helps_only_inside_sessions and not plain.helps_only_inside_sessions
    assert found.chosen == "cable" and found.chosen_for_protocol == "cable"
    assert found.session_folds == 3 and found.session_case_size == 120
    assert all(math.isfinite(c.session_protocol_rmse) and c.cv_rmse_grouped_se > 0 for c in found.candidates)
    text = found.markdown("programme")
    assert "Only helps inside known sessions: `cable+group` (CV RMSE -100.0 % on random folds, " in text
    assert "(by the CV RMSE on 3 session folds, whole sessions held out;" in text
    assert "(by the mean validation RMSE on 10 leave-sessions-out cases of 120 rows" in text
    doc = found.describe()
    assert doc["helps_only_inside_sessions"] == ["cable+group"]
    assert doc["session_protocol"] == {"cases": 10, "case_size": 120, "split": "sessions"}
    assert [c["helps_only_inside_sessions"] for c in doc["candidates"]] == [False, True]
    assert "is among them" not in text  # and where the leave-sessions-out cases chose it after all, it says so:
    assert "`cable+group`, the experiment's choice, is among them" in dataclasses.replace(
        found, chosen_for_protocol="cable+group").markdown("programme")


def test_the_run_report_names_each_choice_s_protocol(programme_diagnosis):
    """table --diagnosis: a new diagnose.json's paragraph names the protocols and the group model's words; one
    written before them (no ``chosen_by``, its choices by random folds and random cases) reads as it did."""
    doc = programme_diagnosis.describe()
    paragraph, table = diagnosis_lines(doc)
    assert "for the paper's experiment (by the mean validation RMSE on 10 leave-sessions-out cases" in paragraph
    assert "for a calibration on all rows (by the CV RMSE on 3 session folds" in paragraph
    assert "`cable+group` only help inside known sessions" in paragraph
    assert "leave-sessions-out (mm)" in table.splitlines()[0]
    old = {k: v for k, v in doc.items() if k not in ("chosen_by", "session_protocol", "helps_only_inside_sessions")}
    paragraph, table = diagnosis_lines(old)
    assert "(the lowest mean validation RMSE on 10 cases of the protocol)" in paragraph
    assert "only help" not in paragraph and "leave-sessions-out" not in table


def test_diagnose_without_sessions_chooses_by_random_folds_and_the_paper_s_cases():
    data, _ = planted(("drift",), EFFECTS["drift"], sessions=False)
    found = diagnose(data, folds=3, candidates=("cable", "cable+drift"))
    assert found.chosen == "cable+drift" and found.chosen_for_protocol == "cable+drift"
    basis = found.describe()["chosen_by"]
    assert (basis["chosen"]["score"], basis["chosen_for_protocol"]["score"]) == ("cv_rmse", "protocol_rmse")
    assert found.session_folds == 0 and found.session_case_size is None
    assert all(math.isnan(c.session_protocol_rmse) and not c.helps_only_inside_sessions for c in found.candidates)
    text = found.markdown("planted")
    assert "session folds" not in text and "leave-sessions-out" not in text and "only helps" not in text
    assert "(by the CV RMSE on 3 random folds;" in text


def test_diagnose_command_writes_its_report(tmp_path, capsys):
    path = tmp_path / "sessions.csv"
    write_sessions_file(path, offsets_mm=1.0)
    out = tmp_path / "diag"
    assert main(["diagnose", "--data", str(path), "--folds", "3", "--candidates", "cable,cable+group",
                 "--out", str(out), "--quiet"]) == 0
    text = (out / "diagnose.md").read_text()
    assert "Kruskal–Wallis" in text and "Chosen for the paper's experiment: `cable+group`" in text
    for name in ("diagnose.json", "diagnose-order.png", "diagnose-joints.png"):
        assert (out / name).stat().st_size > 0


def test_session_detection_needs_runs():
    q = np.zeros((12, 6))
    q[:, 3] = np.repeat([1.0, 2.0, 3.0], 4)
    assert detect_sessions(q) == tuple(f"run {k}" for k in (1,) * 4 + (2,) * 4 + (3,) * 4)
    q[:, 3] = np.arange(12)  # every row its own run: no sessions
    assert detect_sessions(q) == ()


def test_session_offsets_cut_the_robotcali_new_holdout_error(robotcali_new):
    """The model-adequacy issue's bar: on RobotCali-new, calibrate with the per-session encoder zero
    (diagnose's choice for the paper's experiment) predicts the same hold-out rows at least 40 % better."""
    from bench.tasks.calibrate import calibrate
    from optimizers import StopRule

    data = load_dataset(str(robotcali_new))
    assert data.group_source == "detected" and len(set(data.groups)) == 51
    plain = calibrate(data, "lm", StopRule.relative())
    sessions = calibrate(data, "lm", StopRule.relative(), model="cable+group")
    assert sessions.after["rmse"] <= 0.6 * plain.after["rmse"], (plain.after, sessions.after)
    assert sessions.before["rmse"] == pytest.approx(plain.before["rmse"], rel=1e-12)  # the same hold-out rows
    assert any(name.startswith("offset[") for name in sessions.summary()["parameters"])


def test_diagnose_without_sessions_and_compliance_on_a_short_arm():
    """One session: no session folds (NaN), no crash; compliance needs joints 2 and 3."""
    data, _ = planted((), {}, sessions=False)
    found = diagnose(data, folds=3, candidates=("cable", "cable+drift"))
    assert all(math.isnan(c.cv_rmse_grouped) for c in found.candidates)
    assert not [t for t in found.tests if t.against == "session"]
    short = DHTable.from_degrees("2R", a=(300, 200), d=(0, 50), alpha_deg=(90, 0), theta_offset_deg=(0, 0))
    poses = PoseSet.from_angles(short, torch.zeros(5, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="joints 2 and 3"):
        ExtendedCableModel(poses, torch.ones(5, dtype=torch.float64), ("compliance",),
                           RowContext.of(poses, (), torch.arange(5), 5))
