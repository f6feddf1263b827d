"""The scenario registry: listing, --scenario on the commands, the synthetic variants, and the suite run."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import synthetic_dataset
from bench.data.scenarios import Scenario, ScenarioError, lookup, register_scenario, scenarios, select

BUILT_INS = ("robotcali-new", "robotcali-130", "synthetic-low", "synthetic", "synthetic-high", "synthetic-outliers",
             "irb120-tracker", "irb120-pose", "ur5-hayati", "ur5-dh", "arm7-urdf")
# the sessions companion is test_protocol_splits's; the box study (and its wide-box companion) runs on each
QUICK = ["--cases", "2", "--methods", "lm,amlm,ekf", "--rankings", "", "--no-sessions", "--quiet"]


def test_scenarios_lists_every_built_in_on_one_line(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    for name in BUILT_INS:
        (line,) = [line for line in lines if line.split()[:1] == [name]]
        assert "not found" not in line  # the shared data are beside the checkout
    assert set(BUILT_INS) <= set(scenarios())


@pytest.mark.parametrize("name", [name if name == "synthetic" else pytest.param(name, marks=pytest.mark.slow)
                                  for name in BUILT_INS])  # one in the README's quick test command
def test_table_completes_on_each_built_in(name, tmp_path):
    out = tmp_path / name
    assert main(["table", "--scenario", name, *QUICK, "--out", str(out)]) == 0
    records = pd.read_csv(out / "records.csv")
    assert set(records["method"]) == {"before", "lm", "amlm", "ekf"}
    assert (records["status"] != "failed").all()
    paper_experiment = lookup(name).robot == "irb120" and lookup(name).model == "cable"  # Tables 5-7 beside the paper
    assert ("### Beside the paper's Table 6" in (out / "report.md").read_text()) == paper_experiment
    assert json.loads((out / "env.json").read_text())["data"]["name"] == (
        "synthetic" if name == "synthetic" else Path(lookup(name).data).stem if not lookup(name).is_synthetic
        else name)


PARALLEL_PAIR = ("da2", "da3", "dd2", "dd3", "dd4")
"""The lengths of the UR5's links between its parallel axes (Hayati has no dd2, dd3)."""


def test_on_the_parallel_axes_hayati_reaches_the_noise_floor_and_dh_does_not():
    """The UR5's axes 2-3-4 are parallel and the true arm tilts them (Hayati's β, 0.2° sigma). LM in Hayati's
    parameterisation reaches the noise floor (validation RMSE ≈ σ·sqrt(1 + p/n), the position error a fraction of
    a millimetre); in standard DH the tilt needs d2, d3 of metres, so the best fit the box allows (the reference
    optimum) presses on the ±5 mm bounds and LM stays at twice the noise, and d2, d3, d4 enter only as their sum
    (rank two lower at the nominal)."""
    from bench.experiment.cells import before_cell, method_cell, setup_case
    from bench.experiment.protocol import Protocol, make_cases
    from kinematics.identifiability import model_identifiability

    found = {}
    for name in ("ur5-hayati", "ur5-dh"):
        dataset = lookup(name).dataset(seed=0)
        protocol = Protocol()
        cases = make_cases(len(dataset), protocol)[:4]
        cells = [method_cell(dataset, case, "lm", protocol) for case in cases]
        optima = [before_cell(dataset, case, protocol).optimum for case in cases]  # the best the box allows
        setup = setup_case(dataset, cases[0])
        start = model_identifiability(setup.train, setup.problem.x0).describe()
        found[name] = {
            "rmse": float(pd.Series([c.record.rmse for c in cells]).median()),
            "aligned": float(pd.Series([c.record.pos_err_aligned_mm for c in cells]).median()),
            "rank": start["rank"], "combinations": start["combinations"],
            "at_bound": sum(any(abs(v) >= 5.0 - 1e-6 for k, v in optimum.values.items() if k in PARALLEL_PAIR)
                            for optimum in optima),
        }
    noise = lookup("ur5-hayati").noise_mm
    hayati, dh = found["ur5-hayati"], found["ur5-dh"]
    assert hayati["rmse"] < 1.4 * noise, hayati
    assert hayati["aligned"] < 0.1, hayati
    assert dh["rmse"] > 1.6 * hayati["rmse"], (dh, hayati)
    assert dh["aligned"] > 3 * hayati["aligned"], (dh, hayati)
    assert dh["at_bound"] >= 3 and hayati["at_bound"] == 0, (dh, hayati)  # DH's pair presses on its ±5 mm box
    assert dh["rank"] == hayati["rank"] - 2
    assert dh["combinations"]["dd4"] == "dd4 + 1·dd2 + 1·dd3", dh


def test_a_tracker_file_is_read_as_positions_and_calibrated_with_the_position_model(tmp_path):
    """A CSV with q1..q6 and x, y, z but no L holds tracker readings: the loader says so (``measurement``), the
    cable model is refused on it, and ``run --model position`` identifies the tracker's frame with the geometry
    down to the noise (0.02 mm per axis)."""
    from bench.data.datasets import Simulator, load_table
    from kinematics import IRB120
    from kinematics.chain import dh_chain
    from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG

    frame = (("base_x", 1200.0), ("base_y", 300.0), ("base_z", -200.0), ("base_rz", -0.4))
    robot = dh_chain(IRB120, base=True, tool=(0.0, 0.0, 0.0))
    simulated = Simulator(measurement="position", ranges_deg=ROBOTCALI_JOINT_RANGES_DEG, frame=frame).dataset(
        robot, torch.Generator().manual_seed(5), 300, 0.02, "tracker")
    table = pd.DataFrame(torch.rad2deg(simulated.q).numpy(), columns=[f"q{i}" for i in range(1, 7)])
    table[["x", "y", "z"]] = simulated.measured.numpy()
    path = tmp_path / "tracker.csv"
    table.to_csv(path, index=False)
    dataset = load_table(path, robot=robot)
    assert dataset.measurement == "position" and dataset.lengths is None and dataset.xyz is None
    torch.testing.assert_close(dataset.measured, simulated.measured, rtol=0, atol=1e-9)
    out = tmp_path / "run"
    argv = ["run", "--data", str(path), "--cases", "2", "--methods", "lm", "--quiet", "--out", str(out)]
    assert main([*argv, "--model", "cable"]) == 2  # the file holds no cable lengths
    assert main([*argv, "--model", "position"]) == 0
    rmse = pd.read_csv(out / "records.csv").groupby("method")["rmse"]
    assert rmse.min()["before"] > 0.2  # the nominal arm in the fitted frame is off by tenths of a millimetre
    assert rmse.max()["lm"] < 0.03
    residuals = pd.read_csv(out / "residuals.csv")
    assert residuals.groupby(["method", "case"])["sample"].value_counts().eq(3).all()  # x, y, z of each sample


def test_a_sweep_runs_simulated_scenarios_on_their_own_kinematics_and_sensor(tmp_path):
    """Simulated scenarios are sweep data sources: each cell calibrates the scenario's kinematics with its model
    and gives the records ``calbench table --scenario`` gives; a scenario of another robot is refused by name."""
    from bench.experiment.harness import run_experiment
    from bench.experiment.protocol import Protocol
    from bench.sweeps.runner import robot_of, run_sweep
    from bench.sweeps.spec import SweepError, load_sweep, plan_cells
    from bench.sweeps.store import SweepStore

    spec_path = tmp_path / "s.toml"
    spec_path.write_text('name = "s"\ndata = ["ur5-hayati", "ur5-dh"]\nrobot = "ur5"\nmethods = ["lm"]\n'
                         'seeds = 1\ncases = 1\ncase_size = [120]\n')
    spec = load_sweep(spec_path)
    tasks = plan_cells(spec, robot_of(spec))
    kinds = {t.key.scenario: getattr(t.robot, "parameterisation", "dh") for t in tasks}
    assert kinds == {"ur5-hayati": "hayati", "ur5-dh": "dh"}
    assert run_sweep(spec, tmp_path / "out", [], quiet=True).failed == 0
    records = SweepStore(tmp_path / "out").tables()["records"]
    for name in ("ur5-hayati", "ur5-dh"):
        mine = records[(records["scenario"] == name) & (records["method"] == "lm")].iloc[0]
        cells = run_experiment(lookup(name).dataset(seed=0), ["lm"], Protocol(cases=1, seed=0))
        assert mine["rmse"] == next(c.record.rmse for c in cells if c.record.method == "lm")
    spec_path.write_text('name = "s"\ndata = ["irb120-tracker"]\nrobot = "ur5"\nmethods = ["lm"]\n')
    with pytest.raises(SweepError, match=r"scenario 'irb120-tracker' is on robot irb120.*robot = \"irb120\""):
        load_sweep(spec_path)


@pytest.mark.parametrize("name", ["irb120-tracker", "ur5-hayati", "arm7-urdf"])
def test_identify_and_calibrate_take_the_new_scenarios(name, tmp_path, capsys):
    """The other commands on a chain or a tracker scenario: identify names the chain's parameters, calibrate
    writes a URDF that reads back; diagnose, which compares cable extensions on DH tables, refuses by name."""
    from kinematics.urdf import read_urdf

    assert main(["identify", "--scenario", name, "--out", str(tmp_path / "id")]) == 0
    start = json.loads((tmp_path / "id" / "identify.json").read_text())["start"]
    names = {row["name"] for row in start["per_parameter"]}
    expected = {"irb120-tracker": "base_rz", "ur5-hayati": "dbeta2", "arm7-urdf": "droll7"}[name]
    assert expected in names
    assert main(["calibrate", "--scenario", name, "--method", "lm", "--out", str(tmp_path / "cal")]) == 0
    summary = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert summary["after"]["rmse"] < 0.1 * summary["before"]["rmse"]
    assert read_urdf(tmp_path / "cal" / "calibrated.urdf").n_joints == (7 if name == "arm7-urdf" else 6)
    if name != "ur5-hayati":
        capsys.readouterr()
        assert main(["diagnose", "--scenario", name, "--out", str(tmp_path / "dg")]) == 2
        assert "compares extensions of the cable model on a standard DH table" in capsys.readouterr().err


def test_a_file_scenario_gives_the_records_of_its_file(robotcali_new, tmp_path):
    by_name, by_path = tmp_path / "name", tmp_path / "path"
    argv = ["run", "--cases", "1", "--methods", "lm", "--quiet"]
    assert main([*argv, "--scenario", "robotcali-new", "--out", str(by_name)]) == 0
    assert main([*argv, "--data", str(robotcali_new), "--out", str(by_path)]) == 0
    mine, theirs = pd.read_csv(by_name / "records.csv"), pd.read_csv(by_path / "records.csv")
    pd.testing.assert_series_equal(mine["rmse"], theirs["rmse"])


def test_the_synthetic_variants_differ_only_where_they_say():
    plain = lookup("synthetic").dataset(seed=3)
    high = lookup("synthetic-high").dataset(seed=3)
    outliers = lookup("synthetic-outliers").dataset(seed=3)
    assert high.noise_mm == 0.2 and plain.noise_mm == 0.05
    assert (high.q == plain.q).all() and (high.truth.x == plain.truth.x).all()
    moved = (outliers.lengths - plain.lengths).abs()
    assert int((moved > 0).sum()) == round(0.02 * len(plain)) == 21
    assert ((moved[moved > 0] >= 5.0) & (moved[moved > 0] <= 10.0)).all()
    assert sum("(outlier)" in label for label in outliers.row_labels) == 21
    assert (synthetic_dataset(seed=3).lengths == plain.lengths).all()  # the embedded default is the plain scenario


@pytest.mark.parametrize("argv, message", [
    (["run", "--scenario", "nonesuch"], "unknown scenario 'nonesuch'"),
    (["run", "--scenario", "robotcali-new", "--data", "x.csv"], "drop --data"),
    (["run", "--scenario", "all"], "this command takes one scenario"),
    (["table", "--scenario", "synthetic,synthetic"], "names a scenario twice"),
    (["table", "--scenario", "synthetic,nonesuch"], "unknown scenario 'nonesuch'"),
])
def test_bad_scenario_selections_are_refused(argv, message, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_changed_data_file_is_refused(tmp_path, monkeypatch, capsys):
    (tmp_path / "robotcali").mkdir()
    (tmp_path / "robotcali" / "RobotCali-new.xlsx").write_bytes(b"not the data set")
    monkeypatch.setenv("CALBENCH_DATA", str(tmp_path))
    assert main(["run", "--scenario", "robotcali-new", "--out", str(tmp_path / "out")]) == 2
    assert "is not the file the scenario names" in capsys.readouterr().err
    monkeypatch.setenv("CALBENCH_DATA", str(tmp_path / "elsewhere"))
    assert not lookup("robotcali-new").available()
    assert "robotcali-new" not in {s.name for s in select("all")}
    with pytest.raises(ScenarioError, match="set CALBENCH_DATA"):
        lookup("robotcali-new").dataset()


def test_a_plugin_registers_a_scenario_and_a_clash_is_refused():
    mine = register_scenario(Scenario("test-synthetic-tiny-noise", "synthetic IRB 120, noise 1 µm", noise_mm=0.001))
    assert lookup("test-synthetic-tiny-noise") is mine
    assert register_scenario(mine) is mine  # the same scenario again is fine
    with pytest.raises(ValueError, match="registered already"):
        register_scenario(Scenario("test-synthetic-tiny-noise", "another", noise_mm=0.5))
    with pytest.raises(ValueError, match="cannot be named"):
        register_scenario(Scenario("all", "everything"))


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("suite") / "out"
    assert main(["table", "--scenario", "synthetic,synthetic-high,robotcali-130", *QUICK, "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_the_suite_ranks_the_methods_across_scenarios(suite):
    manifest = json.loads((suite / "suite.json").read_text())
    assert manifest["scenarios"] == ["synthetic", "synthetic-high", "robotcali-130"]
    text = (suite / "report.md").read_text()
    rows = []
    for name in manifest["scenarios"]:
        records = pd.read_csv(suite / name / "records.csv")
        rows.append(records[records["method"] != "before"].assign(scenario=name))
    table = pd.concat(rows).pivot_table(index=["scenario", "case"], columns="method", values="rmse")
    assert len(table) == 6
    for method, rank in table.rank(axis=1).mean().items():
        label = {"lm": "M2 lm", "amlm": "M7 amlm", "ekf": "M1 ekf"}[method]
        assert f"| {label} | {rank:.2f} |" in text
    assert "over the 6 scenario × case problems" in text
    for figure in ("critical-difference", "profiles"):
        assert (suite / "figures" / f"{figure}.png").is_file()


@pytest.mark.slow
def test_report_rebuilds_the_suite_page(suite):
    before = (suite / "report.md").read_text()
    (suite / "report.md").unlink()
    assert main(["report", str(suite)]) == 0
    assert (suite / "report.md").read_text() == before
