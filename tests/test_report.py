"""The report rebuilt from the hand-made run folder tests/fixtures/run_small.

The fixture: methods "lm>bipso" (no paper id, listed first in records.csv), "amlm-bipso"
(M9), "lm" (M2) and the baseline "before"; four cases of 12 samples (8 train, 4
validation); lm>bipso failed on case 2; synthetic data, so the known-truth columns are set.
"""

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.reporting import figures, tables
from bench.reporting import published as paper
from bench.reporting.report import build_report, report_markdown
from bench.reporting.stop_rule_robustness import best_known

FIXTURE = Path(__file__).parent / "fixtures" / "run_small"
OUTPUTS = [f"{name}.{ext}" for name in ("table5", "table6", "table7", "friedman") for ext in ("md", "csv")] + [
    f"fig{n}.{ext}" for n in (3, 4, 5) for ext in ("png", "svg")] + ["report.md"]


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("run") / "run_small"
    shutil.copytree(FIXTURE, run_dir)
    build_report(run_dir)
    return run_dir


def recomputed_table6() -> pd.DataFrame:
    """Mean and sd over cases straight from records.csv with pandas, failed records left out."""
    records = pd.read_csv(FIXTURE / "records.csv")
    ok = records[(records["status"] != "failed") & records["rmse"].notna()]
    return ok.groupby("method")[["rmse", "mae", "std", "max", "seconds"]].agg(["mean", "std"])


def test_every_output_is_written_and_not_empty(built):
    for name in OUTPUTS:
        assert (built / name).stat().st_size > 0, name
    for n in (3, 4, 5):
        png = (built / f"fig{n}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
        assert "<svg" in (built / f"fig{n}.svg").read_text()[:2000]
    report = (built / "report.md").read_text()
    for name in ("fig3.png", "fig4.png", "fig5.png"):
        assert f"]({name})" in report


def test_table6_matches_a_recomputation_from_records(built):
    expected = recomputed_table6()
    written = pd.read_csv(built / "table6.csv").set_index("method")
    table6_md, report = (built / "table6.md").read_text(), (built / "report.md").read_text()
    for method in expected.index:
        for column in ("rmse", "mae", "std", "max", "seconds"):
            mean, sd = expected.loc[method, (column, "mean")], expected.loc[method, (column, "std")]
            assert written.loc[method, f"{column}_mean"] == pytest.approx(mean, rel=1e-12)
            assert written.loc[method, f"{column}_sd"] == pytest.approx(sd, rel=1e-12)
            if method == "before" and column == "seconds":
                continue
            printed = tables.mean_sd(mean, sd, 3)
            assert printed in table6_md and printed in report, (method, column, printed)


def test_methods_in_paper_order_then_others(built):
    assert list(pd.read_csv(built / "table6.csv")["method"]) == ["before", "lm", "amlm-bipso", "lm>bipso"]


def test_failed_record_is_listed_and_left_out_of_the_means(built):
    report = (built / "report.md").read_text()
    assert "| lm>bipso | 2 | failed | stage 2 (bipso): non-finite objective or parameters at iteration 3 |" in report
    row = pd.read_csv(built / "table6.csv").set_index("method").loc["lm>bipso"]
    assert (row["cases"], row["failed"]) == (3, 1)
    records = pd.read_csv(FIXTURE / "records.csv")
    three = records[(records["method"] == "lm>bipso") & (records["case"] != 2)]
    assert row["seconds_mean"] == pytest.approx(three["seconds"].mean())  # the failed case's 0.41 s is out
    family = pd.read_csv(built / "table7.csv").set_index("other")
    assert family.loc["lm>bipso", "n_pairs"] == 3 and family.loc["lm", "n_pairs"] == 4
    friedman = pd.read_csv(built / "friedman.csv")
    assert set(friedman["n_cases"]) == {3}


def test_table7_against_the_reference_by_hand(built):
    # lm - amlm-bipso per case: -0.0937, +0.0957, +0.0457, -0.0996 -> ranks 2, 3, 1, 4: R+ = 4, R- = 6.
    family = pd.read_csv(built / "table7.csv").set_index("other")
    assert (family.loc["lm", "r_plus"], family.loc["lm", "r_minus"]) == (4.0, 6.0)
    assert family.loc["lm", "p"] == pytest.approx(14 / 16)  # P(min(R+, R-) <= 4) for n = 4
    assert (family["reference"] == "amlm-bipso").all()
    report = (built / "report.md").read_text()
    assert "smallest possible exact two-sided p is 2/2^4 = 0.125" in report


def test_table5_is_nominal_plus_the_mean_deviation_of_the_best_method(built):
    # Best by mean validation RMSE over successful cases: lm>bipso (3 cases).
    t5 = pd.read_csv(built / "table5.csv").set_index("parameter")
    assert set(t5["method"]) == {"lm>bipso"}
    params = pd.read_csv(FIXTURE / "params.csv")
    rows = params[(params["method"] == "lm>bipso") & (params["case"] != 2)]
    assert t5.loc["dd1", "value"] == pytest.approx(290.0 + rows["dd1"].mean())
    assert t5.loc["dtheta2", "value"] == pytest.approx(-90.0 + rows["dtheta2"].mean())
    assert t5.loc["PEy", "value"] == pytest.approx(rows["PEy"].mean())
    assert t5.loc["dalpha3", "deviation_sd"] == pytest.approx(rows["dalpha3"].std())
    md = (built / "table5.md").read_text()
    assert f"q2 − {abs(t5.loc['dtheta2', 'value']):.3f}" in md


def test_paper_tables_are_printed_beside_the_measured_ones(built):
    report = (built / "report.md").read_text()
    assert "| M9 amlm-bipso | 0.317 | 0.332 |" in report  # measured mean RMSE beside the paper's
    assert "| M7 | — | 0.372 |" in report  # a paper method that did not run keeps its published row
    assert "exact two-sided p of those rank sums is 0.01367" in report  # the paper's 51/4 vs 0.0273
    assert "δd1 = 5.699 mm" in report  # the paper's Table 5 outside its own ±5 mm bound
    assert "differs from the paper's M9" in report  # lm>bipso ranks first here
    assert "These records come from synthetic data" in report


def test_a_missing_reference_falls_back_to_the_best_method_with_a_note(tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(FIXTURE, run_dir)
    for name in ("records", "params", "traces", "residuals"):
        frame = pd.read_csv(run_dir / f"{name}.csv")
        frame[frame["method"] != "amlm-bipso"].to_csv(run_dir / f"{name}.csv", index=False)
    run = tables.load_run(run_dir)
    built_tables = tables.build_tables(run, reference="amlm-bipso")
    assert built_tables.reference == "lm>bipso"
    assert list(built_tables.table7["other"]) == ["lm"]
    report = report_markdown(run, built_tables)
    assert "'amlm-bipso' is not in the records" in report and "'lm>bipso'" in report
    assert "is not the paper's M9, so only the paper's side is filled in" in report


def test_real_data_records_have_no_truth_columns(tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(FIXTURE, run_dir)
    records = pd.read_csv(run_dir / "records.csv")
    records = records.drop(columns=[c for c in tables.TRUTH if c in records.columns])
    records.to_csv(run_dir / "records.csv", index=False)
    run = tables.load_run(run_dir)
    built_tables = tables.build_tables(run)
    assert not any(c.startswith("param_err") for c in built_tables.table6.columns)
    report = report_markdown(run, built_tables)
    assert "These records come from synthetic data" not in report
    assert "length parameter error" not in report and "known truth" not in report


def test_convergence_curves_hold_a_stopped_case_at_its_last_value():
    traces = pd.DataFrame({
        "method": ["m"] * 6 + ["x"] * 2,
        "case": [0, 0, 0, 0, 1, 1, 0, 0],
        "iteration": [0, 1, 2, 3, 0, 1, 0, 1],
        "stage": 1,
        "train_loss": 1.0,
        "val_rmse": [2.0, 1.0, 0.8, 0.6, 3.0, 1.2, 5.0, 9.0],
    })
    records = pd.DataFrame({"method": ["m", "m", "x"], "paper_id": "", "case": [0, 1, 0],
                            "status": ["converged", "converged", "failed"], "rmse": [0.6, 1.2, np.nan]})
    curves = figures.convergence_curves(traces, records)
    assert set(curves["method"]) == {"m"}  # the failed run's trace is left out
    np.testing.assert_allclose(curves["val_rmse"], [2.5, 1.1, 1.0, 0.9])
    assert list(curves["cases"]) == [2, 2, 1, 1]
    with pytest.raises(ValueError, match="repeats"):
        figures.convergence_curves(pd.concat([traces, traces.iloc[[1]]]), records)


def test_markdown_table_escapes_pipes_and_aligns_numbers():
    text = tables.markdown_table(pd.DataFrame({"name": ["a|b", "c"], "value": ["1.5", "−2"], "gap": ["—", "3"]}))
    lines = text.splitlines()
    assert lines[0] == "| name | value | gap |"
    assert lines[1] == "| :--- | ---: | ---: |"
    assert lines[2] == "| a\\|b | 1.5 | — |"


def test_paper_numbers_are_the_published_ones():
    assert paper.table6().loc["M9"].tolist() == [0.332, 0.272, 0.840, 110.218]
    assert paper.table7().loc["M7"].tolist() == [51, 4, 0.0273]
    assert paper.table5().loc[2].tolist() == [267.839, 1.178, 0.217, -87.023]
    assert paper.table5_deviations().loc[2, "theta_offset_deg"] == pytest.approx(2.977)


def test_records_that_disagree_with_their_residuals_are_flagged(tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(FIXTURE, run_dir)
    records = pd.read_csv(run_dir / "records.csv")
    records.loc[(records["method"] == "lm") & (records["case"] == 1), "rmse"] += 0.01
    records.to_csv(run_dir / "records.csv", index=False)
    run = tables.load_run(run_dir)
    report = report_markdown(run, tables.build_tables(run))
    assert "reproduces rmse, mae, std and max of `records.csv` for 14 of 15 successful runs" in report
    assert "MISMATCH for lm case 1" in report
    assert "equals the recorded RMSE for 10 of 11" in report


def test_consistent_records_pass_every_check(built):
    report = (built / "report.md").read_text()
    assert "for 15 of 15 successful runs" in report and "for 11 of 11 traced" in report
    assert "MISMATCH" not in report


def test_the_report_flags_what_an_engineer_must_know():
    """report.md flags the Table 5 method's parameters on a bound, insignificant or correlated (the
    identifiability issue's warnings), from params.csv and identify.csv."""
    report = (Path(__file__).resolve().parents[1] / "results" / "reference" / "robotcali-new" / "report.md").read_text()
    flags = report[report.index("table on a controller**"):]
    bound_line = next(line for line in flags.splitlines() if line.startswith("- on a bound"))
    assert "dtheta4 (10/10)" in bound_line and "what the bounds allowed" in bound_line
    assert "σ at the reference optimum exceeds the estimate: da1" in flags
    assert "correlated beyond 0.95" in flags and "dd2~dd3" in flags


def test_the_flags_leave_extension_parameters_to_their_own_boxes():
    """Per-session offsets (±20 mm) and the tool point (±50 mm) are not judged by the DH box."""
    report = (Path(__file__).resolve().parents[1] / "results" / "reference" / "robotcali-new-toolgroup"
              / "report.md").read_text()
    bound_line = next(line for line in report.splitlines() if line.startswith("- on a bound"))
    assert "PEy" in bound_line and "offset[" not in bound_line and "tool_" not in bound_line


def test_figure_workers_draw_the_figures_the_main_process_would(built, tmp_path):
    """:class:`FigureWorkers` (what ``calbench table`` starts for a run of 60 cells or more): the same figure
    files as drawn in-process, byte for byte, and the same tables and report, drawn by workers that never imported
    torch (the fork server's and the task's imports are torch-free); and not started for a small run."""
    from bench.experiment.processes import FigureWorkers
    from bench.reporting.report import FIGURES

    assert tuple(FIGURES) == figures.RUN_FIGURES  # the report's captions are the figures the workers draw
    assert sorted(FigureWorkers.LONGEST_FIRST) == sorted(FIGURES)  # each handed out once
    small = FigureWorkers()
    small.start(FigureWorkers.MIN_CELLS - 1)
    assert small.pool is None and small.submit(tmp_path, True) == {}
    run_dir = tmp_path / "run_small"
    shutil.copytree(FIXTURE, run_dir)
    with FigureWorkers() as workers:
        workers.start(FigureWorkers.MIN_CELLS)
        assert workers.wanted
        build_report(run_dir, workers=workers)
        assert workers.pool is not None
        assert workers.pool.submit(eval, "'torch' in __import__('sys').modules").result() is False
    assert workers.pool is None  # stopped on leaving the context
    for name in [*(f"{stem}.{ext}" for stem in figures.RUN_FIGURES for ext in ("png", "svg")), *OUTPUTS]:
        assert (run_dir / name).read_bytes() == (built / name).read_bytes(), name


def test_figure_workers_write_the_report_the_main_process_would(built, tmp_path):
    """What ``calbench table`` does for a run of 60 cells or more: the workers write the tables and report.md
    (bench.reporting.report.write_report, handed out first) beside the figures, byte for byte what build_report
    writes in
    one process, in processes without torch; :meth:`FigureWorkers.finished` says so, and says not for a folder
    that was not handed out. Importing the report and the tables imports neither torch nor, for the tables,
    scipy.stats (the main process of ``calbench table`` then never does)."""
    import subprocess
    import sys

    from bench.experiment.processes import FigureWorkers

    run_dir = tmp_path / "run_small"
    shutil.copytree(FIXTURE, run_dir)
    with FigureWorkers() as workers:
        workers.start(FigureWorkers.MIN_CELLS)
        workers.submit(run_dir, True, report=("amlm-bipso", None))
        assert workers.finished(run_dir, True) and not workers.finished(tmp_path / "other", True)
        assert workers.pool is not None
        assert workers.pool.submit(eval, "'torch' in __import__('sys').modules").result() is False
    for name in [*(f"{stem}.{ext}" for stem in figures.RUN_FIGURES for ext in ("png", "svg")), *OUTPUTS]:
        assert (run_dir / name).read_bytes() == (built / name).read_bytes(), name
    check = ("import sys; import bench.reporting.tables; tables = 'scipy.stats' in sys.modules; "
             "import bench.reporting.report; "
             "print(tables, 'torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", check], capture_output=True, text=True).stdout.split() == [
        "False", "False"]

def test_a_broken_figure_worker_costs_no_figure(tmp_path):
    """Workers that died before the run ends: the report and every figure are written by the main process instead."""
    from bench.experiment.processes import FigureWorkers

    run_dir = tmp_path / "run_small"
    shutil.copytree(FIXTURE, run_dir)
    with FigureWorkers(count=1) as workers:
        workers.start(FigureWorkers.MIN_CELLS)
        pool = workers._open()
        pool.submit(int).result()  # the worker is up
        for process in list(pool._processes.values()):
            process.kill()
            process.join()
        workers.submit(run_dir, True, report=("amlm-bipso", None))  # calbench table's hand-out
        assert not workers.finished(run_dir, True)  # so the main process writes them (calbench table's derive)
        build_report(run_dir, workers=workers)
    assert (run_dir / "report.md").stat().st_size > 0
    for stem in figures.RUN_FIGURES:
        assert (run_dir / f"{stem}.png").stat().st_size > 0 and (run_dir / f"{stem}.svg").stat().st_size > 0


def test_log_axes_are_labelled_in_plain_text(monkeypatch):
    """Figs. 6 and 7 label their log axes without mathtext (its parser was 40 % of their drawing time): powers of
    ten from 10² up or 10⁻² down with superscript exponents, the rest as %g, on the ticks matplotlib labels."""
    import matplotlib.mathtext

    formatter = figures.PlainLogFormatter()
    assert [formatter._num_to_string(x, 1e-9, 1e5) for x in (1e-7, 0.01, 0.1, 1.0, 2.1, 10.0, 100.0, 1e5)] == [
        "10⁻⁷", "10⁻²", "0.1", "1", "2.1", "10", "10²", "10⁵"]
    run = tables.load_run(FIXTURE)
    parsed = []
    original = matplotlib.mathtext.MathTextParser.parse
    monkeypatch.setattr(matplotlib.mathtext.MathTextParser, "parse",
                        lambda self, text, *a, **k: parsed.append(text) or original(self, text, *a, **k))
    traces = run.traces.assign(cost=100.0 * (1 + run.traces["iteration"]) ** 3)  # the fixture predates the work
    fig = figures.figure_work(traces, run.records, best_known(run.all_records, run.optimum))
    fig.draw_without_rendering()
    shown = [t.get_text() for ax in fig.axes for t in (*ax.get_xticklabels(), *ax.get_yticklabels())]
    assert "10²" in shown and "0.1" in shown and not any("$" in text for text in shown)
    assert parsed == []


def test_a_figure_worker_reads_a_run_once_and_again_when_its_files_change(tmp_path):
    """:func:`bench.reporting.figures.write_figure` keeps the run it read for the next figure of the same files, and
    reads
    it again when one of them is rewritten (a figure written meanwhile does not count)."""
    run_dir = tmp_path / "run"
    shutil.copytree(FIXTURE, run_dir)
    figures._read_run.cache_clear()
    figures.write_figure(run_dir, "fig8")
    figures.write_figure(run_dir, "fig7")
    assert figures._read_run.cache_info().misses == 1
    records = run_dir / "records.csv"
    records.write_text(records.read_text() + "\n")  # the same rows, another file
    figures.write_figure(run_dir, "fig8")
    assert figures._read_run.cache_info().misses == 2


def test_table6_says_when_its_times_are_of_cells_that_shared_the_cores():
    """A run of several jobs (env.json ``jobs``) measured each cell beside others: Table 6's caption says so, and
    says nothing for one job."""
    import dataclasses

    run = tables.load_run(FIXTURE)
    note = "cells computed at once in worker processes, which shared the cores"
    alone = tables.build_tables(dataclasses.replace(run, env={**run.env, "jobs": 1})).markdown["table6"]
    shared = tables.build_tables(dataclasses.replace(run, env={**run.env, "jobs": 2})).markdown["table6"]
    assert note not in alone and f"The times are of 2 {note}" in shared
