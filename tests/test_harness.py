"""The experiment harness: cases, records, failures, recomputability."""

import dataclasses
import math

import pandas as pd
import pytest
import torch

from bench.data.datasets import load_table, synthetic_dataset
from bench.experiment.cells import method_cell, setup_case
from bench.experiment.harness import run_experiment
from bench.experiment.protocol import Protocol, make_cases
from bench.records import frames
from bench.storage.run_folder import write_raw
from optimizers import StopRule, register


def test_cases_follow_the_protocol():
    protocol = Protocol(seed=3)
    cases = make_cases(1042, protocol)
    assert len(cases) == 10
    for case in cases:
        rows = torch.cat([case.train, case.validation])
        assert len(case.train) == 96 and len(case.validation) == 24
        assert len(set(rows.tolist())) == 120  # without replacement
        assert 0 <= int(rows.min()) and int(rows.max()) < 1042
    again = make_cases(1042, protocol)
    assert all(torch.equal(a.train, b.train) for a, b in zip(cases, again))
    other = make_cases(1042, Protocol(seed=4))
    assert not torch.equal(cases[0].train, other[0].train)
    assert len({tuple(c.train.tolist()) for c in cases}) == 10


def test_protocol_errors():
    with pytest.raises(ValueError, match="the data set has 50 samples; a case needs 120"):
        make_cases(50, Protocol())
    with pytest.raises(ValueError, match="no training or no validation"):
        make_cases(200, Protocol(train_fraction=1.0))


@register("test-explodes")
@dataclasses.dataclass(frozen=True)
class Explodes:
    """A method that raises, to test failure records."""

    def minimize(self, problem, x0, stop, generator):
        raise RuntimeError("boom")


@register("test-nan")
@dataclasses.dataclass(frozen=True)
class ReturnsNaN:
    """A method that returns NaN parameters."""

    def minimize(self, problem, x0, stop, generator):
        from optimizers import Progress

        progress = Progress(problem, stop, x0)
        result = progress.result()
        return dataclasses.replace(result, x=torch.full_like(x0, math.nan))


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    data = synthetic_dataset()
    protocol = Protocol(cases=3, seed=1)
    cells = run_experiment(data, ["lm", "test-explodes", "test-nan"], protocol)
    run_dir = tmp_path_factory.mktemp("run")
    write_raw(run_dir, cells, {"seed": 1})
    return data, protocol, run_dir


def test_failures_are_recorded_and_the_run_completes(synthetic_run):
    _, _, run_dir = synthetic_run
    records = pd.read_csv(run_dir / "records.csv")
    assert len(records) == 3 * 4  # before + three methods, three cases
    failed = records[records["method"].isin(["test-explodes", "test-nan"])]
    assert (failed["status"] == "failed").all() and failed["rmse"].isna().all()
    assert failed[failed.method == "test-explodes"]["message"].str.contains("RuntimeError: boom").all()
    assert failed[failed.method == "test-nan"]["message"].str.contains("non-finite").all()
    lm = records[records["method"] == "lm"]
    assert (lm["status"] != "failed").all() and (lm["paper_id"] == "M2").all()


def test_lm_reaches_the_noise_level_on_synthetic(synthetic_run):
    data, _, run_dir = synthetic_run
    records = pd.read_csv(run_dir / "records.csv")
    mean = records.groupby("method")[["rmse", "noise_free_rmse_mm", "param_err_length_mm"]].mean()
    assert mean.loc["before", "rmse"] > 0.5
    assert mean.loc["lm", "rmse"] < 1.5 * data.noise_mm  # validation RMSE at the noise level
    assert mean.loc["lm", "noise_free_rmse_mm"] < data.noise_mm
    assert records[records.status != "failed"]["param_err_length_mm"].notna().all()


def test_every_reported_number_is_recomputable(synthetic_run):
    data, protocol, run_dir = synthetic_run
    records = pd.read_csv(run_dir / "records.csv").set_index(["method", "case"])
    residuals = pd.read_csv(run_dir / "residuals.csv")
    params = pd.read_csv(run_dir / "params.csv")
    cases = pd.read_csv(run_dir / "cases.csv")
    traces = pd.read_csv(run_dir / "traces.csv")
    for (method, case), group in residuals.groupby(["method", "case"]):
        r = group["residual"]
        row = records.loc[(method, case)]
        assert math.isclose(row["rmse"], math.sqrt((r**2).mean()), rel_tol=1e-12)
        assert math.isclose(row["mae"], r.abs().mean(), rel_tol=1e-12)
        assert math.isclose(row["max"], r.abs().max(), rel_tol=1e-12)
        assert math.isclose(row["std"], r.std(ddof=0), rel_tol=1e-12)
        validation = cases[(cases.case == case) & (cases.role == "validation")]["sample"]
        assert sorted(group["sample"]) == sorted(validation)
    # the residuals follow from params.csv and the data alone
    from kinematics import CableModel
    setup = setup_case(data, make_cases(len(data), protocol)[0])
    row = params[(params.method == "lm") & (params.case == 0)].iloc[0]
    x = setup.problem.x0.clone()
    for i, (name, kind) in enumerate(zip(setup.problem.names, setup.problem.kinds)):
        x[i] = math.radians(row[name]) if kind == "angle" else row[name]
    validation = cases[(cases.case == 0) & (cases.role == "validation")]["sample"].tolist()
    model = CableModel(data.poses().subset(torch.tensor(validation)), data.lengths[validation])
    assert math.isclose(float(model.residuals(x[None]).square().mean().sqrt()), records.loc[("lm", 0), "rmse"],
                        rel_tol=1e-9)
    # the last trace row is the reported result
    last = traces[traces.method == "lm"].sort_values("iteration").groupby("case").tail(1).set_index("case")
    for case, t in last.iterrows():
        assert math.isclose(t["val_rmse"], records.loc[("lm", case), "rmse"], rel_tol=1e-12)
        assert t["iteration"] == records.loc[("lm", case), "iterations"]


def test_robotcali_paper_protocol(robotcali_new):
    """The core issue's bar: before near 2.7 mm, lm clearly below it."""
    data = load_table(robotcali_new)
    records = frames(run_experiment(data, ["lm"], Protocol()))["records"]
    mean = records.groupby("method")["rmse"].mean()
    assert 2.3 < mean["before"] < 3.0
    assert mean["lm"] < 0.9 * mean["before"]
    paired = records.pivot(index="case", columns="method", values="rmse")
    assert (paired["lm"] < paired["before"]).sum() >= 8


@pytest.mark.slow
def test_the_raw_files_of_the_cells_computed_are_those_of_their_checkpoints(tmp_path):
    """A run's commit takes the cells computed in its process as they are and reads only a resumed run's cells
    back from their checkpoints: both give the raw files byte for byte (JSON keeps every double), so a resumed
    run's files are an uninterrupted one's."""
    from bench.storage.run_folder import CellStore

    store = CellStore(tmp_path / "cells")
    store.directory.mkdir()
    protocol = Protocol(cases=2, seed=1, rankings=(StopRule.relative(),))
    cells = run_experiment(synthetic_dataset(), ["lm", "pso", "ekf", "test-nan"], protocol, sink=store)
    read_back = [store.get(cell.record.case, cell.record.method, cell.record.stop_rule) for cell in cells]
    for name, cellset in (("memory", cells), ("checkpoints", read_back)):
        (tmp_path / name).mkdir()
        write_raw(tmp_path / name, cellset, {"seed": 1})
    for name in ("records", "params", "traces", "residuals", "cases"):
        memory, checkpoints = (tmp_path / folder / f"{name}.csv" for folder in ("memory", "checkpoints"))
        assert memory.read_bytes() == checkpoints.read_bytes(), name


@pytest.mark.slow
def test_tasks_are_the_runs_of_each_case_in_turn(monkeypatch):
    """With jobs, each run is a task (the before cell, a method under one rule, an anytime method under every
    rule at once, a stacked method on every case at once, first), handed out case by case so that the last ones are
    short; the cells come back in the records' order, as with one job."""
    import bench.experiment.harness

    handed_out = []
    real = bench.experiment.harness.run_pooled

    def spy(function, tasks, *args, **kwargs):
        handed_out.extend((tuple(case for case, _ in task.instances), task.method,
                           tuple(stop.rule for stop in task.rules)) for task in tasks)
        return real(function, tasks, *args, **kwargs)

    monkeypatch.setattr(bench.experiment.harness, "run_pooled", spy)  # the name the harness calls
    protocol = Protocol(cases=2, seed=1, rankings=(StopRule.relative(max_iter=40),))  # the tasks, not the fit
    cells = run_experiment(synthetic_dataset(), ["lm", "test-nan", "ekf"], protocol, jobs=2)
    stacked = [((0, 1), method, ("paper", "relative")) for method in ("lm", "ekf")]  # both batched
    assert handed_out == stacked + [((case,), method, rules) for case in (0, 1) for method, rules in (
        ("before", ("paper",)), ("test-nan", ("paper",)), ("test-nan", ("relative",)))]
    order = [(cell.record.case, cell.record.method, cell.record.stop_rule) for cell in cells]
    assert order == [(case, method, rule) for case in (0, 1) for method, rule in (
        ("before", "paper"), ("lm", "paper"), ("test-nan", "paper"), ("ekf", "paper"), ("lm", "relative"),
        ("test-nan", "relative"), ("ekf", "relative"))]
    alone = run_experiment(synthetic_dataset(), ["lm", "test-nan", "ekf"], protocol)
    assert [(c.record.case, c.record.method, c.record.stop_rule) for c in alone] == order


def test_a_stacked_methods_records_do_not_depend_on_its_stack():
    """EKF runs on the stack of every case of the run (one kernel call per row update for all of them); each
    case's records are those of the case run alone (a stack of one), to 1e-9 relative, wall times aside."""
    dataset = synthetic_dataset()
    protocol = Protocol(cases=4, seed=2)
    stacked = [cell for cell in run_experiment(dataset, ["ekf"], protocol) if cell.record.method == "ekf"]
    cases = make_cases(len(dataset), protocol)
    assert [cell.record.case for cell in stacked] == [0, 1, 2, 3]
    for cell in stacked:
        alone = method_cell(dataset, cases[cell.record.case], "ekf", protocol)
        for field in ("status", "iterations", "residual_evals", "jacobian_evals", "pose_evals"):
            assert getattr(cell.record, field) == getattr(alone.record, field), field
        for field in ("rmse", "mae", "max", "train_rmse"):
            assert math.isclose(getattr(cell.record, field), getattr(alone.record, field), rel_tol=1e-9), field
        assert [t.train_loss for t in cell.traces] == pytest.approx([t.train_loss for t in alone.traces], rel=1e-9)


def test_repeats_run_each_stochastic_method_under_seeds_of_their_own():
    """``--repeats 3``: a stochastic method gets three cells per case (repeat 0 is the run without repeats, the
    others another seed each), a deterministic one a single cell; a stacked stochastic method (EKF-ICMA-ES, its
    EKF stage stacked) stacks the cases and repeats together."""
    from bench.experiment.protocol import case_seed

    dataset = synthetic_dataset()
    methods = ["lm", "pso", "ekf-icmaes"]
    protocol = Protocol(cases=2, seed=3, repeats=3)
    cells = run_experiment(dataset, methods, protocol)
    keys = [(c.record.case, c.record.method, c.record.repeat) for c in cells]
    assert keys == [(case, method, repeat) for case in (0, 1) for method, repeats in
                    (("before", 1), ("lm", 1), ("pso", 3), ("ekf-icmaes", 3)) for repeat in range(repeats)]
    assert all(t.repeat == c.record.repeat for c in cells for t in c.traces)
    assert all(r.repeat == c.record.repeat for c in cells for r in c.residuals)
    assert all(c.params is None or c.params.repeat == c.record.repeat for c in cells)
    once = {(c.record.case, c.record.method): c.record for c in run_experiment(dataset, methods, dataclasses.replace(
        protocol, repeats=1))}
    for cell in cells:
        if cell.record.repeat == 0:  # repeat 0 is the run without repeats (the same seed), on this machine
            assert cell.record.rmse == once[cell.record.case, cell.record.method].rmse
    for case in (0, 1):
        rmses = [c.record.rmse for c in cells if c.record.method == "pso" and c.record.case == case]
        assert len(set(rmses)) == 3  # another seed, another swarm
    cases = make_cases(len(dataset), protocol)
    seeds = {case_seed(protocol, case, repeat) for case in cases for repeat in range(3)}
    assert len(seeds) == 6 and case_seed(protocol, cases[1]) == case_seed(protocol, cases[1], 0)
    with pytest.raises(ValueError, match="--repeats must be at least 1"):
        Protocol(repeats=0)


def test_a_cell_whose_record_fails_the_folder_checks_fails_alone(tmp_path, monkeypatch):
    """Issue 31: one cell that the commit's validation refuses (here pso's negative RMSE on case 1) used to refuse
    the whole commit on every try, --resume included. Now it is recorded as failed, with what was wrong, and the
    run's other cells are committed."""
    import bench.experiment.harness as harness
    from bench.cli.main import main
    from bench.storage.run_folder import validate_run

    honest = harness.run_cells

    def corrupting(*args, **kwargs):
        cells = honest(*args, **kwargs)
        return [dataclasses.replace(cell, record=dataclasses.replace(cell.record, rmse=-1.0))
                if (cell.record.method, cell.record.case) == ("pso", 1) else cell for cell in cells]

    monkeypatch.setattr(harness, "run_cells", corrupting)
    out = tmp_path / "run"
    assert main(["run", "--methods", "lm,pso", "--cases", "2", "--jobs", "1", "--quiet", "--out", str(out)]) == 0
    records = pd.read_csv(out / "records.csv").set_index(["method", "case"])
    assert records.loc[("pso", 1), "status"] == "failed"
    assert "its record fails the run folder's checks: rmse = -1.0 is no finite number ≥ 0" in \
        records.loc[("pso", 1), "message"]
    assert records.loc[("pso", 0), "rmse"] > 0 and (records.loc["lm", "rmse"] > 0).all()
    assert validate_run(out) == []


def test_a_two_stage_method_takes_its_first_stage_from_the_run_of_that_method(tmp_path, monkeypatch):
    """EKF-ICMA-ES's first stage is EKF with EKF's settings: in an experiment with both, ``experiment_runs`` joins
    the cascade's run (its cases and repeats) to EKF's, whose one run on the stack of the cases also stops each case
    under every rule's share of the first stage, so the filter runs once. The records are each method's run apart,
    to 1e-9 relative; a resume that finds EKF's cells stored computes the cascade's cells of the uninterrupted run."""
    from bench.experiment.harness import experiment_runs
    from bench.storage.run_folder import CellStore
    from optimizers.methods.ekf import ExtendedKalmanFilter

    dataset = synthetic_dataset()
    protocol = Protocol(cases=2, seed=4, repeats=2, rankings=(StopRule.relative(max_iter=30),))
    methods = ["ekf", "lm", "ekf-icmaes"]
    runs = experiment_runs(make_cases(len(dataset), protocol), methods, protocol, protocol.stops)
    assert [(run.method, run.cascades) for run in runs if run.cascades] == [
        ("ekf", (("ekf-icmaes", ((0, 0), (0, 1), (1, 0), (1, 1))),))]
    assert "ekf-icmaes" not in [run.method for run in runs]
    stacks = []
    real = ExtendedKalmanFilter.minimize_stack

    def spied(self, stack, *args):
        stacks.append(stack.size)
        return real(self, stack, *args)

    monkeypatch.setattr(ExtendedKalmanFilter, "minimize_stack", spied)
    cells = run_experiment(dataset, methods, protocol)
    assert stacks == [2]
    apart = {(c.record.case, c.record.method, c.record.stop_rule, c.record.repeat): c.record
             for spec in ("ekf", "ekf-icmaes") for c in run_experiment(dataset, [spec], protocol)}
    assert stacks == [2, 2, 2]  # apart, the cascade runs its own filter
    for cell in cells:
        alone = apart.get((cell.record.case, cell.record.method, cell.record.stop_rule, cell.record.repeat))
        if alone is not None:
            assert (cell.record.status, cell.record.iterations) == (alone.status, alone.iterations)
            assert math.isclose(cell.record.rmse, alone.rmse, rel_tol=1e-9), cell.record
    store = CellStore(tmp_path / "cells")
    store.directory.mkdir()
    for cell in cells:
        if cell.record.method == "ekf":
            store.put(cell)
    resumed = run_experiment(dataset, methods, protocol, sink=store)
    assert {c.record.method for c in resumed} == {"before", "lm", "ekf-icmaes"}
    whole = {(c.record.case, c.record.method, c.record.stop_rule, c.record.repeat): c.record for c in cells}
    assert all(whole[c.record.case, c.record.method, c.record.stop_rule, c.record.repeat] == dataclasses.replace(
        c.record, seconds=whole[c.record.case, c.record.method, c.record.stop_rule, c.record.repeat].seconds)
        for c in resumed)
