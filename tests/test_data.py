"""The data readers: RobotCali files, CSV, bad input, the synthetic default."""

import math

import pandas as pd
import pytest
import torch

from bench.data.datasets import load_dataset, load_table, synthetic_dataset
from bench.data.files import DataError
from kinematics import CableModel, nominal_positions

COLUMNS = ["x", "y", "z", "q1", "q2", "q3", "q4", "q5", "q6", "L"]


def good_frame(rows=5):
    return pd.DataFrame([[100.0 + i, -400.0, 480.0, -60.0, 20.0, -10.0, -15.0, 75.0, -50.0, 480.0 + i]
                         for i in range(rows)], columns=COLUMNS)


def test_robotcali_new(robotcali_new):
    data = load_table(robotcali_new)
    assert len(data) == 1042 and data.q.shape == (1042, 6)
    assert data.sha256 == "724dbbeb90f6469dc1ce9273618df3326a0791aa8a118c79c3c8e59dcf83d7aa"
    # exactly one suspicious row: data row 950, Excel row 952, z about 99 mm off
    assert len(data.warnings) == 1
    assert "row 952" in data.warnings[0] and "data row 950" in data.warnings[0] and "99." in data.warnings[0]
    # degrees in the file, radians inside
    assert math.isclose(float(data.q[:, 4].rad2deg().max()), 82.1, abs_tol=1e-9)


def test_calamine_reads_what_openpyxl_reads(robotcali_old, robotcali_new):
    """The workbooks are read with python-calamine (bench.data.files._read_xlsx); openpyxl, pandas' default
    engine, reads
    the same cells: the same values of the same Python types, the same blanks, on every sheet of both files."""
    for path in (robotcali_old, robotcali_new):
        sheets = [pd.read_excel(path, sheet_name=None, header=None, dtype=object, engine=engine)
                  for engine in ("calamine", "openpyxl")]
        assert list(sheets[0]) == list(sheets[1])
        for name, ours in sheets[0].items():
            theirs = sheets[1][name]
            assert ours.shape == theirs.shape
            assert ours.map(type).equals(theirs.map(type)), (path, name)
            assert ours.equals(theirs), (path, name)


def test_robotcali_both_sheets(robotcali_old, robotcali_new):
    data = load_table(robotcali_old)
    assert len(data) == 130  # Sheet1 120 + Sheet2 10, the empty Sheet3 skipped
    assert data.row_labels[120] == "Sheet2 row 2"
    assert len(load_table(robotcali_old, sheet="Sheet2")) == 10
    # all 130 rows also appear in RobotCali-new (data README)
    new = load_table(robotcali_new)
    key = lambda d: {tuple(r) for r in torch.cat([d.q.rad2deg().round(decimals=1), d.lengths[:, None]], 1).tolist()}
    assert key(data) <= key(new)


def test_csv_same_as_xlsx(tmp_path, robotcali_old):
    frame = pd.read_excel(robotcali_old, sheet_name="Sheet1", engine="calamine")
    frame.to_csv(tmp_path / "cali.csv", index=False)
    from_csv = load_table(tmp_path / "cali.csv")
    from_xlsx = load_table(robotcali_old, sheet="Sheet1")
    assert torch.equal(from_csv.q, from_xlsx.q) and torch.equal(from_csv.lengths, from_xlsx.lengths)


@pytest.mark.parametrize("cell, expected", [
    ("abc", r"row 4, column 'q3': 'abc', not a finite number"),
    (None, r"row 4, column 'q3': an empty cell"),
    ("inf", r"row 4, column 'q3': 'inf', not a finite number"),
])
def test_bad_cells_name_file_row_column(tmp_path, cell, expected):
    frame = good_frame().astype(object)
    frame.loc[2, "q3"] = cell
    path = tmp_path / "bad.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=expected) as info:
        load_table(path)
    assert str(path) in str(info.value)


def test_bad_xlsx_cell_names_sheet(tmp_path):
    frame = good_frame().astype(object)
    frame.loc[1, "L"] = "n/a"
    path = tmp_path / "bad.xlsx"
    frame.to_excel(path, index=False, sheet_name="Data")
    with pytest.raises(DataError, match=r"bad.xlsx, sheet 'Data', row 3, column 'L'"):
        load_table(path)


def test_missing_column(tmp_path):
    path = tmp_path / "nol.csv"
    good_frame().drop(columns=["L", "q6", "x"]).to_csv(path, index=False)
    with pytest.raises(DataError, match=r"missing column\(s\) q6, L"):
        load_table(path)
    good_frame().drop(columns=["L", "q6"]).to_csv(path, index=False)  # x, y, z without L: a tracker file
    with pytest.raises(DataError, match=r"missing column\(s\) q6 .*without L, its x, y, z are read as laser-tracker"):
        load_table(path)


def test_nonpositive_length(tmp_path):
    frame = good_frame()
    frame.loc[3, "L"] = -1.0
    path = tmp_path / "neg.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"row 5, column 'L'.*must be positive"):
        load_table(path)


def test_empty_inputs(tmp_path):
    empty = tmp_path / "empty.xlsx"
    pd.DataFrame().to_excel(empty, index=False)
    with pytest.raises(DataError, match="no data rows"):
        load_table(empty)
    with pytest.raises(DataError, match="the sheet is empty"):
        load_table(empty, sheet="Sheet1")
    blank = tmp_path / "blank.csv"
    blank.write_text("")
    with pytest.raises(DataError, match="empty"):
        load_table(blank)
    with pytest.raises(DataError, match="not found"):
        load_table(tmp_path / "missing.xlsx")
    with pytest.raises(DataError, match="unsupported file type"):
        load_table(tmp_path / "x.json")
    garbage = tmp_path / "garbage.xlsx"
    garbage.write_text("not a zip")
    with pytest.raises(DataError, match="garbage.xlsx"):
        load_table(garbage)


def test_too_few_rows(tmp_path):
    path = tmp_path / "few.csv"
    good_frame(5).to_csv(path, index=False)
    with pytest.raises(DataError, match="5 data rows, the experiment needs at least 120"):
        load_table(path, min_rows=120)


def test_synthetic_default():
    data = load_dataset("synthetic")
    again = synthetic_dataset(seed=0)
    assert torch.equal(data.lengths, again.lengths) and torch.equal(data.truth.x, again.truth.x)
    assert not torch.equal(synthetic_dataset(seed=1).lengths, data.lengths)
    assert len(data) == 1042 and data.truth is not None and data.warnings == ()
    # the lengths are the true model's plus noise of the stated size
    model = CableModel(data.poses(), data.lengths)
    noise = model.residuals(data.truth.x[None])[0]
    assert 0.04 < float(noise.std()) < 0.06 and abs(float(noise.mean())) < 0.01
    # the truth is realistic: the nominal model is off by millimetres, as on the real arm
    nominal = model.residuals(model.layout.x0(model.fit_anchor())[None])[0]
    assert 0.5 < float(nominal.square().mean().sqrt()) < 5.0
    # the controller's x, y, z are the nominal FK
    assert torch.allclose(data.xyz, nominal_positions(data.poses()))


def test_a_missing_workbook_engine_is_named(robotcali_new, monkeypatch):
    """Without python-calamine (an environment installed before calbench needed it) the error says what to install,
    not that the workbook is broken."""
    import builtins

    real_import = builtins.__import__

    def no_calamine(name, *args, **kwargs):
        if name.startswith("python_calamine"):
            raise ImportError("No module named 'python_calamine'")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(__import__("sys").modules, "python_calamine", raising=False)
    monkeypatch.setattr(builtins, "__import__", no_calamine)
    with pytest.raises(DataError, match=r"RobotCali-new.xlsx: reading .xlsx needs python-calamine"):
        load_table(robotcali_new)
