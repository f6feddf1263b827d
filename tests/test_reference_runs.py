"""The committed reference runs: every table and report.md is rebuilt from their raw records."""

import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch

from bench.reporting.report import build_report
from bench.storage.run_folder import validate_run

REFERENCE = Path(__file__).resolve().parents[1] / "results" / "reference"
RAW = ("records.csv", "params.csv", "traces.csv", "residuals.csv", "cases.csv", "optimum.csv", "identify.csv",
       "env.json", "run.json")


ADEQUACY = ("diagnose.json", "baseline-records.csv", "baseline-sessions-records.csv")  # `table --diagnosis/--baseline`


@pytest.mark.parametrize("name", [name if name == "robotcali-130" else pytest.param(name, marks=pytest.mark.slow)
                                  for name in ("robotcali-new", "robotcali-130", "synthetic", "robotcali-new-base",
                                               "robotcali-new-group", "robotcali-new-toolgroup")])
def test_reference_report_rebuilds_from_raw_records(name, tmp_path):
    committed = REFERENCE / name
    for raw in RAW + tuple(a for a in ADEQUACY if (committed / a).is_file()):
        shutil.copy(committed / raw, tmp_path / raw)
    for companion in ("sessions", "wide-box"):  # leave-sessions-out and the box x10: run folders of their own
        if (committed / companion).is_dir():
            shutil.copytree(committed / companion, tmp_path / companion)
            assert validate_run(tmp_path / companion) == []
    assert validate_run(tmp_path) == []
    build_report(tmp_path)
    for derived in ("report.md", "table5.md", "table6.md", "table7.md", "friedman.md", "table6.csv", "table7.csv"):
        assert (tmp_path / derived).read_text() == (committed / derived).read_text(), derived


def test_the_suite_report_rebuilds_from_the_scenarios_raw_records(tmp_path):
    """results/reference/suite (`calbench table --scenario all --rankings ''`, every built-in scenario): its
    report.md from the raw files."""
    import json

    from bench.data.scenarios import BUILT_INS
    from bench.sweeps.suite import build_suite_report

    committed = REFERENCE / "suite"
    manifest = json.loads((committed / "suite.json").read_text())
    assert manifest["scenarios"] == [s.name for s in BUILT_INS] and manifest["skipped"] == {}
    shutil.copy(committed / "suite.json", tmp_path / "suite.json")
    for name in manifest["scenarios"]:
        (tmp_path / name).mkdir()
        for raw in RAW:
            shutil.copy(committed / name / raw, tmp_path / name / raw)
        assert validate_run(tmp_path / name) == []
    build_suite_report(tmp_path)
    assert (tmp_path / "report.md").read_text() == (committed / "report.md").read_text()
    rows = []
    for name in manifest["scenarios"]:
        records = pd.read_csv(committed / name / "records.csv")
        records = records[(records["method"] != "before") & (records["stop_rule"] == "paper")
                          & (records["repeat"] == 0)]  # the paper's tables and the suite's ranks read repeat 0
        rows.append(records.assign(scenario=name, label=records["paper_id"] + " " + records["method"]))
    table = pd.concat(rows).pivot_table(index=["scenario", "case"], columns="label", values="rmse")
    assert table.shape == (10 * len(manifest["scenarios"]), 9)  # the nine methods on every scenario x case
    text = (committed / "report.md").read_text()
    for label, rank in table.rank(axis=1).mean().items():
        assert f"| {label} | {rank:.2f} |" in text


def test_robotcali_new_table6_is_the_mean_of_the_records():
    run = REFERENCE / "robotcali-new"
    records = pd.read_csv(run / "records.csv")
    # nine methods under four rules, the five stochastic ones five times (`table`'s default --repeats 5)
    assert len(records) == 10 * (1 + 9 * 4 + 5 * 4 * 4) and (records["status"] != "failed").all()
    assert set(records.loc[records["repeat"] > 0, "method"]) == {"pso", "ekf-icmaes", "lm-bas", "bipso", "amlm-bipso"}
    records = records[(records["stop_rule"] == "paper") & (records["repeat"] == 0)]  # Table 6 reads repeat 0
    table6 = pd.read_csv(run / "table6.csv").set_index("method")
    means = records.groupby("method")[["rmse", "mae", "max", "seconds"]].mean()
    for column in means.columns:
        pd.testing.assert_series_equal(table6.loc[means.index, f"{column}_mean"], means[column], check_names=False)
    assert (means.drop("before")["rmse"] < means.loc["before", "rmse"]).all()


def test_robotcali_new_lm_stops_within_one_percent_of_the_best_known_optimum():
    """The fair-comparison issue's bar: lm's mean training objective under the paper's rule is at most
    1.01 times the best known inside the box, and the reference optimum is no worse than scipy trf."""
    from scipy.optimize import least_squares

    from bench.data.datasets import load_table
    from bench.experiment.cells import setup_case
    from bench.experiment.protocol import Protocol, make_cases

    run = REFERENCE / "robotcali-new"
    records = pd.read_csv(run / "records.csv")
    optimum = pd.read_csv(run / "optimum.csv").query("variant == 'box'").set_index("case")  # the box study apart
    lm = records[(records["method"] == "lm") & (records["stop_rule"] == "paper")].set_index("case")  # deterministic
    best = pd.concat([optimum["loss"], (records["train_rmse"] ** 2).groupby(records["case"]).min()], axis=1).min(axis=1)
    assert (lm["train_rmse"] ** 2).mean() <= 1.01 * best.mean()
    assert (lm["train_rmse"] ** 2 / best).max() < 1.01
    # scipy trf inside the same box from the same start, its default budget, on case 0
    data = load_table(Path(__file__).resolve().parents[2] / "shared" / "data" / "robotcali" / "RobotCali-new.xlsx")
    problem = setup_case(data, make_cases(len(data), Protocol())[0]).problem
    fun = lambda x: problem.residuals(torch.from_numpy(x)[None])[0].numpy()  # noqa: E731
    jac = lambda x: problem.jacobian(torch.from_numpy(x)[None])[0].numpy()  # noqa: E731
    fit = least_squares(fun, problem.x0.numpy(), jac=jac, bounds=(problem.lower.numpy(), problem.upper.numpy()),
                        method="trf")
    assert optimum.loc[0, "loss"] <= float((fit.fun**2).mean()) * (1 + 1e-12)


DETERMINISTIC = ("ekf", "lm", "ukf-vslm", "lm-bas", "amlm")
"""The paper's methods that draw no random number: their reference records are a function of the data, the
protocol and the code, to rounding, on any machine."""
STOCHASTIC = ("pso", "ekf-icmaes", "bipso", "amlm-bipso")
"""The paper's methods that draw random numbers (one seed per case): a rounding of another CPU can turn a swarm
into another run, so only their distribution over the cases is a conclusion."""
CONCLUSION_RTOL = 1e-6
"""How far a deterministic method's validation RMSE may move from the committed reference on another CPU, another
BLAS or after a change that only reorders floating-point operations: their rounding (about 1e-12 relative here)
with room, far below the differences between methods (0.1 % and more)."""
STOCHASTIC_MEDIAN_RTOL = 0.10
"""How far a stochastic method's median validation RMSE over the ten cases may move: another CPU's rounding is
another seed for a swarm, and the medians of five seeds (``calbench table --repeats 5``, paper rule) span 2.44–2.57
mm for BIPSO (5.3 %), 2.089–2.112 mm for PSO and 2.016–2.039 mm for EKF-ICMA-ES (per-case SD over the seeds 0.067,
0.032 and 0.022 mm); twice BIPSO's span."""


@pytest.mark.slow
def test_robotcali_new_conclusions_hold_on_this_machine(robotcali_new):
    """The committed RobotCali-new reference, recomputed here under the paper's rule. For the methods that draw no
    random number, each case's RMSE is within :data:`CONCLUSION_RTOL` of the committed one, so the per-method
    medians and the order of the methods by their mean are the committed ones. For the stochastic ones, each
    method's median is within :data:`STOCHASTIC_MEDIAN_RTOL`, and a method whose committed median is more than
    twice that apart from another's keeps its side of it. Records are robust to rounding, not bit-exact: this
    passes on a CPU other than the one that wrote them."""
    from bench.data.datasets import load_table
    from bench.experiment.harness import run_experiment
    from bench.experiment.protocol import Protocol

    committed = pd.read_csv(REFERENCE / "robotcali-new" / "records.csv")
    committed = committed[(committed["stop_rule"] == "paper") & (committed["repeat"] == 0)]
    committed = committed.set_index(["method", "case"])["rmse"]
    cells = run_experiment(load_table(robotcali_new), list(DETERMINISTIC + STOCHASTIC), Protocol())
    here = pd.Series({(c.record.method, c.record.case): c.record.rmse for c in cells if c.record.method != "before"})
    assert len(here) == 10 * len(DETERMINISTIC + STOCHASTIC)
    expected = committed.loc[here.index]
    exact, expected_exact = here.loc[list(DETERMINISTIC)], expected.loc[list(DETERMINISTIC)]
    moved = (exact - expected_exact).abs()
    assert (moved <= CONCLUSION_RTOL * expected_exact).all(), moved.max()
    medians, committed_medians = here.groupby(level=0).median(), expected.groupby(level=0).median()
    pd.testing.assert_series_equal(medians[list(DETERMINISTIC)], committed_medians[list(DETERMINISTIC)],
                                   rtol=CONCLUSION_RTOL, check_names=False)
    for method in STOCHASTIC:
        assert abs(medians[method] / committed_medians[method] - 1) <= STOCHASTIC_MEDIAN_RTOL, method
    means, committed_means = here.groupby(level=0).mean(), expected.groupby(level=0).mean()
    for a in DETERMINISTIC:  # every pair the committed means tell apart is in the same order here
        for b in DETERMINISTIC:
            if committed_means[a] < committed_means[b] * (1 - 10 * CONCLUSION_RTOL):
                assert means[a] < means[b], (a, b)
    for a in STOCHASTIC:
        for b in DETERMINISTIC + STOCHASTIC:
            if committed_medians[a] < committed_medians[b] * (1 - 2 * STOCHASTIC_MEDIAN_RTOL):
                assert medians[a] < medians[b], (a, b)
            if committed_medians[b] < committed_medians[a] * (1 - 2 * STOCHASTIC_MEDIAN_RTOL):
                assert medians[b] < medians[a], (b, a)


def test_an_undefined_wilcoxon_test_is_not_counted_as_a_changed_verdict():
    """RobotCali-new: AMLM's ten differences from M9 are exactly 0 under the budget rule, so its test there is
    undefined; the stop-rule section names it apart and counts the verdicts that change among defined tests."""
    from bench.reporting.stop_rule_robustness import verdicts
    from bench.reporting.tables import load_run, stop_rules

    run = load_run(REFERENCE / "robotcali-new")
    rules = [rule["rule"] for rule in stop_rules(run.env)]
    assert rules == ["paper", "relative", "budget", "budget-evals"]
    methods = [m for m in run.records["method"].unique() if m != "before"]
    table = verdicts(run.all_records, rules, "amlm-bipso", methods).set_index("other")
    assert table.loc["amlm", "budget"] == "undefined"
    changed = [m for m, row in table.iterrows() if len(set(row[rules]) - {"undefined"}) > 1]
    report = (REFERENCE / "robotcali-new" / "report.md").read_text()
    assert f"{len(changed)} of {len(table)} Wilcoxon verdicts change with the stop rule" in report
    assert "not counted as a change: M7 amlm." in report


def test_robotcali_new_counts_derivatives_so_the_swarm_gets_five_times_the_iterations():
    """The committed RobotCali-new reference runs every method under both budget counts: with a Jacobian row
    counted as its 27 columns (``budget``, 300,000) PSO and BIPSO get at least five times the iterations of the
    former count (``budget-evals``, 50,000, a Jacobian row counting one), while the LM's stay within its own stop."""
    records = pd.read_csv(REFERENCE / "robotcali-new" / "records.csv")
    records = records[records["repeat"] == 0]
    iterations = records.pivot_table(index="method", columns="stop_rule", values="iterations")
    for swarm in ("pso", "bipso"):
        assert iterations.loc[swarm, "budget"] >= 5 * iterations.loc[swarm, "budget-evals"], swarm
    spent = records[(records["stop_rule"] == "budget") & (records["method"] == "pso")]
    assert (spent["pose_evals"] <= 300_000 + 100 * 96).all()  # a residual row counts one: the swarm's whole spend


def test_the_parameters_on_the_box_are_counted_from_the_raw_files():
    """RobotCali-new: the reference optimum has 13–17 of its 27 DH and port parameters on the ±5 mm / ±8° box
    (the issue's count), and bench.reporting.box counts the same from optimum.csv and params.csv by hand."""
    from bench.reporting.box import bound_counts
    from bench.reporting.tables import load_run

    run = load_run(REFERENCE / "robotcali-new")
    optimum = pd.read_csv(REFERENCE / "robotcali-new" / "optimum.csv").query("variant == 'box'").set_index("case")
    starts = run.params[run.params["method"] == "before"].set_index("case")
    names = [c for c in starts.columns if c[:2] in ("da", "dd", "PE") or c.startswith(("dalpha", "dtheta"))]
    half = pd.Series({n: 8.0 if n.startswith(("dalpha", "dtheta")) else 5.0 for n in names})
    by_hand = ((optimum[names] - starts[names]).abs() >= half * (1 - 2e-3)).sum(axis=1)
    counted = bound_counts(run, optimum.reset_index())
    assert len(names) == 27 and counted.to_dict() == by_hand.astype(float).to_dict()
    assert 13 <= counted.min() and counted.max() <= 17
    report = (REFERENCE / "robotcali-new" / "report.md").read_text()
    assert f"At the reference optimum {counted.mean():.1f} of the 27 boxed parameters lie on a bound" in report


def test_the_group_models_advantage_does_not_survive_held_out_sessions():
    """The issue's bar: per-session offsets (`cable+group`) beat the plain model on random rows (they validate
    inside known sessions), and lose to it with whole sessions held out; report.md says so in words. Recomputed from
    the four records.csv (paper rule, repeat 0): best method's mean validation RMSE."""
    def best(path):
        records = pd.read_csv(path)
        records = records[(records["stop_rule"] == "paper") & (records["repeat"] == 0)]
        records = records[records["method"] != "before"]
        return records.groupby("method")["rmse"].mean().min()

    group, plain = REFERENCE / "robotcali-new-group", REFERENCE / "robotcali-new"
    assert best(group / "records.csv") < best(plain / "records.csv")
    assert best(group / "sessions" / "records.csv") > best(plain / "sessions" / "records.csv")
    report = (group / "report.md").read_text()
    assert "The advantage of the per-session offsets is reversed" in report
    assert f"with sessions held out {best(group / 'sessions' / 'records.csv'):.3f} mm against " \
           f"{best(plain / 'sessions' / 'records.csv'):.3f} mm" in report
