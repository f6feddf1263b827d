"""A method that kills its worker process (``os._exit``, as a segfault or the OOM killer would) fails its own
cell of a ``--jobs`` run, and nothing else: the run completes with every other record as one job computes it."""

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from bench.experiment.cells import WORKER_DIED, worker_died_cell
from bench.records import frames
from bench.storage.run_folder import validate_run
from bench.sweeps.store import SweepStore

ROOT = Path(__file__).resolve().parents[1]
RAW = ("records", "params", "traces", "residuals", "cases")
DIES = "test-dies"
KEY = ["method", "case", "stop_rule"]

PLUGIN = textwrap.dedent('''
    import dataclasses, os
    from optimizers import make, register

    @register("test-dies")
    @dataclasses.dataclass(frozen=True)
    class Dies:
        """lm, except that it ends its process on the case and stop rule of $CALBENCH_TEST_DIES_AT ("1:paper")."""

        def minimize(self, problem, x0, stop, generator):
            if os.environ.get("CALBENCH_TEST_DIES_AT") == f"{generator.initial_seed()}:{stop.rule}":
                os._exit(3)
            return make("lm").minimize(problem, x0, stop, generator)

    @register("test-dies-stacked", capabilities={"batched"})
    @dataclasses.dataclass(frozen=True)
    class DiesStacked:
        """ekf on stacks, except that it ends its process where a problem's generator is $CALBENCH_TEST_DIES_AT's."""

        def minimize(self, problem, x0, stop, generator):
            if os.environ.get("CALBENCH_TEST_DIES_AT") == f"{generator.initial_seed()}:{stop.rule}":
                os._exit(3)
            return make("ekf").minimize(problem, x0, stop, generator)

        def minimize_stack(self, stack, x0, stop, generators):
            if any(os.environ.get("CALBENCH_TEST_DIES_AT") == f"{g.initial_seed()}:{stop.rule}" for g in generators):
                os._exit(3)
            return make("ekf").minimize_stack(stack, x0, stop, generators)
''')


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    """A folder holding an installed distribution whose entry point registers ``test-dies``: on PYTHONPATH, the
    worker processes load it too."""
    folder = tmp_path_factory.mktemp("plugin")
    (folder / "dies_plugin.py").write_text(PLUGIN)
    dist = folder / "calbench_dies_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: calbench-dies-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[calbench.optimizers]\n{DIES} = dies_plugin\n")
    return folder


def environment(plugin_path: Path, dies_at: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "CALBENCH_TEST_DIES_AT"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(plugin_path), env.get("PYTHONPATH")) if p)
    if dies_at is not None:
        env["CALBENCH_TEST_DIES_AT"] = dies_at
    return env


def calbench(plugin_path: Path, dies_at: str | None, *argv: str) -> subprocess.CompletedProcess:
    """``calbench *argv`` in a subprocess; ``timeout``: a run that hangs fails the test instead of the CI."""
    return subprocess.run([sys.executable, "-m", "bench", *argv], cwd=ROOT, capture_output=True, text=True,
                          env=environment(plugin_path, dies_at), timeout=300)


def without_the_dead_cell(frame: pd.DataFrame) -> pd.DataFrame:
    if "method" in frame.columns:
        frame = frame[~((frame["method"] == DIES) & (frame["case"] == 1))]
    return frame.drop(columns=["seconds"], errors="ignore").reset_index(drop=True)


@pytest.mark.slow
def test_a_method_that_kills_its_worker_fails_that_cell_and_the_run_completes(plugin_path, tmp_path):
    argv = ["run", "--methods", f"lm,{DIES},pso", "--cases", "3", "--quiet"]
    one = calbench(plugin_path, None, *argv, "--out", str(tmp_path / "one"))
    assert one.returncode == 0, one.stderr
    two = calbench(plugin_path, "1:paper", *argv, "--jobs", "2", "--out", str(tmp_path / "two"))
    assert two.returncode == 0, two.stderr
    assert f"failed: {DIES} case 1: {WORKER_DIED}" in two.stdout
    assert validate_run(tmp_path / "two") == []
    records = pd.read_csv(tmp_path / "two" / "records.csv").set_index(["method", "case"])
    dead = records.loc[(DIES, 1)]
    assert dead["status"] == "failed" and dead["message"] == WORKER_DIED and pd.isna(dead["rmse"])
    assert (records.drop(index=(DIES, 1))["status"] != "failed").all()
    for name in RAW:  # the rest as one job computes it (the cells after the dead one in its task too: pso case 1)
        theirs, mine = (pd.read_csv(tmp_path / run / f"{name}.csv") for run in ("one", "two"))
        pd.testing.assert_frame_equal(without_the_dead_cell(mine), without_the_dead_cell(theirs), check_exact=True,
                                      obj=name)


LIBRARY_RUN = textwrap.dedent('''
    import os, pickle, sys
    import torch
    from bench.data.datasets import synthetic_dataset
    from bench.experiment.harness import Protocol, run_experiment
    from optimizers import StopRule

    torch.set_num_threads(1)  # as the CLI (--threads 1): a reduction over two threads may split differently
    protocol = Protocol(cases=2, rankings=(StopRule(rule="relative", max_iter=40),))  # the order, not the fit
    one = run_experiment(synthetic_dataset(), ["lm", "test-dies", "pso"], protocol)
    os.environ["CALBENCH_TEST_DIES_AT"] = "1:relative"  # before the fork server starts: the workers see it
    two = run_experiment(synthetic_dataset(), ["lm", "test-dies", "pso"], protocol, jobs=2)
    with open(sys.argv[1], "wb") as f:
        pickle.dump((one, two), f)
''')


@pytest.mark.slow
def test_without_a_sink_the_cells_come_back_in_the_order_of_one_job(plugin_path, tmp_path):
    """``run_experiment(jobs=2)`` without a sink: the cells of a task whose worker died are in the list, the dead
    one failed, and the list is in the order of one job (here the second stop rule's task of case 1 dies)."""
    done = subprocess.run([sys.executable, "-c", LIBRARY_RUN, str(tmp_path / "cells.pickle")], cwd=ROOT,
                          capture_output=True, text=True, env=environment(plugin_path, None), timeout=300)
    assert done.returncode == 0, done.stderr
    one, two = pickle.loads((tmp_path / "cells.pickle").read_bytes())
    keys = [(cell.record.method, cell.record.case, cell.record.stop_rule) for cell in one]
    assert [(cell.record.method, cell.record.case, cell.record.stop_rule) for cell in two] == keys
    dead = keys.index((DIES, 1, "relative"))
    assert_same_cells([two[dead]], [worker_died_cell(1, DIES, "relative")])
    assert_same_cells(two[:dead] + two[dead + 1:], one[:dead] + one[dead + 1:])


def assert_same_cells(mine: list, theirs: list) -> None:
    for name, frame in frames(theirs).items():
        pd.testing.assert_frame_equal(frames(mine)[name].drop(columns=["seconds"], errors="ignore"),
                                      frame.drop(columns=["seconds"], errors="ignore"), check_exact=True, obj=name)


def test_a_paper_method_that_kills_its_worker_keeps_its_paper_id():
    cell = worker_died_cell(4, "lm", "paper")
    assert (cell.record.method, cell.record.paper_id, cell.record.case, cell.record.status) == ("lm", "M2", 4, "failed")
    assert worker_died_cell(4, "lm:mu0=1", "paper").record.paper_id == ""
    assert worker_died_cell(0, "before", "paper").record.paper_id == ""


SWEEP = """
name = "dies"
data = ["synthetic"]
methods = ["lm", "test-dies"]
seeds = 3
case_size = [120]
noise_mm = [0.2]
"""


@pytest.mark.slow
def test_a_sweep_cell_that_kills_its_worker_is_recorded_as_failed(plugin_path, tmp_path):
    """The same recovery in a local sweep (:func:`bench.sweeps.executors.run_local`): the cell of seed 1 fails."""
    (tmp_path / "sweep.toml").write_text(SWEEP)
    out = tmp_path / "out"
    done = calbench(plugin_path, "1000003:paper", "sweep", str(tmp_path / "sweep.toml"), "--out", str(out),
                    "--jobs", "2", "--quiet", "--no-report")  # the generator seed of seed 1, case 0
    assert done.returncode == 0, done.stderr
    records = SweepStore(out).tables()["records"].set_index(["method", "seed"])
    assert len(records) == 3 * 3
    dead = records.loc[(DIES, 1)]
    assert dead["status"] == "failed" and "the worker process died running this cell alone" in dead["message"]
    assert (records.drop(index=(DIES, 1))["status"] != "failed").all()


@pytest.mark.slow
def test_a_sweep_stack_that_kills_its_worker_runs_as_its_cells_and_fails_only_the_culprit(plugin_path, tmp_path):
    """A batched method's stack of three seeds kills its worker, in the pool and alone: its cells then run one by
    one, and only the cell of seed 1 is recorded as failed; the other two have the records of a sweep without it."""
    (tmp_path / "sweep.toml").write_text(SWEEP.replace(f'"{DIES}"', '"test-dies-stacked"'))
    out = tmp_path / "out"
    done = calbench(plugin_path, "1000003:paper", "sweep", str(tmp_path / "sweep.toml"), "--out", str(out),
                    "--jobs", "2", "--quiet", "--no-report")
    assert done.returncode == 0, done.stderr
    records = SweepStore(out).tables()["records"].set_index(["method", "seed"])
    dead = records.loc[("test-dies-stacked", 1)]
    assert dead["status"] == "failed" and "the worker process died running this cell alone" in dead["message"]
    survivors = records.drop(index=("test-dies-stacked", 1))
    assert (survivors["status"] != "failed").all() and len(survivors) == len(records) - 1
    clean = tmp_path / "clean"
    assert calbench(plugin_path, None, "sweep", str(tmp_path / "sweep.toml"), "--out", str(clean), "--jobs", "1",
                    "--quiet", "--no-report").returncode == 0
    theirs = SweepStore(clean).tables()["records"].set_index(["method", "seed"])
    for seed in (0, 2):
        assert survivors.loc[("test-dies-stacked", seed), "rmse"] == pytest.approx(
            theirs.loc[("test-dies-stacked", seed), "rmse"], rel=1e-9)
