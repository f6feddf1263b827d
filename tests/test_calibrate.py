"""Calibrating one robot: the calibrated DH table reproduces the identified model and reloads."""

import json
import math

import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import synthetic_dataset
from kinematics import IRB120, CableModel, DHTable, PoseSet, positions


def test_calibrated_table_is_the_identified_model(tmp_path, capsys):
    out = tmp_path / "cal"
    assert main(["calibrate", "--method", "lm", "--out", str(out)]) == 0
    summary = json.loads((out / "calibration.json").read_text())
    assert summary["holdout_rows"] == round(0.2 * 1042) and summary["evaluated_on"] == "holdout"
    assert summary["holdout_protocol"] == f"{summary['holdout_rows']} rows held out at random"  # no sessions
    assert summary["improved"] is True
    data = synthetic_dataset()
    assert summary["after"]["rmse"] < 1.5 * data.noise_mm < summary["before"]["rmse"]
    robot = DHTable.from_toml(out / "calibrated.toml")  # the file --robot reads
    names = list(summary["parameters"])
    x = torch.tensor([summary["parameters"][n] for n in names], dtype=torch.float64)
    x[[n.startswith(("dalpha", "dtheta")) for n in names]] *= math.pi / 180
    poses = PoseSet.from_angles(IRB120, data.q[:50])
    nominal_plus_deviation = positions(poses, x[None])[0]
    calibrated = positions(PoseSet.from_angles(robot, data.q[:50]), torch.zeros(1, 24, dtype=torch.float64))[0]
    assert torch.allclose(calibrated, nominal_plus_deviation, atol=1e-9)
    # the anchor written beside the table closes the loop on the measurements
    anchor = torch.tensor(summary["anchor_mm"], dtype=torch.float64)
    model = CableModel(PoseSet.from_angles(robot, data.q), data.lengths)
    r = model.residuals(torch.cat([torch.zeros(24, dtype=torch.float64), anchor])[None])[0]
    assert float(r.square().mean().sqrt()) < 1.5 * data.noise_mm
    assert "calibrated.toml" in capsys.readouterr().out
    # the URDF written beside it (read with our float64 reader) is the same chain, and pytorch-kinematics reads it
    from kinematics.urdf import read_urdf

    chain = read_urdf(out / "calibrated.urdf")
    assert (chain.positions(data.q[:50]) - nominal_plus_deviation).norm(dim=1).max() < 1e-9
    import pytorch_kinematics as pk

    pk_chain = pk.build_serial_chain_from_urdf((out / "calibrated.urdf").read_bytes(), end_link_name="flange")
    pk_positions = pk_chain.forward_kinematics(data.q[:50].float()).get_matrix()[:, :3, 3].double() * 1000
    assert (pk_positions - nominal_plus_deviation).norm(dim=1).max() < 5e-3  # its reader parses in float32


def test_calibrate_says_which_protocol_its_holdout_rmse_comes_from(tmp_path, capsys, robotcali_new):
    """On RobotCali-new (51 detected sessions) the random held-out rows mostly share a session with training rows:
    calibrate says how many, in calibration.json and on its output line, so the RMSE reads as what it is."""
    out = tmp_path / "cal"
    assert main(["calibrate", "--data", str(robotcali_new), "--method", "lm", "--max-iter", "3", "--out",
                 str(out)]) == 0
    summary = json.loads((out / "calibration.json").read_text())
    inside = summary["holdout_rows"] - summary["unseen_session_rows"]
    assert inside > summary["unseen_session_rows"]  # a random draw leaves few sessions unseen
    words = (f"{summary['holdout_rows']} rows held out at random, {inside} of them in sessions with training rows "
             f"(accuracy inside known sessions) and {summary['unseen_session_rows']} in sessions the fit has not seen")
    assert summary["holdout_protocol"] == words and words in capsys.readouterr().out


def test_a_fit_that_predicts_worse_is_not_called_calibrated():
    """``improved`` compares the held-out RMSE after and before; a worse fit and a nominal error of tens of mm each
    get a warning that says what to check (issue 28)."""
    import dataclasses

    from bench.tasks.calibrate import PLAUSIBLE_NOMINAL_MM, calibrate
    from optimizers import StopRule

    result = calibrate(synthetic_dataset(rows=150), "lm", StopRule(max_iter=5))
    assert result.improved and result.cautions() == []
    worse = dataclasses.replace(result, before={**result.before, "rmse": 30.0}, after={**result.after, "rmse": 31.0})
    assert not worse.improved and worse.summary()["improved"] is False
    cautions = worse.cautions()
    assert len(cautions) == 2 and "worse than the nominal one (RMSE 30.000 -> 31.000 mm)" in cautions[0]
    assert f"more than an arm's geometric errors make ({PLAUSIBLE_NOMINAL_MM:g} mm)" in cautions[1]
    assert "--tool-link" in cautions[1] and "joint zeros" in cautions[1]


def test_a_wider_box_lets_a_deviation_beyond_the_default_one_be_found():
    """``--box-scale`` (issue 30's box study, for an engineer): a true da2 of 12 mm lies outside the ±5 mm box; in
    the box ×10 the fit finds it and predicts the held-out rows at the noise, in the default box it cannot."""
    from bench.data.datasets import Simulator
    from bench.tasks.calibrate import calibrate
    from optimizers import StopRule

    data = synthetic_dataset(seed=3, rows=200, simulator=Simulator(frame=(("da2", 12.0),)))
    stop = StopRule(rule="relative", max_iter=200)
    boxed, wide = (calibrate(data, "lm", stop, box_scale=scale) for scale in (1.0, 10.0))
    assert boxed.summary()["parameters"]["da2"] == pytest.approx(5.0) and boxed.after["rmse"] > 0.5
    assert wide.summary()["parameters"]["da2"] == pytest.approx(12.0, abs=0.5) and wide.after["rmse"] < 0.1
    assert wide.summary()["box_scale"] == 10.0
    with pytest.raises(ValueError, match="--box-scale must be a positive finite number"):
        calibrate(data, "lm", stop, box_scale=0.0)


def test_a_calibration_is_replaced_whole_and_only_with_force(tmp_path, capsys):
    """Issue 31: calibrate wrote its files one by one over a previous calibration without --force. Now a folder that
    holds one is refused without --force, one with other files always, and the new files are swapped in whole."""
    out = tmp_path / "cal"
    argv = ["calibrate", "--method", "lm", "--max-iter", "3", "--out", str(out)]
    assert main(argv) == 0
    first = (out / "calibration.json").read_text()
    assert main(argv + ["--seed", "1"]) == 2
    assert "holds a calibration already; give --force to replace it" in capsys.readouterr().err
    assert (out / "calibration.json").read_text() == first  # untouched
    assert main(argv + ["--seed", "1", "--force"]) == 0
    assert (out / "calibration.json").read_text() != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal"]  # no staging folder, no lock file
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    assert main(["calibrate", "--method", "lm", "--max-iter", "3", "--out", str(other), "--force"]) == 2
    assert "holds other files" in capsys.readouterr().err and (other / "notes.txt").is_file()


def test_a_full_disk_during_calibrate_keeps_the_previous_calibration_and_says_so(tmp_path, capsys, monkeypatch):
    """Issue 31: a full disk during calibrate said '--resume continues', which calibrate does not take."""
    import errno

    import bench.storage.run_folder as run_folder

    out = tmp_path / "cal"
    argv = ["calibrate", "--method", "lm", "--max-iter", "3", "--out", str(out)]
    assert main(argv) == 0
    first = (out / "calibration.json").read_text()

    def full(path, data, **options):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(run_folder, "write_atomically", full)
    assert main(argv + ["--force", "--seed", "1"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("calbench: error")]
    assert len(errors) == 1 and "calibrated.toml: No space left on device; what --out held before is kept" in errors[0]
    assert "--resume" not in errors[0]
    assert (out / "calibration.json").read_text() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal"]  # no staging folder left to refuse the next try


def test_calibrate_rejects_bad_settings(tmp_path, capsys):
    assert main(["calibrate", "--holdout", "1.5", "--out", str(tmp_path)]) == 2
    assert "--holdout must be in [0, 1)" in capsys.readouterr().err
    assert main(["calibrate", "--method", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err


def test_to_toml_round_trips(tmp_path):
    robot = IRB120.calibrated(torch.linspace(-0.01, 0.01, 27, dtype=torch.float64), name="round trip")
    (tmp_path / "r.toml").write_text(robot.to_toml())
    again = DHTable.from_toml(tmp_path / "r.toml")
    assert again.name == "round trip"
    for column in ("a", "d", "alpha", "theta_offset"):
        assert getattr(again, column) == pytest.approx(getattr(robot, column), abs=1e-12)
