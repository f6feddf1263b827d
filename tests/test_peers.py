"""The peers comparison: ours against library solvers on the same cases (bench/performance/peers.py)."""

import dataclasses
import logging
import math
import sys

import pandas as pd
import pytest

from bench.data.datasets import synthetic_dataset
from bench.experiment.protocol import Protocol
from bench.performance.peers import PEERS, SKIPPED, peers_table, run_peers, write_peers
from optimizers import StopRule, make

# 2 cases of the paper's 120 samples, 20 iterations: every pair in a few seconds.
PROTOCOL = Protocol(cases=2, stop=StopRule(max_iter=20))


@pytest.fixture(scope="module")
def dataset():
    return synthetic_dataset()


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    """Every pair of PEERS (those of a missing library give a skipped row), run in an empty
    folder to see what the libraries leave behind; returns ``(frame, folder, root handlers)``."""
    folder = tmp_path_factory.mktemp("cwd")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(folder)
        handlers = list(logging.getLogger().handlers)
        frame = run_peers(dataset, PROTOCOL)
        return frame, folder, handlers


def rows_of(frame: pd.DataFrame, pair: str) -> pd.DataFrame:
    return frame[frame["pair"] == pair]


@pytest.mark.parametrize("pair", list(PEERS))
def test_each_installed_pair_runs_and_both_sides_improve(run, pair):
    pytest.importorskip(PEERS[pair].library)
    frame, _, _ = run
    rows = rows_of(frame, pair)
    assert list(rows["case"]) == [0, 1]
    assert (rows["status"] == "ok").all(), rows["note"].tolist()
    assert (rows["ours_rmse"] < rows["before_rmse"]).all()
    assert (rows["peer_rmse"] < rows["before_rmse"]).all()
    assert (rows["ours_seconds"] > 0).all() and (rows["peer_seconds"] > 0).all()
    assert (rows["peer_residual_evals"] > 0).all()


def test_scipy_lm_agrees_with_our_lm(run):
    """Both are exact methods: on synthetic data they reach the same validation RMSE (ours
    stops at the paper's 1e-3 mm² rule, scipy at its 1e-8 tolerances, so not to the digit)."""
    frame = run[0]
    rows = rows_of(frame, "scipy-lm")
    assert (rows["status"] == "ok").all()
    assert ((rows["peer_rmse"] / rows["ours_rmse"] - 1).abs() < 0.1).all(), rows[["ours_rmse", "peer_rmse"]]
    assert peers_table(frame).loc["scipy-lm", "rmse_ratio"] == pytest.approx(1.0, abs=0.05)
    assert (rows["peer_rmse"] < 0.1 * rows["before_rmse"]).all()


def test_scipy_budgets_and_bounds(run):
    frame, _, _ = run
    for pair in ("scipy-lm", "scipy-trf"):
        rows = rows_of(frame, pair)
        assert (rows["peer_residual_evals"] <= PROTOCOL.stop.max_iter).all()  # max_nfev = max_iter
    assert rows_of(frame, "scipy-trf")["peer_in_box"].all()
    # the two scipy pairs share one run of ours per case
    lm, trf = rows_of(frame, "scipy-lm"), rows_of(frame, "scipy-trf")
    assert list(lm["ours_seconds"]) == list(trf["ours_seconds"])


def test_pyswarms_gets_the_same_swarm_evaluations(run):
    pytest.importorskip("pyswarms")
    rows = rows_of(run[0], "pyswarms")
    swarm = make("pso").swarm_size
    assert (rows["peer_iterations"] == rows["ours_iterations"] + 1).all()
    assert (rows["peer_residual_evals"] == (rows["ours_iterations"] + 1) * swarm).all()
    assert (rows["ours_residual_evals"] == (rows["ours_iterations"] + 1) * swarm + 1).all()  # + x0
    assert rows["peer_in_box"].all()


def test_pycma_gets_the_same_generations(run):
    pytest.importorskip("cma")
    rows = rows_of(run[0], "pycma")
    assert (rows["peer_iterations"] <= rows["ours_iterations"]).all()
    assert rows["peer_in_box"].all()


def test_the_libraries_leave_the_folder_and_logging_alone(run):
    """pyswarms' Reporter would open ./report.log and replace the root logger's handlers;
    pycma would write outcmaes/ log files."""
    _, folder, handlers = run
    assert list(folder.iterdir()) == []
    assert list(logging.getLogger().handlers) == handlers


def test_filterpy_filters_mirror_ours(run):
    """Same equations, same settings, same updates: with no bound active (synthetic data) the
    library's filters land where ours do, up to rounding (the EKF) or up to filterpy's UKF
    drawing its sigma points before adding Q (ours after)."""
    pytest.importorskip("filterpy")
    frame, _, _ = run
    ekf = rows_of(frame, "filterpy-ekf")
    assert (ekf["peer_iterations"] == ekf["ours_iterations"]).all()
    assert (ekf["peer_jacobian_evals"] == ekf["ours_jacobian_evals"]).all()  # one row Jacobian per update
    assert (ekf["peer_jacobian_evals"] == ekf["ours_iterations"] * PROTOCOL.n_train).all()
    assert ((ekf["peer_rmse"] / ekf["ours_rmse"] - 1).abs() < 1e-9).all()
    ukf = rows_of(frame, "filterpy-ukf")
    assert (ukf["peer_iterations"] == ukf["ours_iterations"]).all()
    assert ((ukf["peer_rmse"] / ukf["ours_rmse"] - 1).abs() < 1e-4).all()


def test_table_ratios_are_recomputable_from_its_own_columns(run, tmp_path):
    frame, _, _ = run
    table = peers_table(frame)
    ran = table[table["cases"] > 0]
    assert "scipy-lm" in ran.index
    assert ran["time_ratio"].to_numpy() == pytest.approx((ran["peer_seconds"] / ran["ours_seconds"]).to_numpy())
    assert ran["rmse_ratio"].to_numpy() == pytest.approx((ran["peer_rmse"] / ran["ours_rmse"]).to_numpy())
    ok = frame[frame["status"] == "ok"]
    for pair, row in ran.iterrows():
        rows = ok[ok["pair"] == pair]
        assert row["cases"] == len(rows)
        assert row["ours_seconds"] == pytest.approx(rows["ours_seconds"].median())
        assert row["peer_rmse"] == pytest.approx(rows["peer_rmse"].mean())
    # the written files: peers.csv gives back the same table; peers.md shows ratios of its columns
    write_peers(frame, tmp_path)
    again = peers_table(pd.read_csv(tmp_path / "peers.csv"))
    assert again["time_ratio"].to_numpy() == pytest.approx(table["time_ratio"].to_numpy(), nan_ok=True)
    assert list(again["peer_in_box"]) == list(table["peer_in_box"])
    lines = [line for line in (tmp_path / "peers.md").read_text().splitlines() if line.startswith("| ")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    for line in lines[2:]:  # after the header and the rule
        cells = dict(zip(header, (c.strip() for c in line.strip("|").split("|"))))
        if cells["cases"] == "0":
            continue
        for ratio, peer, ours in (("time_ratio", "peer_seconds", "ours_seconds"),
                                  ("rmse_ratio", "peer_rmse", "ours_rmse")):
            assert float(cells[ratio]) == pytest.approx(float(cells[peer]) / float(cells[ours]),
                                                        rel=2e-3), (line, ratio)


def test_a_missing_library_gives_a_skipped_row(dataset, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pyswarms", None)  # `import pyswarms` now raises ImportError
    unknown = dataclasses.replace(PEERS["scipy-lm"], name="scipy-vs-nothing", ours="no-such-method")
    frame = run_peers(dataset, Protocol(cases=1, case_size=60), pairs=["pyswarms", unknown])
    assert list(frame["pair"]) == ["pyswarms", "scipy-vs-nothing"]
    assert (frame["status"] == SKIPPED).all() and frame["case"].isna().all()
    assert "pyswarms is not installed" in frame["note"].iloc[0]
    assert "'no-such-method' is not registered" in frame["note"].iloc[1]
    table = peers_table(frame)
    assert list(table["cases"]) == [0, 0] and table["time_ratio"].isna().all()
    write_peers(frame, tmp_path)
    text = (tmp_path / "peers.md").read_text()
    assert "pyswarms is not installed" in text and "| pyswarms |" in text


def test_a_peer_that_raises_gives_a_failed_row(dataset):
    def broken(*args):
        raise RuntimeError("library exploded")

    pair = dataclasses.replace(PEERS["scipy-lm"], name="broken", solve=broken)
    frame = run_peers(dataset, Protocol(cases=1, case_size=60), pairs=[pair])
    row = frame.iloc[0]
    assert row["status"] == "failed" and "RuntimeError: library exploded" in row["note"]
    assert math.isfinite(row["ours_rmse"]) and pd.isna(row["peer_rmse"])
    assert peers_table(frame).loc["broken", "cases"] == 0
