"""Protocols that say what they measure: whole sessions held out (``--split sessions``) and the methods' seed varied
alone (``--method-seed``)."""

import json

import pandas as pd
import pytest

from bench.cli.main import main
from bench.data.scenarios import lookup
from bench.experiment.protocol import Protocol, case_seed, make_cases

SESSIONS = tuple(f"s{k // 10}" for k in range(200))  # 20 sessions of 10 rows


def test_a_session_split_holds_out_whole_sessions():
    """No validation row shares its session with a training row; the sizes are the protocol's; the draw is seeded."""
    protocol = Protocol(cases=6, case_size=60, split="sessions", seed=3)
    cases = make_cases(len(SESSIONS), protocol, SESSIONS)
    for case in cases:
        train = {SESSIONS[i] for i in case.train.tolist()}
        validation = {SESSIONS[i] for i in case.validation.tolist()}
        assert not train & validation
        assert len(case.train) == 48 and len(case.validation) == 12 and len(set(case.train.tolist())) == 48
        assert len(validation) == 2  # 12 validation rows need two sessions of 10
    again = make_cases(len(SESSIONS), protocol, SESSIONS)
    assert all(a.train.tolist() == b.train.tolist() and a.validation.tolist() == b.validation.tolist()
               for a, b in zip(cases, again))
    assert len({tuple(sorted(c.validation.tolist())) for c in cases}) > 1  # the cases hold out other sessions


def test_the_random_split_is_the_papers_draw_whatever_the_sessions():
    plain = make_cases(200, Protocol(cases=3, case_size=60))
    with_sessions = make_cases(200, Protocol(cases=3, case_size=60), SESSIONS)
    assert all(a.train.tolist() == b.train.tolist() for a, b in zip(plain, with_sessions))


@pytest.mark.parametrize("sessions, message", [
    ((), "needs the data's measurement sessions"),
    (("one",) * 200, "at least two; these data have 1 session"),
    (tuple(f"s{k // 30}" for k in range(60)), "the other sessions hold 30 rows, fewer than the 48 a case trains on"),
])
def test_a_session_split_that_cannot_be_drawn_says_why(sessions, message):
    with pytest.raises(ValueError, match=message):
        make_cases(len(sessions) or 200, Protocol(cases=2, case_size=60, split="sessions"), sessions)


def test_robotcali_new_sessions_validate_in_sessions_the_fit_has_not_seen():
    """RobotCali-new's 51 detected sessions (the wrist held still): under the session split none is shared."""
    dataset = lookup("robotcali-new").dataset()
    assert dataset.group_source == "detected" and len(set(dataset.groups)) > 10
    for case in make_cases(len(dataset), Protocol(split="sessions"), dataset.groups):
        train = {dataset.groups[i] for i in case.train.tolist()}
        assert not train & {dataset.groups[i] for i in case.validation.tolist()}
    def sessions(rows):
        return {dataset.groups[i] for i in rows.tolist()}

    shared = [len(sessions(case.train) & sessions(case.validation))
              for case in make_cases(len(dataset), Protocol(), dataset.groups)]
    assert min(shared) > 0  # the paper's random split shares sessions in every case


def test_the_method_seed_changes_the_generators_and_keeps_the_cases():
    base, other = Protocol(seed=4), Protocol(seed=4, method_seed=9)
    cases, their_cases = make_cases(1042, base), make_cases(1042, other)
    assert all(a.train.tolist() == b.train.tolist() for a, b in zip(cases, their_cases))
    assert [case_seed(base, c) for c in cases] != [case_seed(other, c) for c in cases]
    assert [case_seed(Protocol(seed=9), c) for c in cases] == [case_seed(other, c) for c in cases]
    assert case_seed(Protocol(seed=4, method_seed=4), cases[1], 2) == case_seed(base, cases[1], 2)
    assert "method_seed" not in base.describe() and other.describe()["method_seed"] == 9


def test_run_and_table_take_the_split_and_the_method_seed(tmp_path):
    """``calbench table --split sessions --method-seed 5``: env.json records both, report.md says what the
    validation rows measure, the cases are session-disjoint; PSO's records change with the method seed alone."""
    out = tmp_path / "sessions"
    assert main(["table", "--scenario", "robotcali-new", "--split", "sessions", "--method-seed", "5", "--methods",
                 "lm,pso", "--cases", "3", "--rankings", "", "--repeats", "1", "--quiet", "--jobs", "1",
                 "--out", str(out)]) == 0
    env = json.loads((out / "env.json").read_text())
    assert env["split"]["rows"] == "sessions" and env["method_seed"] == 5
    report = (out / "report.md").read_text()
    assert "whole measurement sessions held out (`--split sessions`)" in report and "--method-seed 5" in report
    plain = tmp_path / "plain"
    assert main(["run", "--scenario", "robotcali-new", "--split", "sessions", "--methods", "lm,pso", "--cases", "3",
                 "--quiet", "--jobs", "1", "--out", str(plain)]) == 0
    cases = [pd.read_csv(folder / "cases.csv") for folder in (out, plain)]
    pd.testing.assert_frame_equal(cases[0], cases[1])
    records = [pd.read_csv(folder / "records.csv").set_index(["method", "case"]) for folder in (out, plain)]
    assert (records[0].loc["lm", "rmse"] - records[1].loc["lm", "rmse"]).abs().max() < 1e-9  # deterministic
    assert (records[0].loc["pso", "rmse"] != records[1].loc["pso", "rmse"]).any()


@pytest.mark.slow
def test_a_table_on_data_with_sessions_reports_both_protocols(tmp_path):
    """``calbench table`` on RobotCali-new (51 detected sessions) also runs the methods with whole sessions held out,
    into ``sessions/`` (a run folder of its own that validates), and report.md puts both side by side, its numbers
    the means of the two records.csv; ``calbench report`` rebuilds the same; ``--no-sessions`` leaves it out."""
    from bench.storage.run_folder import validate_run

    out = tmp_path / "both"
    argv = ["table", "--scenario", "robotcali-new", "--methods", "lm", "--cases", "3", "--rankings", "", "--repeats",
            "1", "--quiet", "--jobs", "1"]
    assert main([*argv, "--out", str(out)]) == 0
    assert validate_run(out) == [] and validate_run(out / "sessions") == []
    assert not list(out.glob(".*.lock"))
    companion = json.loads((out / "sessions" / "env.json").read_text())
    assert companion["split"]["rows"] == "sessions" and "--split sessions" in companion["command"]
    report = (out / "report.md").read_text()
    section = report.split("## Held-out sessions")[1].split("\n## ")[0]
    random_rows = pd.read_csv(out / "records.csv").groupby("method")["rmse"].mean()
    held_out = pd.read_csv(out / "sessions" / "records.csv").groupby("method")["rmse"].mean()
    assert f"| M2 lm | {random_rows['lm']:.3f} | {held_out['lm']:.3f} | {held_out['lm'] - random_rows['lm']:+.3f} |" \
        in section
    assert main(["report", str(out)]) == 0 and (out / "report.md").read_text() == report
    alone = tmp_path / "alone"
    assert main([*argv, "--no-sessions", "--out", str(alone)]) == 0
    assert not (alone / "sessions").exists()
    assert "no leave-sessions-out companion" in (alone / "report.md").read_text()


def test_the_row_check_counts_residuals_and_leaves_the_base_set_to_the_data(tmp_path, capsys):
    """A tracker row gives three residuals: 24 training rows (72 residuals) identify the tracker scenario's 33
    parameters, which the former count of rows refused; a cable row gives one, and 24 rows stay too few for 27
    unless --params base lets the data say how many they determine; --fix counts the parameters left free."""
    quick = ["--methods", "lm", "--cases", "1", "--case-size", "30", "--quiet"]
    assert main(["run", "--scenario", "irb120-tracker", *quick, "--out", str(tmp_path / "tracker")]) == 0
    assert main(["run", *quick, "--out", str(tmp_path / "cable")]) == 2
    err = capsys.readouterr().err
    assert "trains on 24 rows, too few for 27 free parameters" in err and "--case-size at least 35" in err
    assert main(["run", *quick, "--params", "base", "--out", str(tmp_path / "base")]) == 0
    fixed = ["--fix", "dalpha6,dtheta6,da6,dd6"]  # 23 left free: 24 rows suffice
    assert main(["run", *quick, *fixed, "--out", str(tmp_path / "fixed")]) == 0


def test_a_companion_the_sessions_cannot_serve_leaves_nothing_behind(tmp_path, capsys):
    """RobotCali.xlsx's sessions cannot make 120-row leave-sessions-out cases: the table warns, goes on without the
    companion and leaves no staging folder of it in the run folder."""
    out = tmp_path / "small"
    assert main(["table", "--scenario", "robotcali-130", "--methods", "lm", "--cases", "2", "--rankings", "",
                 "--repeats", "1", "--no-box-study", "--quiet", "--jobs", "1", "--out", str(out)]) == 0
    assert "warning: no companion run in sessions/" in capsys.readouterr().err
    assert not (out / "sessions").exists() and not list(out.glob(".*"))
