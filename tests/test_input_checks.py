"""Bad input gets one clear line naming what is wrong and where, or one summarised warning.

One test per class of bad input: units, implausible values, duplicated rows and columns,
joint count, file forms, warnings at scale, robot files, a robot the cable model cannot use.
"""

import zipfile

import pandas as pd
import pytest
import torch

import bench.data.files
from bench.cli.main import build_parser
from bench.cli.options import data_options
from bench.data.datasets import load_dataset, load_table
from bench.data.files import DataError, DataOptions
from kinematics import IRB120, CableModel, DHTable, PoseSet
from kinematics.robot import robot_toml
from kinematics.simulate import random_joint_angles

JOINTS = [f"q{i}" for i in range(1, 7)]


@pytest.fixture(scope="module")
def robotcali_frame(robotcali_new) -> pd.DataFrame:
    """RobotCali-new's rows: x, y, z, q1..q6 (degrees), L (mm)."""
    return pd.read_excel(robotcali_new, engine="calamine")


def write_csv(frame: pd.DataFrame, path) -> str:
    frame.to_csv(path, index=False)
    return str(path)


def test_the_real_files_load_without_error_or_false_duplicates(robotcali_new, robotcali_old):
    new = load_table(robotcali_new)
    assert len(new) == 1042 and not any("repeat an earlier row" in note for note in new.warnings)
    assert len(load_table(robotcali_old, sheet="Sheet1").warnings) == 0
    # RobotCali.xlsx: Sheet2's 10 rows are exact copies (q, L, x, y, z) of Sheet1 rows 92-101:
    # one note (below the refusal threshold), no error
    old = load_table(robotcali_old)
    assert len(old) == 130 and len(old.warnings) == 1
    assert "10 of 130 rows (8%) repeat an earlier row exactly" in old.warnings[0]
    assert "Sheet2 row 2 = Sheet1 row 92" in old.warnings[0]


def test_joint_angles_that_do_not_fit_the_robot_are_refused(tmp_path, robotcali_frame):
    """q2 and q3 swapped: 1039 of 1042 rows have x, y, z far from the nominal FK, which says the angles are not of
    this robot (or not in this order); the file is refused with the count, not run with a note. The real file's one
    corrupt row stays a note."""
    swapped = robotcali_frame.copy()
    swapped[["q2", "q3"]] = swapped[["q3", "q2"]].to_numpy()
    path = write_csv(swapped, tmp_path / "swapped.csv")
    with pytest.raises(DataError, match=r"swapped.csv: 10[0-9]{2} of 1042 rows have x, y, z more than 5 mm .* "
                                        r"ABB IRB 120 .*do not fit this robot.*joint columns in another order"):
        load_table(path)
    few = write_csv(robotcali_frame.head(40), tmp_path / "few.csv")
    assert not load_table(few).warnings


def test_radians_are_refused_unless_said_and_then_read(tmp_path, robotcali_frame, robotcali_new):
    radians = robotcali_frame.copy()
    radians[JOINTS] = torch.deg2rad(torch.tensor(radians[JOINTS].to_numpy())).numpy()
    path = write_csv(radians, tmp_path / "radians.csv")
    with pytest.raises(DataError, match=r"look like radians.*q6 spans 2.47.*--angle-unit rad") as err:
        load_table(path)
    assert path in str(err.value)
    data = load_table(path, options=DataOptions(angle_unit="rad"))
    assert torch.equal(data.q, load_table(robotcali_new).q)


def test_metres_are_refused_unless_said_and_then_converted(tmp_path, robotcali_frame, robotcali_new):
    metres = robotcali_frame.copy()
    metres[["x", "y", "z", "L"]] /= 1000.0
    path = write_csv(metres, tmp_path / "metres.csv")
    with pytest.raises(DataError, match=r"look like metres.*longest L is 0.6101.*--length-unit m") as err:
        load_table(path)
    assert path in str(err.value)
    data, reference = load_table(path, options=DataOptions(length_unit="m")), load_table(robotcali_new)
    assert torch.equal(data.q, reference.q)
    torch.testing.assert_close(data.lengths, reference.lengths, rtol=1e-15, atol=1e-12)
    torch.testing.assert_close(data.xyz, reference.xyz, rtol=1e-15, atol=1e-12)
    with pytest.raises(DataError, match=r"look like millimetres, not metres"):
        load_table(robotcali_new, options=DataOptions(length_unit="m"))


@pytest.mark.parametrize("column, value, expected", [
    ("q2", 1e300, r"row 7, column 'q2': 1e\+300 deg is not a plausible joint angle"),
    ("q4", -721.0, r"row 7, column 'q4': -721 deg is not a plausible joint angle"),
    ("L", 2e6, r"row 7, column 'L': 2e\+06 mm is not a plausible cable length"),
])
def test_absurd_values_name_file_row_column(tmp_path, robotcali_frame, column, value, expected):
    frame = robotcali_frame.head(50).copy()
    frame.loc[5, column] = value
    path = write_csv(frame, tmp_path / "absurd.csv")
    with pytest.raises(DataError, match=expected) as err:
        load_table(path)
    assert path in str(err.value)


def test_a_tenth_of_copied_rows_is_refused_unless_allowed(tmp_path, robotcali_frame):
    path = write_csv(pd.concat([robotcali_frame.head(100)] * 2), tmp_path / "twice.csv")
    with pytest.raises(DataError, match=r"100 of 200 rows \(50%\) repeat an earlier row exactly.*row 102 = row 2.*"
                                        r"training and validation.*--allow-duplicates") as err:
        load_table(path)
    assert path in str(err.value)
    data = load_table(path, options=DataOptions(allow_duplicates=True))
    assert len(data) == 200 and len(data.warnings) == 1 and "100 of 200 rows" in data.warnings[0]


def test_a_few_copied_rows_give_one_note_and_repeated_poses_none(tmp_path, robotcali_frame):
    few = pd.concat([robotcali_frame.head(100), robotcali_frame.iloc[[3, 7, 11]]])
    data = load_table(write_csv(few, tmp_path / "few.csv"))
    assert data.warnings == (f"{tmp_path / 'few.csv'}: 3 of 103 rows (3%) repeat an earlier row exactly (same q "
                             f"and L): row 102 = row 5, row 103 = row 9, row 104 = row 13; a case may put copies in "
                             f"training and validation",)
    remeasured = pd.concat([robotcali_frame.head(100), robotcali_frame.head(20).assign(L=lambda f: f.L + 0.5)])
    assert load_table(write_csv(remeasured, tmp_path / "again.csv")).warnings == ()


@pytest.mark.parametrize("header, expected", [
    ("x,y,z,q1,q2,q3,q4,q5,q6,L,q1", r"column 'q1' appears 2 times \(columns 4, 11\)"),
    ("x,y,z,q1,q2,q3,q4,q5,q6,L,q1 ", r"column 'q1' appears 2 times \(columns 4, 11 \('q1 '\)\)"),
    ("x,y,z,q1,q2,q3,q4,q5,q6,L,L", r"column 'L' appears 2 times \(columns 10, 11\)"),
])
def test_duplicated_column_names_are_refused(tmp_path, robotcali_frame, header, expected):
    rows = robotcali_frame.head(20).assign(extra=1.0).to_csv(index=False, header=False)
    path = tmp_path / "columns.csv"
    path.write_text(header + "\n" + rows)
    with pytest.raises(DataError, match=expected) as err:
        load_table(path)
    assert str(path) in str(err.value)


def test_duplicated_column_in_a_workbook_names_the_sheet(tmp_path, robotcali_frame):
    path = tmp_path / "columns.xlsx"
    robotcali_frame.head(20).assign(Lcopy=1.0).rename(columns={"Lcopy": "L"}).to_excel(path, index=False,
                                                                                         sheet_name="Data")
    with pytest.raises(DataError, match=r"columns.xlsx, sheet 'Data': column 'L' appears 2 times"):
        load_table(path)


def test_joint_count_must_match_the_robot(tmp_path, robotcali_frame):
    path = write_csv(robotcali_frame.head(20), tmp_path / "six.csv")
    five = DHTable("five-axis", IRB120.a[:5], IRB120.d[:5], IRB120.alpha[:5], IRB120.theta_offset[:5])
    with pytest.raises(DataError, match=r"six.csv: joint column\(s\) q6, but robot 'five-axis' has 5 joints"):
        load_table(path, robot=five)
    seven = DHTable("seven-axis", IRB120.a + (0.0,), IRB120.d + (0.0,), IRB120.alpha + (0.0,),
                    IRB120.theta_offset + (0.0,))
    with pytest.raises(DataError, match=r"six.csv: missing column\(s\) q7"):
        load_table(path, robot=seven)


def test_file_forms_are_named(tmp_path, robotcali_frame, robotcali_old):
    csv = write_csv(robotcali_frame.head(20), tmp_path / "data.csv")
    (tmp_path / "empty.xlsx").write_bytes(b"")
    (tmp_path / "renamed.xlsx").write_text((tmp_path / "data.csv").read_text())
    (tmp_path / "old.xlsx").write_bytes(b"\xd0\xcf\x11\xe0\xa1\xb1\x1a\xe1" + bytes(200))
    with zipfile.ZipFile(tmp_path / "other.xlsx", "w") as archive:
        archive.writestr("content.xml", "<office/>")
    (tmp_path / "cut.xlsx").write_bytes(robotcali_old.read_bytes()[:5000])
    (tmp_path / "folder.csv").mkdir()
    (tmp_path / "latin1.csv").write_bytes("x,y,z,q1,q2,q3,q4,q5,q6,L\n1,2,3,4,5,6,7,8,9,10\xe9\n".encode("latin-1"))
    cases = [
        (tmp_path / "empty.xlsx", None, r"the file is empty \(0 bytes\)"),
        (tmp_path / "renamed.xlsx", None, r"not an .xlsx workbook .*a text file starting 'x,y,z,q1.*\.csv suffix"),
        (tmp_path / "old.xlsx", None, r"an OLE2 file, i.e. an old .xls workbook"),
        (tmp_path / "other.xlsx", None, r"a zip archive, but not an .xlsx workbook \(it has no xl/workbook.xml"),
        (tmp_path / "cut.xlsx", None, r"a damaged .xlsx workbook"),
        (tmp_path / "folder.csv", None, r"is a directory, not a data file"),
        (tmp_path / "latin1.csv", None, r"not UTF-8 text"),
        (csv, "Sheet1", r"this is a CSV file \(--sheet applies to .xlsx files\)"),
        (robotcali_old, "Sheet9", r"no sheet 'Sheet9'; the workbook's sheets are 'Sheet1', 'Sheet2', 'Sheet3'"),
    ]
    for path, sheet, expected in cases:
        with pytest.raises(DataError, match=expected) as err:
            load_table(path, sheet=sheet)
        assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_rows_are_file_rows_across_blank_lines_and_blocks(tmp_path, robotcali_frame, monkeypatch):
    lines = robotcali_frame.head(30).to_csv(index=False).splitlines()
    lines.insert(3, "")  # a blank line 4
    cells = lines[24].split(",")
    cells[4] = "oops"  # file line 25, column q2
    lines[24] = ",".join(cells)
    path = tmp_path / "blank.csv"
    path.write_text("\n".join(lines) + "\n")
    monkeypatch.setattr(bench.data.files, "BLOCK_ROWS", 7)  # the bad cell is in the fourth CSV block
    with pytest.raises(DataError, match=r"blank.csv, row 25, column 'q2': 'oops', not a finite number"):
        load_table(path)
    lines[24] = lines[25]
    path.write_text("\n".join(lines) + "\n")
    data = load_table(path)
    assert len(data) == 30 and data.row_labels[:3] == ("row 2", "row 3", "row 5")


def test_many_suspicious_rows_are_one_bounded_warning(tmp_path, robotcali_frame):
    sound = robotcali_frame.drop(index=950)  # the one corrupt row of the file
    frame = pd.concat([sound] * 3, ignore_index=True)
    frame["L"] += frame.index.to_numpy() // len(sound) * 0.25  # three measurements of each pose, no copies
    frame.loc[frame.index % 3 == 0, "z"] += 50.0  # 1041 rows far from the nominal FK
    data = load_table(write_csv(frame, tmp_path / "many.csv"))
    assert len(data.warnings) == 1
    assert "1041 row(s) with x, y, z more than 5 mm from the nominal FK" in data.warnings[0]
    assert data.warnings[0].count(" mm, ") == 5 and data.warnings[0].count("...") == 1  # five rows named
    assert len(str(data.describe())) < 2000


@pytest.mark.parametrize("command", ["run", "table", "peers", "calibrate"])
def test_cli_flags_give_data_options(command):
    parser = build_parser()
    assert data_options(parser.parse_args([command])) == DataOptions()
    args = parser.parse_args([command, "--angle-unit", "rad", "--length-unit", "m", "--allow-duplicates"])
    assert data_options(args) == DataOptions(angle_unit="rad", length_unit="m", allow_duplicates=True)
    with pytest.raises(SystemExit):
        parser.parse_args([command, "--angle-unit", "grad"])
    with pytest.raises(ValueError, match="angle_unit must be one of deg, rad, got 'grad'"):
        DataOptions(angle_unit="grad")  # type: ignore[arg-type]


def test_options_do_not_apply_to_the_synthetic_set():
    with pytest.raises(DataError, match="apply to data files, not to the synthetic set"):
        load_dataset("synthetic", options=DataOptions(angle_unit="rad"))
    with pytest.raises(DataError, match="apply to data files"):
        load_dataset("synthetic", sheet="Sheet1")
    assert load_dataset("synthetic", options=DataOptions(allow_duplicates=True)).options is None


# --------------------------------------------------------------------------- robot files

IRB120_TABLE = {"a": [0, 270, 70, 0, 0, 0], "d": [290, 0, 0, 302, 0, 72], "alpha": [-90, 0, -90, 90, -90, 0],
                "theta_offset": [0, -90, 0, 0, 0, 0]}


def _robot_file(path, **table) -> None:
    path.write_text("".join(f"{key} = {value}\n" for key, value in table.items()))


def test_a_robot_file_in_radians_or_metres_is_refused_naming_the_key(tmp_path, capsys):
    """Issue 31: α in radians made calibrate report 2.8e16 mm and write a table; lengths in metres 4.8e40 mm, and
    run and table a LinAlgError traceback. Refused on reading, naming the key; the table in the format reads."""
    import math

    arm = tmp_path / "arm.toml"
    _robot_file(arm, **IRB120_TABLE)
    assert DHTable.from_toml(arm).a[1] == 270
    _robot_file(arm, **{**IRB120_TABLE, "alpha": [round(math.radians(v), 6) for v in IRB120_TABLE["alpha"]]})
    with pytest.raises(ValueError, match=r"arm.toml: key 'alpha' holds -1.5708, -1.5708, 1.5708, -1.5708, which look "
                                         r"like radians"):
        DHTable.from_toml(arm)
    _robot_file(arm, **{**IRB120_TABLE, "a": [v / 1000 for v in IRB120_TABLE["a"]],
                        "d": [v / 1000 for v in IRB120_TABLE["d"]]})
    with pytest.raises(ValueError, match=r"keys 'a' and 'd' add up to 1.004, which looks like metres"):
        DHTable.from_toml(arm)
    from bench.cli.main import main

    assert main(["run", "--robot", str(arm), "--methods", "lm", "--cases", "1", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "looks like metres" in err and "Traceback" not in err

def test_robot_file_errors_are_one_line(tmp_path):
    (tmp_path / "arm.toml").mkdir()
    with pytest.raises(ValueError, match=r"arm.toml: is a directory, not a robot file"):
        DHTable.from_toml(tmp_path / "arm.toml")
    latin = tmp_path / "latin.toml"
    latin.write_bytes('name = "Bras articulé"\na = [1]\nd = [0]\nalpha = [0]\ntheta_offset = [0]\n'.encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin.toml: not UTF-8 text"):
        DHTable.from_toml(latin)


@pytest.mark.parametrize("name", ['my "best" arm', "two\nlines", "back\\slash 'and' tab\t"])
def test_robot_names_round_trip_through_toml(tmp_path, name):
    robot = IRB120.calibrated(torch.linspace(-0.01, 0.01, 24, dtype=torch.float64), name=name)
    comment = f"lm on data\nfile {name}\r\x00\x1b\u2028 done"
    text = robot_toml(robot, comment)
    path = tmp_path / "robot.toml"
    path.write_text(text)
    again = DHTable.from_toml(path)
    assert again.name == name
    for column in ("a", "d", "alpha", "theta_offset"):
        assert getattr(again, column) == pytest.approx(getattr(robot, column), abs=1e-12)
    header = text.split("\nname = ")[0].splitlines()
    assert all(line.startswith("#") for line in header) and "# \\x00\\x1b" in header


@pytest.mark.parametrize("robot", [
    DHTable.from_degrees("one joint", a=[300], d=[100], alpha_deg=[0], theta_offset_deg=[0]),
    DHTable.from_degrees("planar 3R", a=[100, 80, 50], d=[0, 0, 0], alpha_deg=[0, 0, 0], theta_offset_deg=[0, 0, 0]),
])
def test_cable_fit_refuses_a_robot_whose_flange_stays_in_a_plane(robot):
    q = random_joint_angles(40, [(-90, 90)] * robot.n_joints, torch.Generator().manual_seed(0))
    model = CableModel(PoseSet.from_angles(robot, q), torch.full((40,), 500.0, dtype=torch.float64))
    with pytest.raises(ValueError, match=rf"robot '{robot.name}' \({robot.n_joints} joints?\) lie in a plane"):
        model.fit_anchor()


def test_cable_fit_needs_four_poses():
    q = random_joint_angles(3, [(-60, 60)] * 6, torch.Generator().manual_seed(1))
    model = CableModel(PoseSet.from_angles(IRB120, q), torch.full((3,), 500.0, dtype=torch.float64))
    with pytest.raises(ValueError, match="needs at least 4 poses, got 3"):
        model.fit_anchor()
