"""Sweeps: the grid of a sweep file, content-addressed cells, the Parquet store, resuming after SIGKILL,
local and Ray backends holding identical records, and the sweep report."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli.main import main
from bench.data.datasets import synthetic_dataset
from bench.experiment.harness import run_experiment
from bench.experiment.protocol import Protocol
from bench.records import RECORD_KINDS
from bench.storage.run_folder import RunFolderError
from bench.sweeps.report import cross_ranking, performance_profiles, performance_ratios
from bench.sweeps.runner import robot_of, run_sweep
from bench.sweeps.spec import SweepError, load_sweep, plan_cells
from bench.sweeps.store import SweepStore
from optimizers import register

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"seconds", "cached"}  # wall times, and whether the optimum came from the disk cache
SORT = ("cell", "iteration", "sample", "parameter", "point")


def sweep_file(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


SMALL = """
name = "small"
data = ["synthetic"]
methods = ["lm", {name = "amlm", mu0 = [0.01, 1.0]}]
seeds = 2
case_size = [60, 120]
noise_mm = [0.01, 0.2]
"""


def comparable(frame: pd.DataFrame) -> pd.DataFrame:
    """A store table without its timing columns, in a fixed row order."""
    keep = [c for c in frame.columns if c not in TIMING]
    order = [c for c in SORT if c in frame.columns]
    return frame[keep].sort_values(order).reset_index(drop=True)


# --- the sweep file ------------------------------------------------------------------------------


def test_a_sweep_file_spans_its_grid(tmp_path):
    spec = load_sweep(sweep_file(tmp_path, SMALL))
    assert spec.methods == ("lm", "amlm:mu0=0.01", "amlm:mu0=1.0")
    tasks = plan_cells(spec, robot_of(spec))
    assert len(tasks) == 2 * 2 * 2 * (1 + 3)  # noise × sizes × seeds × (before + methods)
    ids = [t.key.cell for t in tasks]
    assert len(set(ids)) == len(ids)
    assert {t.key.scenario for t in tasks} == {"synthetic σ=0.01 mm", "synthetic σ=0.2 mm"}


def test_cell_ids_depend_on_what_the_cell_computes_only(tmp_path):
    """A wider grid keeps the ids of the cells it shares with the narrower one; a changed setting is a new cell."""
    spec = load_sweep(sweep_file(tmp_path, SMALL))
    narrow = {t.key.cell for t in plan_cells(spec, robot_of(spec))}
    wider = load_sweep(sweep_file(tmp_path, SMALL.replace("seeds = 2", "seeds = 3"), "wider.toml"))
    assert narrow < {t.key.cell for t in plan_cells(wider, robot_of(wider))}
    tighter = load_sweep(sweep_file(tmp_path, SMALL + 'stop = [{rule = "paper", tol = 1e-4}]\n', "tol.toml"))
    changed = {t.key.cell for t in plan_cells(tighter, robot_of(tighter))}
    assert not narrow & changed


def test_scenario_names_are_data_sources_with_their_own_noise(tmp_path):
    text = SMALL.replace('data = ["synthetic"]', 'data = ["synthetic-outliers", "robotcali-130"]')
    spec = load_sweep(sweep_file(tmp_path, text.replace('methods = ["lm", {name = "amlm", mu0 = [0.01, 1.0]}]',
                                                         'methods = ["lm"]')))
    tasks = plan_cells(spec, robot_of(spec))
    assert len(tasks) == 2 * 2 * 2 * 2  # two sources (not multiplied by the noise axis) × sizes × seeds × (before + lm)
    assert {t.key.scenario for t in tasks} == {"synthetic-outliers", "robotcali-130"}
    assert {t.key.noise_mm for t in tasks if t.key.scenario == "synthetic-outliers"} == {0.05}
    outcome = run_sweep(spec, tmp_path / "out", [], quiet=True)
    assert outcome.computed == 16 and outcome.failed == 0
    records = SweepStore(tmp_path / "out").tables()["records"]
    mine = records[(records["scenario"] == "synthetic-outliers") & (records["method"] == "lm")
                   & (records["seed"] == 0) & (records["case_size"] == 120)].iloc[0]
    from bench.data.scenarios import lookup

    dataset = lookup("synthetic-outliers").dataset(seed=0)
    cells = run_experiment(dataset, ["lm"], Protocol(cases=1, seed=0))
    assert mine["rmse"] == next(c.record.rmse for c in cells if c.record.method == "lm")


@pytest.mark.parametrize("text, where", [
    ("colour = 1", "unknown key(s) colour"),
    ("methods = ['nonesuch']", "methods"),
    ("methods = [{name = 'lm', nonesuch = [1, 2]}]", "bad setting"),
    ("case_size = [30]", "too few for 27 free parameters"),
    ("case_size = [2000]", "the data set has 1042 samples"),
    ("noise_mm = [-0.1]", "noise_mm"),
    ("stop = [{rule = 'relative', tol = 1}]", "has no setting tol"),
    ("stop = ['sometimes']", "stop takes rules"),
    ("seeds = 0", "seeds must be at least 1"),
    ("data = ['no-such-file.csv']", "data"),
    ("case_size = [120, 120]", "repeats a value"),
    ("methods = ['lm', 'lm']", "twice"),
    ("data = ['synthetic', 'synthetic-high']\nnoise_mm = [0.2]", "holds one cell twice"),
    ("model = 1", "model takes str values"),
    ("model = ['cable', 'cable']", "repeats a value"),
    ("stop = [{rule = 'paper', max_iter = 1.5}]", "max_iter takes int values"),
])
def test_a_bad_sweep_file_names_the_file_and_the_key(tmp_path, text, where, capsys):
    path = sweep_file(tmp_path, text)
    with pytest.raises(SweepError) as error:
        load_sweep(path)
    assert str(path) in str(error.value) and where in str(error.value)
    assert main(["sweep", str(path), "--dry-run"]) == 2
    assert where in capsys.readouterr().err


def test_dry_run_counts_and_estimates_without_writing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sweep", str(sweep_file(tmp_path, SMALL)), "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "32 cells = 8 cases × (3 methods + before); 0 done, 32 to run" in text
    assert "estimate: about" in text and "lm " in text
    assert not out.exists()


def test_the_cell_count_is_the_plans_and_a_grid_of_millions_is_refused_before_planning(tmp_path, capsys):
    """``cell_count`` counts the axes (here with a stochastic method's repeats and a scenario's own noise); a grid of
    18 million cells is refused at once with its count, by ``--dry-run`` and a run alike, nothing written."""
    from bench.sweeps.spec import MAX_PLANNED_CELLS, cell_count

    text = SMALL.replace('data = ["synthetic"]', 'data = ["synthetic", "synthetic-high"]') + "repeats = 3\n"
    text = text.replace("noise_mm = [0.01, 0.2]", "noise_mm = [0.01, 0.05]")  # synthetic-high is the 0.2 mm one
    text = text.replace('methods = ["lm", {name = "amlm", mu0 = [0.01, 1.0]}]', 'methods = ["lm", "pso"]')
    spec = load_sweep(sweep_file(tmp_path, text, "counted.toml"))
    assert cell_count(spec) == len(plan_cells(spec, robot_of(spec))) == (2 + 1) * 2 * 2 * (1 + 1 + 3)
    huge = sweep_file(tmp_path, SMALL.replace("seeds = 2", "seeds = 1_125_000"), "huge.toml")
    assert 18_000_000 > MAX_PLANNED_CELLS
    with pytest.raises(SweepError, match="the grid has 18,000,000 cells"):  # the file is checked by planning it
        load_sweep(huge)
    out = tmp_path / "out"
    for extra in (["--dry-run"], []):
        assert main(["sweep", str(huge), "--out", str(out), *extra]) == 2
        assert "the grid has 18,000,000 cells, more than the 1,000,000 a sweep plans" in capsys.readouterr().err
    assert not out.exists()


# --- running, the store, resuming ----------------------------------------------------------------


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("sweep")
    path = sweep_file(folder, SMALL)
    out = folder / "out"
    assert main(["sweep", str(path), "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    return out


def test_a_sweep_stores_every_cell_once_with_its_key(small_sweep):
    store = SweepStore(small_sweep)
    tables = store.tables()
    plan = pd.read_parquet(small_sweep / "plan.parquet")
    records = tables["records"]
    assert sorted(records["cell"]) == sorted(plan["cell"])
    assert not store.checkpoints()  # merged into the store
    assert set(RECORD_KINDS) == {p.stem for p in (small_sweep / "store").glob("*.parquet")}
    for name, frame in tables.items():
        assert list(frame.columns[:4]) == ["cell", "scenario", "data", "data_sha256"], name
        assert frame["cell"].isin(plan["cell"]).all(), name
    assert len(tables["optimum"]) == (records["method"] == "before").sum()
    assert (tables["traces"].groupby("cell").size() == records.set_index("cell")["iterations"].dropna()
            .loc[lambda s: s.index.isin(tables["traces"]["cell"])] + 1).all()


def test_duckdb_reads_the_store_as_it_is(small_sweep):
    import duckdb

    records = SweepStore(small_sweep).tables()["records"]
    path = small_sweep / "store" / "records.parquet"
    rows = duckdb.sql(f"SELECT method, count(*) AS n, avg(rmse) AS rmse FROM '{path}' GROUP BY method ORDER BY method")
    mine = records.groupby("method")["rmse"].agg(["size", "mean"]).sort_index()
    assert [(m, n) for m, n, _ in rows.fetchall()] == list(zip(mine.index, mine["size"]))
    assert [r for _, _, r in rows.fetchall()] == pytest.approx(mine["mean"].tolist(), rel=1e-12)


def test_a_sweep_cell_holds_the_records_calbench_run_gives(small_sweep):
    """The cell of lm on seed 1, case size 60, noise 0.2 has the record of `calbench run` on that set and protocol."""
    records = SweepStore(small_sweep).tables()["records"]
    mine = records[(records["method"] == "lm") & (records["seed"] == 1) & (records["case_size"] == 60)
                   & (records["noise_mm"] == 0.2)]
    dataset = synthetic_dataset(seed=1, noise_mm=0.2)
    cells = run_experiment(dataset, ["lm"], Protocol(cases=1, case_size=60, seed=1))
    theirs = dataclasses.asdict(next(c.record for c in cells if c.record.method == "lm"))
    row = mine.iloc[0]
    for column in ("rmse", "train_rmse", "iterations", "pos_err_aligned_mm", "status"):
        assert row[column] == theirs[column], column


def test_a_rerun_computes_nothing_and_a_wider_grid_only_the_new_cells(small_sweep, tmp_path):
    small_sweep = Path(shutil.copytree(small_sweep, tmp_path / "copy"))  # the fixture stays as it was
    spec = load_sweep(small_sweep / "sweep.toml")
    again = run_sweep(spec, small_sweep, [], quiet=True)
    assert (again.computed, again.done_before) == (0, again.planned)
    before = SweepStore(small_sweep).tables()["records"]
    wider_path = sweep_file(tmp_path, SMALL.replace("seeds = 2", "seeds = 3"))
    wider = run_sweep(load_sweep(wider_path), small_sweep, [], quiet=True)
    assert wider.computed == wider.planned - again.planned == 16
    after = SweepStore(small_sweep).tables()["records"]
    kept = after[after["cell"].isin(before["cell"])]
    pd.testing.assert_frame_equal(comparable(kept), comparable(before))
    history = json.loads((small_sweep / "env.json").read_text())["invocations"]
    assert [h["computed"] for h in history] == [32, 0, 16]


def test_a_store_keeps_its_column_types_across_compactions(small_sweep, tmp_path):
    """A second compaction that adds method cells only (no optimum, cases or identify rows) keeps the integer
    columns of those tables integers, so a resumed store equals an uninterrupted one."""
    folder = Path(shutil.copytree(small_sweep, tmp_path / "copy"))
    before = SweepStore(folder).tables()
    wider = load_sweep(sweep_file(tmp_path, SMALL.replace('"lm", {', '"lm", "ekf", {')))
    assert run_sweep(wider, folder, [], quiet=True).computed == 8
    after = SweepStore(folder).tables()
    for name in ("optimum", "cases", "identify"):
        pd.testing.assert_frame_equal(after[name], before[name], obj=name)
    assert after["records"]["seed"].dtype == before["records"]["seed"].dtype == np.int64


def test_a_store_set_aside_by_a_killed_swap_is_put_back(small_sweep, tmp_path):
    folder = Path(shutil.copytree(small_sweep, tmp_path / "copy"))
    count = len(SweepStore(folder).tables()["records"])
    (folder / "store").rename(folder / ".store.old")  # killed between the two renames of the fallback swap
    with SweepStore(folder) as store:
        assert len(store.tables()["records"]) == count


def test_the_estimate_needs_no_cell_at_the_middle_size(tmp_path):
    from bench.sweeps.runner import estimate

    spec = load_sweep(sweep_file(tmp_path, SMALL.replace("case_size = [60, 120]", "case_size = [60, 120, 500]")))
    tasks = [t for t in plan_cells(spec, robot_of(spec)) if t.key.case_size != 120 and t.key.seed == 0]
    guess = estimate(tasks, workers=2)
    assert set(guess.probe_seconds) == {"before", "lm", "amlm:mu0=0.01", "amlm:mu0=1.0"} and guess.seconds > 0


STACKED = """
name = "stacked"
data = ["synthetic"]
methods = ["lm", "ekf", "pso"]
seeds = 3
case_size = [60]
noise_mm = [0.01, 0.2]
"""


def test_a_stacked_method_runs_its_cells_as_stacks_whose_records_are_the_cells_alone(tmp_path):
    """The cells of a batched method that share a shape (here: 3 seeds × 2 noise levels, six synthetic instances)
    are one work unit (LM, EKF and PSO are batched), every other cell (the ``before`` cells) its own; each stacked
    cell's record is what the cell gives alone, to 1e-9 relative on the deterministic EKF (the kit checks the
    stochastic ones in distribution)."""
    from bench.sweeps.cells import run_cell, run_unit, work_units

    spec = load_sweep(sweep_file(tmp_path, STACKED))
    tasks = plan_cells(spec, robot_of(spec))
    units = work_units(tasks)
    stacks = [unit for unit in units if len(unit) > 1]
    assert sorted(unit[0].key.method for unit in stacks) == ["ekf", "lm", "pso"] and all(len(u) == 6 for u in stacks)
    assert sum(len(unit) for unit in units) == len(tasks) == 24
    assert {t.key.cell for unit in units for t in unit} == {t.key.cell for t in tasks}
    ekf = next(unit for unit in stacks if unit[0].key.method == "ekf")
    for (key, stacked), task in zip(run_unit(ekf), ekf):
        alone_key, alone = run_cell(task)
        assert key == alone_key == task.key
        assert stacked.record.status == alone.record.status != "failed"
        for column in ("rmse", "train_rmse", "pos_err_aligned_mm"):
            assert getattr(stacked.record, column) == pytest.approx(getattr(alone.record, column), rel=1e-9), column
        assert stacked.record.iterations == alone.record.iterations


def test_stacks_are_split_evenly_within_the_capacity(tmp_path, monkeypatch):
    """A group larger than :func:`optimizers.stack.stack_capacity` is split into even stacks (the capacity sized
    by poses and parameters within the memory bound), in the sweep as in the harness."""
    import optimizers.stack as stack
    from bench.experiment.harness import experiment_runs
    from bench.experiment.protocol import make_cases
    from bench.sweeps.cells import work_units

    assert stack.stack_capacity(96, 27) == stack.STACK_PROBLEMS
    assert stack.stack_capacity(10**6, 27) == stack.STACK_BYTES // (8 * 10**6 * 27) >= 1
    assert stack.stack_capacity(10**9, 45) == 1
    monkeypatch.setattr(stack, "STACK_PROBLEMS", 4)
    spec = load_sweep(sweep_file(tmp_path, STACKED))
    sizes = sorted(len(unit) for unit in work_units(plan_cells(spec, robot_of(spec))) if len(unit) > 1)
    assert sizes == [3] * 6  # 6 cells of each of the 3 methods in two stacks of 3, not 4 + 2
    protocol = Protocol(cases=10, repeats=1)
    runs = experiment_runs(make_cases(1042, protocol), ["ekf", "lm"], protocol, protocol.stops, capacity=4)
    for name in ("ekf", "lm"):
        assert sorted(len(run.instances) for run in runs if run.method == name) == [3, 3, 4]


def test_repeats_add_the_stochastic_methods_seeds_and_keep_repeat_0(tmp_path):
    """``repeats = 3``: three cells per case of the stochastic PSO, one of lm and ``before``; repeat 0 has the id
    (and the records) of the sweep without repeats; the others have their own ids, seeds and results; the report
    reads repeat 0. ``--repeats`` overrides the file."""
    plain = load_sweep(sweep_file(tmp_path, STACKED))
    repeated = load_sweep(sweep_file(tmp_path, STACKED + "repeats = 3\n", "repeated.toml"))
    assert repeated.repeats == 3
    tasks = plan_cells(repeated, robot_of(repeated))
    counts = {m: sum(t.key.method == m for t in tasks) for m in ("before", "lm", "ekf", "pso")}
    assert counts == {"before": 6, "lm": 6, "ekf": 6, "pso": 18}
    first = {t.key.cell for t in tasks if t.key.repeat == 0}
    assert first == {t.key.cell for t in plan_cells(plain, robot_of(plain))}
    assert len({t.key.cell for t in tasks}) == len(tasks)
    out = tmp_path / "out"
    assert main(["sweep", str(tmp_path / "sweep.toml"), "--out", str(out), "--repeats", "3", "--jobs", "1",
                 "--quiet"]) == 0
    records = SweepStore(out).tables()["records"]
    pso = records[records["method"] == "pso"].pivot_table(index=["seed", "noise_mm"], columns="repeat",
                                                          values="rmse")
    assert list(pso.columns) == [0, 1, 2] and (pso[1] != pso[0]).all() and (pso[2] != pso[1]).all()
    assert (records.loc[records["method"] != "pso", "repeat"] == 0).all()
    report = (out / "report.md").read_text()
    assert "pso" in report
    from bench.sweeps.report import load_sweep_tables

    tables, _ = load_sweep_tables(out)
    assert (tables["records"]["repeat"] == 0).all() and len(tables["records"]) == 24
    with pytest.raises(SweepError, match="repeats"):
        load_sweep(sweep_file(tmp_path, STACKED + "repeats = 0\n", "zero.toml"))


KILLABLE = """
name = "killable"
data = ["synthetic"]
methods = ["pso", "lm"]
seeds = 6
case_size = [120]
stop = [{rule = "paper", tol = 0.0, max_iter = 200}]
"""


@pytest.mark.slow
def test_a_sweep_killed_with_sigkill_resumes_with_every_cell_exactly_once(tmp_path):
    path = sweep_file(tmp_path, KILLABLE)
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "bench", "sweep", str(path), "--out", str(out), "--jobs", "2",
                                "--quiet", "--no-report"], cwd=ROOT, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list((out / "cells").glob("*.json"))) < 3:
        assert process.poll() is None, process.stderr.read().decode() if process.stderr else ""
        time.sleep(0.005)
    os.killpg(process.pid, signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL
    kept = {p.stem for p in (out / "cells").glob("*.json")}
    spec = load_sweep(path)
    planned = len(plan_cells(spec, robot_of(spec)))
    assert 3 <= len(kept) < planned
    resumed = run_sweep(spec, out, [], workers=2, quiet=True)
    assert resumed.done_before == len(kept) and resumed.computed == planned - len(kept)
    records = SweepStore(out).tables()["records"]
    assert len(records) == planned and records["cell"].is_unique
    reference = tmp_path / "reference"
    run_sweep(spec, reference, [], workers=1, quiet=True)
    for name, frame in SweepStore(reference).tables().items():
        pd.testing.assert_frame_equal(comparable(SweepStore(out).tables()[name]), comparable(frame), obj=name)


@pytest.mark.slow
def test_sigint_stops_the_workers_keeps_the_finished_cells_and_says_how_to_resume(tmp_path):
    path = sweep_file(tmp_path, KILLABLE)
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "bench", "sweep", str(path), "--out", str(out), "--jobs", "2",
                                "--no-report"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list((out / "cells").glob("*.json"))) < 2:
        time.sleep(0.005)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    kept = len(list((out / "cells").glob("*.json")))
    assert f"{kept} of 18 cells are kept" in err and "calbench sweep" in err
    assert json.loads((out / "env.json").read_text())["invocations"][-1]["interrupted"] is True
    children = subprocess.run(["pgrep", "-P", str(process.pid)], capture_output=True, text=True).stdout
    assert children == ""


def test_a_folder_that_is_not_a_sweep_is_refused(tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    assert main(["sweep", str(sweep_file(tmp_path, SMALL)), "--out", str(tmp_path / "out")]) == 2
    assert "not a calbench sweep" in capsys.readouterr().err
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"


@register("test-sweep-raises")
@dataclasses.dataclass(frozen=True)
class Raises:
    """Fails every case."""

    def minimize(self, problem, x0, stop, generator):
        raise RuntimeError("this method always fails")


def test_a_failing_method_is_recorded_and_the_sweep_completes(tmp_path):
    path = sweep_file(tmp_path, SMALL.replace('methods = ["lm", {name = "amlm", mu0 = [0.01, 1.0]}]',
                                              'methods = ["lm", "test-sweep-raises"]'))
    outcome = run_sweep(load_sweep(path), tmp_path / "out", [], quiet=True)
    assert outcome.failed == 8 and outcome.computed == 24
    records = SweepStore(tmp_path / "out").tables()["records"]
    failed = records[records["method"] == "test-sweep-raises"]
    assert (failed["status"] == "failed").all() and failed["message"].str.contains("always fails").all()
    assert (records.loc[records["method"] == "lm", "status"] != "failed").all()


@pytest.mark.slow
def test_ray_and_local_processes_store_identical_records(small_sweep, tmp_path):
    pytest.importorskip("ray")  # the [ray] extra; CI installs it
    spec = load_sweep(small_sweep / "sweep.toml")
    local, ray = tmp_path / "local", tmp_path / "ray"
    assert run_sweep(spec, local, [], backend="local", workers=2, quiet=True).computed == 32
    assert run_sweep(spec, ray, [], backend="ray", workers=2, quiet=True).computed == 32
    for name, frame in SweepStore(local).tables().items():
        theirs = SweepStore(ray).tables()[name]
        pd.testing.assert_frame_equal(comparable(theirs), comparable(frame), obj=name)
        pd.testing.assert_frame_equal(comparable(SweepStore(small_sweep).tables()[name]), comparable(frame), obj=name)
    backends = [h["backend"] for h in json.loads((ray / "env.json").read_text())["invocations"]]
    assert backends == ["ray"]


# --- the report ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_report_writes_the_sample_size_and_noise_figures_from_the_store(small_sweep):
    assert main(["report", str(small_sweep)]) == 0
    text = (small_sweep / "report.md").read_text()
    for figure in ("sample-size", "noise", "profiles", "critical-difference"):
        assert (small_sweep / "figures" / f"{figure}.png").stat().st_size > 10_000
        assert f"figures/{figure}.png" in text
    records = SweepStore(small_sweep).tables()["records"]
    methods = records[records["method"] != "before"]
    table = methods.pivot_table(index=["scenario", "case_size", "seed"], columns="method", values="rmse")
    ranks = table.rank(axis=1).mean()
    for method, rank in ranks.items():
        label = "M2 lm" if method == "lm" else method
        assert f"| {label} | {rank:.2f} |" in text
    median = records.loc[(records["method"] == "lm") & (records["scenario"] == "synthetic σ=0.2 mm")
                         & (records["case_size"] == 120), "rmse"].median()
    assert f"{median:.3f} [" in text


@pytest.mark.slow
def test_report_refuses_an_unfinished_sweep(tmp_path, capsys):
    out = tmp_path / "out"
    spec = load_sweep(sweep_file(tmp_path, SMALL))
    run_sweep(spec, out, [], quiet=True, )
    wider = load_sweep(sweep_file(tmp_path, SMALL.replace("seeds = 2", "seeds = 3"), "wider.toml"))
    from bench.sweeps.runner import _write_plan

    _write_plan(out, wider, plan_cells(wider, robot_of(wider)))  # planned, not run
    assert main(["report", str(out)]) == 2
    assert "16 of 48 planned cells are not computed" in capsys.readouterr().err
    assert main(["report", str(out), "--allow-partial"]) == 0
    assert "**Partial:** 16 planned cells" in (out / "report.md").read_text()


def test_performance_profiles_count_failures_as_never_within():
    rows = []
    for problem, (a, b) in enumerate([(1.0, 2.0), (3.0, 1.5), (np.nan, 1.0)]):
        for method, rmse in (("a", a), ("b", b)):
            rows.append({"scenario": "s", "model": "cable", "case_size": 120, "train_fraction": 0.8,
                         "stop_rule": "paper", "seed": problem, "case": 0, "method": method, "paper_id": "",
                         "status": "failed" if np.isnan(rmse) else "converged", "rmse": rmse,
                         "train_rmse": rmse, "seconds": 1.0})
    records = pd.DataFrame(rows)
    ratios = performance_ratios(records, pd.DataFrame())
    profiles = performance_profiles(ratios, np.array([1.0, 2.0, 100.0]))["rmse"]
    assert profiles["a"].tolist() == pytest.approx([1 / 3, 2 / 3, 2 / 3])
    assert profiles["b"].tolist() == pytest.approx([2 / 3, 1.0, 1.0])
    ranking, test = cross_ranking(records)
    assert ranking["method"].tolist() == ["a", "b"] and ranking["average_rank"].tolist() == [1.5, 1.5]
    assert test["problems"] == 2 and test["left_out"] == 1
    tied = records.assign(rmse=records["rmse"].fillna(1.0).where(records["seed"] != 0, 2.0))
    assert cross_ranking(tied)[0].set_index("method")["wins"].to_dict() == {"a": 1, "b": 2}  # a tie: both win
    never = pd.concat([records, records[records["method"] == "a"].assign(method="c", status="failed")])
    ranking, test = cross_ranking(never)
    assert ranking["method"].tolist() == ["a", "b"] and test["never_reported"] == ["c"] and test["problems"] == 2


def test_the_committed_sweep_report_is_rebuilt_from_its_store():
    """results/sweeps/size-noise: report.md is a pure function of the committed store, plan and env.json."""
    from bench.sweeps.report import load_sweep_tables, report_markdown

    folder = ROOT / "results" / "sweeps" / "size-noise"
    tables, plan = load_sweep_tables(folder)
    assert len(tables["records"]) == len(plan) == 2400 and tables["records"]["cell"].is_unique
    assert report_markdown(folder, tables, plan, figures=False) == (folder / "report.md").read_text()
    for stem in ("sample-size", "noise", "profiles", "critical-difference"):
        assert (folder / "figures" / f"{stem}.png").is_file()


def test_an_edited_store_is_refused_not_read(small_sweep, tmp_path, capsys):
    """The compaction writes each Parquet file's sha256 beside it (issue 31): a store whose records were edited
    afterwards is refused by the report and by the next sweep, naming the file; the untouched store reads."""
    copy = tmp_path / "copy"
    shutil.copytree(small_sweep, copy)
    checksums = json.loads((copy / "store" / "checksums.json").read_text())
    assert set(checksums) == {f"{name}.parquet" for name in RECORD_KINDS}
    records = pd.read_parquet(copy / "store" / "records.parquet")
    records.loc[records["method"] == "lm", "rmse"] *= 0.5  # a better LM, by hand
    records.to_parquet(copy / "store" / "records.parquet", index=False)
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert "records.parquet differs from the checksum the sweep wrote" in err and "Traceback" not in err
    with pytest.raises(RunFolderError, match="records.parquet differs"):
        SweepStore(copy).tables()
    assert len(SweepStore(small_sweep).tables()["records"]) == len(records)
