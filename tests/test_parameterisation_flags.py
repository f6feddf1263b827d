"""A user's own DH table in another parameterisation (issue 32, "Your own parameterisation"): ``--parameterisation
dh|mdh|hayati`` and ``--base-frame`` on the commands that take ``--robot``, and the hint to use Hayati's where the
table has parallel axes."""

import json

import numpy as np
import pandas as pd
import pytest

from bench.cli.main import main
from bench.cli.robot_flags import hayati_hint
from bench.data.scenarios import lookup
from kinematics import robot_from_spec


@pytest.fixture(scope="module")
def ur5_files(tmp_path_factory):
    """A UR5 table as the user's TOML file, and cable data of a UR5 whose parallel axes are tilted (the ur5-dh
    scenario's truth, in Hayati's parameterisation) as a data file in the format: q1..q6 degrees, L mm."""
    folder = tmp_path_factory.mktemp("ur5")
    table = folder / "ur5e.toml"
    table.write_text(robot_from_spec("ur5").to_toml())
    dataset = lookup("ur5-dh").dataset(seed=0)
    frame = pd.DataFrame(np.degrees(dataset.q.numpy()), columns=[f"q{i}" for i in range(1, 7)])
    frame["L"] = dataset.lengths.numpy()
    data = folder / "ur5-cable.csv"
    frame.iloc[:300].to_csv(data, index=False)
    return table, data


def test_the_hint_names_the_parallel_joints_of_a_table():
    assert "the axes of joints 2–4 are parallel" in hayati_hint(robot_from_spec("ur5"))
    assert "joints 2 and 3 are parallel" in hayati_hint(robot_from_spec("irb120"))
    assert hayati_hint(robot_from_spec("arm7")) is None  # a URDF chain: its joint origins are the parameters


def test_identify_on_a_table_with_parallel_axes_suggests_hayati(ur5_files, capsys):
    table, data = ur5_files
    assert main(["identify", "--robot", str(table), "--data", str(data), "--json"]) == 0
    captured = capsys.readouterr()
    assert "warning: robot 'UR5': the axes of joints 2–4 are parallel" in captured.err
    assert "--parameterisation hayati" in captured.err
    assert "joints 2–4" in json.loads(captured.out)["parameterisation_hint"]
    assert main(["identify", "--robot", str(table), "--data", str(data), "--parameterisation", "hayati",
                 "--json"]) == 0
    captured = capsys.readouterr()
    assert "parallel" not in captured.err and json.loads(captured.out)["parameterisation_hint"] is None


def test_calibrate_a_users_table_in_hayatis_parameterisation(ur5_files, tmp_path, capsys):
    """Standard DH cannot tilt the parallel pair within its box; Hayati's β can, so its held-out RMSE is lower."""
    table, data = ur5_files
    after = {}
    for kind in ("dh", "hayati"):
        out = tmp_path / kind
        assert main(["calibrate", "--robot", str(table), "--data", str(data), "--method", "lm",
                     "--parameterisation", kind, "--out", str(out)]) == 0
        summary = json.loads((out / "calibration.json").read_text())
        after[kind] = summary["after"]["rmse"]
        assert (out / "calibrated.urdf").is_file()
    err = capsys.readouterr().err
    assert err.count("the axes of joints 2–4 are parallel") == 1  # said of the dh fit only
    # 0.052 against 0.112 mm here; the noise is 0.05 mm: Hayati's fit reaches it, standard DH's does not
    assert after["hayati"] < 1.3 * 0.05 and after["hayati"] < 0.7 * after["dh"], after


@pytest.mark.parametrize("kind", ["mdh", "hayati"])
def test_base_frame_and_parameterisation_name_their_parameters(ur5_files, kind, capsys):
    table, data = ur5_files
    assert main(["identify", "--robot", str(table), "--data", str(data), "--parameterisation", kind,
                 "--base-frame", "--json"]) == 0
    text = capsys.readouterr().out
    assert "base_rx" in text and ("dbeta2" in text) == (kind == "hayati")


def test_a_chain_refuses_the_flags_in_one_line(tmp_path, capsys):
    assert main(["run", "--scenario", "robotcali-new", "--parameterisation", "hayati", "--out",
                 str(tmp_path / "r")]) == 2
    assert "drop --parameterisation" in capsys.readouterr().err
    assert main(["identify", "--robot", "arm7", "--parameterisation", "mdh"]) == 2
    err = capsys.readouterr().err.strip()
    assert "robot 'arm7' is a chain" in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_a_data_file_without_robot_says_which_robot_is_assumed(robotcali_new, tmp_path, capsys):
    """Issue 32, "No silent default robot": data of another arm were fitted to the IRB 120 without a word."""
    argv = ["identify", "--data", str(robotcali_new), "--json"]
    assert main(argv) == 0
    assert "warning: no --robot given: RobotCali-new is read as measured on the ABB IRB 120" in capsys.readouterr().err
    assert main([*argv, "--robot", "irb120"]) == 0
    assert "no --robot given" not in capsys.readouterr().err
