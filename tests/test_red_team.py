"""The red team's inputs, rebuilt from the shared RobotCali-new data at test time: part of a file in another unit,
columns swapped, joints counted from another zero, robot files in radians or metres (issue "Nothing silently wrong,
round 2"). Each is refused before any computation, in one line that names the file and what is wrong (the rows,
the sheet or the key), and never with a traceback; the flag that accepts the data as they are reads them."""

import math

import numpy as np
import pandas as pd
import pytest

from bench.cli.main import main

JOINTS = [f"q{i}" for i in range(1, 7)]


@pytest.fixture(scope="module")
def measured(robotcali_new) -> pd.DataFrame:
    """RobotCali-new's 1042 rows: x, y, z (mm, the controller's flange), q1..q6 (degrees), L (mm)."""
    return pd.read_excel(robotcali_new, sheet_name="Sheet1", engine="calamine")


def _radians_from(frame: pd.DataFrame, start: int) -> pd.DataFrame:
    """Rows ``start`` on with their joint angles in radians (a second session logged by another tool)."""
    block = (np.arange(len(frame)) >= start)[:, None]
    return frame.assign(**dict(zip(JOINTS, np.where(block, np.radians(frame[JOINTS]), frame[JOINTS]).T)))


CABLE_FILES = {
    "all-radians": (lambda f: f.assign(**{q: np.radians(f[q]) for q in JOINTS}), "look like radians"),
    "last-half-radians": (lambda f: _radians_from(f, 521), "row 523 to row 1043 (521 rows): the joint angles look like "
                                                              "radians"),
    "last-tenth-radians": (lambda f: _radians_from(f, 900), "row 902 to row 1043 (142 rows): the joint angles look "
                                                               "like radians"),
    "every-other-L-in-metres": (lambda f: f.assign(L=np.where(np.arange(len(f)) % 2, f["L"] / 1000, f["L"])),
                                "rows further than 50 mm from the nominal model"),
    "a-block-of-L-in-metres": (lambda f: f.assign(L=np.where((f.index >= 600) & (f.index < 700), f["L"] / 1000,
                                                             f["L"])),
                               "row 602 to row 701 (100 rows): the cable lengths look like metres"),
    "L-in-centimetres": (lambda f: f.assign(L=f["L"] / 10), "another unit (radians, metres, centimetres)"),
    "one-L-of-900-m": (lambda f: f.assign(L=np.where(np.arange(len(f)) == 7, 900_000.0, f["L"])),
                       "1 row(s) further from the nominal model than robot 'ABB IRB 120' reaches"),
    "q2-q3-swapped": (lambda f: f.rename(columns={"q2": "q3", "q3": "q2"}), "the joint columns in another order"),
    "q2-sign-flipped": (lambda f: f.assign(q2=-f["q2"]), "do the angles count from another zero"),
    "q3-from-another-zero": (lambda f: f.assign(q3=f["q3"] + 90), "do the angles count from another zero"),
    "L-and-q1-swapped": (lambda f: f.rename(columns={"L": "q1", "q1": "L"}), "row 2, column 'L': cable length -74.5"),
}


def _refused(argv: list[str], capsys) -> str:
    """The one line of a refusal: exit status 2, no traceback."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("case", list(CABLE_FILES))
def test_a_cable_file_partly_wrong_is_refused_naming_rows(case, measured, tmp_path, capsys):
    transform, expected = CABLE_FILES[case]
    path = tmp_path / f"{case}.csv"
    transform(measured).to_csv(path, index=False)
    err = _refused(["run", "--data", str(path), "--methods", "lm", "--cases", "1", "--out", str(tmp_path / "r")],
                   capsys)
    assert str(path) in err and expected in err
    assert not (tmp_path / "r").exists() and not (tmp_path / ".r.partial").exists()


def test_one_sheet_of_a_workbook_in_radians_is_refused_by_its_name(measured, tmp_path, capsys):
    """A tenth of the rows on a second sheet in radians: too few for the share rule, named by the sheet check."""
    path = tmp_path / "two-sessions.xlsx"
    with pd.ExcelWriter(path) as book:
        measured.iloc[:940].to_excel(book, sheet_name="monday", index=False)
        radians = measured.iloc[940:].assign(**{q: np.radians(measured[q].iloc[940:]) for q in JOINTS})
        radians.to_excel(book, sheet_name="tuesday", index=False)
    err = _refused(["run", "--data", str(path), "--methods", "lm", "--cases", "1", "--out", str(tmp_path / "r")],
                   capsys)
    assert f"{path}, sheet 'tuesday': the joint angles look like radians" in err


def test_a_tracker_file_in_metres_is_refused(measured, tmp_path, capsys):
    path = tmp_path / "tracker.csv"
    measured.drop(columns="L").assign(x=measured["x"] / 1000, y=measured["y"] / 1000, z=measured["z"] / 1000).to_csv(
        path, index=False)
    err = _refused(["run", "--data", str(path), "--model", "position", "--methods", "lm", "--cases", "1", "--out",
                    str(tmp_path / "r")], capsys)
    assert str(path) in err and "they look like metres: read them with --length-unit m" in err


def test_allow_misfit_fits_what_the_nominal_model_disagrees_with_and_says_so(measured, tmp_path, capsys):
    """q3 counted from another zero: refused; with --allow-misfit it runs, with the rows named in a warning."""
    path = tmp_path / "offset.csv"
    measured.assign(q3=measured["q3"] + 20).to_csv(path, index=False)
    out = tmp_path / "r"
    assert main(["run", "--data", str(path), "--methods", "lm", "--cases", "1", "--quiet", "--allow-misfit",
                 "--out", str(out)]) == 0
    assert "1042 row(s) with x, y, z more than 5 mm from the nominal FK" in capsys.readouterr().err
    assert pd.read_csv(out / "records.csv")["status"].isin(["converged", "max_iter"]).any()


IRB120_TABLE = {"a": [0, 270, 70, 0, 0, 0], "d": [290, 0, 0, 302, 0, 72], "alpha": [-90, 0, -90, 90, -90, 0],
                "theta_offset": [0, -90, 0, 0, 0, 0]}
ROBOT_FILES = {
    "alpha-in-radians": ({"alpha": [round(math.radians(v), 6) for v in IRB120_TABLE["alpha"]]},
                         "key 'alpha' holds -1.5708, -1.5708, 1.5708, -1.5708, which look like radians"),
    "lengths-in-metres": ({"a": [v / 1000 for v in IRB120_TABLE["a"]], "d": [v / 1000 for v in IRB120_TABLE["d"]]},
                          "keys 'a' and 'd' add up to 1.004, which looks like metres"),
    "another-arm": ({"a": [0, 450, 120, 0, 0, 0]}, "the joint angles do not fit this robot"),
}


@pytest.mark.parametrize("case", list(ROBOT_FILES))
@pytest.mark.parametrize("command", ["run", "table", "calibrate"])
def test_a_robot_file_in_other_units_or_of_another_arm_is_refused(case, command, robotcali_new, tmp_path, capsys):
    changes, expected = ROBOT_FILES[case]
    arm = tmp_path / "arm.toml"
    arm.write_text("".join(f"{key} = {value}\n" for key, value in {**IRB120_TABLE, **changes}.items()))
    argv = [command, "--robot", str(arm), "--data", str(robotcali_new), "--out", str(tmp_path / "r")]
    err = _refused(argv + (["--methods", "lm", "--cases", "1"] if command != "calibrate" else ["--method", "lm"]),
                   capsys)
    assert expected in err and (str(arm) in err or str(robotcali_new) in err)
    assert not (tmp_path / "r").exists()
