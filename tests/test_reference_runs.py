"""The committed reference runs: every table and report.md is rebuilt from their raw records."""

import shutil
from pathlib import Path

import pandas as pd
import pytest

from bench.report import build_report
from bench.rundir import validate_run

REFERENCE = Path(__file__).resolve().parents[1] / "results" / "reference"
RAW = ("records.csv", "params.csv", "traces.csv", "residuals.csv", "cases.csv", "env.json", "run.json")


@pytest.mark.parametrize("name", ["robotcali-new", "robotcali-130", "synthetic"])
def test_reference_report_rebuilds_from_raw_records(name, tmp_path):
    committed = REFERENCE / name
    for raw in RAW:
        shutil.copy(committed / raw, tmp_path / raw)
    assert validate_run(tmp_path) == []
    build_report(tmp_path)
    for derived in ("report.md", "table5.md", "table6.md", "table7.md", "friedman.md", "table6.csv", "table7.csv"):
        assert (tmp_path / derived).read_text() == (committed / derived).read_text(), derived


def test_robotcali_new_table6_is_the_mean_of_the_records():
    run = REFERENCE / "robotcali-new"
    records = pd.read_csv(run / "records.csv")
    assert len(records) == 10 * 10 and (records["status"] != "failed").all()  # before + nine methods, ten cases
    table6 = pd.read_csv(run / "table6.csv").set_index("method")
    means = records.groupby("method")[["rmse", "mae", "max", "seconds"]].mean()
    for column in means.columns:
        pd.testing.assert_series_equal(table6.loc[means.index, f"{column}_mean"], means[column], check_names=False)
    assert (means.drop("before")["rmse"] < means.loc["before", "rmse"]).all()
