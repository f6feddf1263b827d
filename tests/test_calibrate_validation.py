"""``calibrate --validation``: k-fold and leave-one-out cross-validation on few poses (issue 28), the hold-out it
replaces, and the one-line errors of bad values."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
import torch
from scipy.spatial.transform import Rotation

from bench.cli.main import main
from bench.data.datasets import Simulator
from bench.tasks.validation import LOO_MAX_ROWS, CrossValidation, Fold, Validation, cross_validate, parse_validation
from kinematics import IRB120
from kinematics.chain import dh_chain
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG

FRAME = (("base_x", 1200.0), ("base_y", 300.0), ("base_z", -200.0), ("base_rz", -0.4))


def pose_csv(tmp_path, rows: int) -> str:
    """A 6-DoF tracker file of ``rows`` poses (x, y, z and a unit quaternion: six residuals per pose), simulated on
    what ``--model pose`` makes of ``--robot irb120`` (the tracker's frame and a reflector at the flange)."""
    robot = dh_chain(IRB120, base=True, tool=(0.0, 0.0, 0.0))
    data = Simulator(measurement="pose", ranges_deg=ROBOTCALI_JOINT_RANGES_DEG, frame=FRAME).dataset(
        robot, torch.Generator().manual_seed(5), rows, 0.02, "pose")
    table = pd.DataFrame(torch.rad2deg(data.q).numpy(), columns=[f"q{i}" for i in range(1, 7)])
    table[["x", "y", "z"]] = data.measured.numpy()
    xyzw = Rotation.from_matrix(data.orientations.numpy()).as_quat()  # scipy: x, y, z, w
    table[["qw", "qx", "qy", "qz"]] = xyzw[:, [3, 0, 1, 2]]
    path = tmp_path / f"pose{rows}.csv"
    table.to_csv(path, index=False)
    return str(path)


def test_a_25_pose_data_set_calibrates_its_base_parameters_with_a_k_fold_error(tmp_path, capsys):
    """Issue 28's bar: 25 poses of six residuals calibrate their base parameters; ``kfold:5`` reports the pooled
    held-out RMSE of five fits, each on 20 poses, far below the nominal's on the same folds, while the written
    parameters are the fit on all 25 rows (the same as ``holdout:0``'s)."""
    data = pose_csv(tmp_path, 25)
    argv = ["calibrate", "--data", data, "--model", "pose", "--params", "base", "--method", "lm"]
    assert main([*argv, "--validation", "kfold:5", "--out", str(tmp_path / "kfold")]) == 0
    out = capsys.readouterr().out
    assert "cross-validation RMSE" in out and "5-fold cross-validation over 25 rows" in out
    summary = json.loads((tmp_path / "kfold" / "calibration.json").read_text())
    block = summary["validation"]
    assert block["protocol"] == "kfold" and block["folds"] == 5 and block["fold_rows"] == [5] * 5
    assert len(block["fold_rmse"]) == 5 and len(block["nominal"]["fold_rmse"]) == 5
    assert math.isfinite(block["rmse"]) and 0 < block["rmse"] < 0.1 * block["nominal"]["rmse"]
    assert 0 < block["rmse_standard_error"] < block["rmse"]
    assert block["max"] >= block["rmse"] and block["assignment"] == "random rows"
    pooled = math.sqrt(sum(r * r for r in block["fold_rmse"]) / 5)  # equal folds: the pooled RMSE is their RMS
    assert block["rmse"] == pytest.approx(pooled, rel=1e-12)
    assert summary["after"]["rmse"] == block["rmse"] and summary["before"]["rmse"] == block["nominal"]["rmse"]
    assert summary["evaluated_on"] == "cross-validation" and summary["improved"] is True
    assert summary["train_rows"] == 25 and summary["holdout_rows"] == 0 and summary["fixed"]  # the base set
    assert main([*argv, "--validation", "holdout:0", "--out", str(tmp_path / "all")]) == 0
    every_row = json.loads((tmp_path / "all" / "calibration.json").read_text())
    assert every_row["parameters"] == summary["parameters"]
    assert (tmp_path / "all" / "calibrated.urdf").read_text() == (tmp_path / "kfold" / "calibrated.urdf").read_text()


def test_holdout_spellings_are_the_same_calibration(tmp_path):
    """The default is ``holdout:0.2``; ``--holdout F`` is ``--validation holdout:F``: the same split, fit and files."""
    quick = ["calibrate", "--method", "lm", "--max-iter", "3"]
    runs = {"default": [], "holdout": ["--holdout", "0.2"], "validation": ["--validation", "holdout:0.2"]}
    texts = {}
    for name, flags in runs.items():
        assert main([*quick, *flags, "--out", str(tmp_path / name)]) == 0
        texts[name] = (tmp_path / name / "calibration.json").read_text()
    assert texts["default"] == texts["holdout"] == texts["validation"]
    summary = json.loads(texts["default"])
    assert summary["validation"] == {"protocol": "holdout", "spec": "holdout:0.2", "share": 0.2, "rows": 208}
    assert summary["evaluated_on"] == "holdout" and summary["holdout_rows"] == 208


@pytest.mark.parametrize(("flags", "message"), [
    (["--validation", "kfold:1"], "--validation kfold:K needs a whole K of at least 2 folds, got 'kfold:1'"),
    (["--validation", "kfold:x"], "--validation kfold:K needs a whole K of at least 2 folds, got 'kfold:x'"),
    (["--validation", "holdout:1.5"], "--validation holdout:F needs 0 <= F < 1, got 'holdout:1.5'"),
    (["--validation", "fold:5"], "--validation must be holdout:F (0 <= F < 1), kfold:K (K >= 2) or loo"),
    (["--validation", "kfold:2000"], "--validation kfold:2000 needs at least 2000 rows; the data set has 1042"),
    (["--validation", "loo"], f"--validation loo refits once per row: 1042 rows are more than {LOO_MAX_ROWS}; use "
                              f"--validation kfold:10"),
    (["--validation", "kfold:5", "--holdout", "0.2"], "give --validation or --holdout"),
    (["--holdout", "1.5"], "--holdout must be in [0, 1), got 1.5"),
])
def test_bad_validation_values_are_one_line_errors(tmp_path, capsys, flags, message):
    assert main(["calibrate", "--method", "lm", *flags, "--out", str(tmp_path / "cal")]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(errors) == 1 and message in errors[0]
    assert not (tmp_path / "cal").exists()


def test_folds_too_small_to_train_on_name_the_fold_count(tmp_path, capsys):
    """12 poses (72 residuals) identify the 33 parameters; each half of ``kfold:2`` (36 residuals) cannot."""
    data = pose_csv(tmp_path, 12)
    assert main(["calibrate", "--data", data, "--model", "pose", "--method", "lm", "--validation", "kfold:2",
                 "--max-iter", "3", "--out", str(tmp_path / "cal")]) == 2
    err = capsys.readouterr().err
    assert "6 training rows (36 residuals) are too few for 33 parameters (at least 66 residuals)" in err
    assert "use more folds (--validation kfold:K)" in err


def test_folds_are_seeded_disjoint_near_equal_and_cover_every_row():
    five = Validation("kfold", folds=5)
    folds = five.fold_rows(23, seed=3)
    assert sorted(len(f) for f in folds) == [4, 4, 5, 5, 5]
    assert sorted(torch.cat(folds).tolist()) == list(range(23))
    assert all(torch.equal(a, b) for a, b in zip(folds, five.fold_rows(23, seed=3)))
    assert not torch.equal(torch.cat(folds), torch.cat(five.fold_rows(23, seed=4)))
    holdout = torch.randperm(25, generator=torch.Generator().manual_seed(0))[:round(0.2 * 25)]
    assert torch.equal(five.fold_rows(25, seed=0)[0], holdout)  # fold 0 of kfold:5 is holdout:0.2's draw
    loo = Validation("loo").fold_rows(7, seed=0)
    assert len(loo) == 7 and all(len(f) == 1 for f in loo)
    assert parse_validation("LOO") == Validation("loo") and parse_validation("holdout:0").share == 0.0
    assert parse_validation("kfold:10").spelled() == "kfold:10" and Validation().spelled() == "holdout:0.2"


def test_cross_validate_trains_each_fold_on_the_others_and_pools_their_predictions():
    """Each fit sees every row but its fold's; the pooled RMSE is over all held-out residuals, the standard error
    the folds' spread over sqrt(K); with sessions, the words say how many held-out rows no fold's fit has seen."""
    seen = []

    def fit(train: torch.Tensor, check: torch.Tensor) -> Fold:
        seen.append((set(train.tolist()), set(check.tolist())))
        r = check.double() + 1.0
        return Fold(len(check), before=2 * r, after=r, unseen_session_rows=int(check[0]) % 2)

    cv = cross_validate(Validation("loo"), 4, seed=1, fit=fit, sessions=3)
    assert all(not train & check and train | check == {0, 1, 2, 3} for train, check in seen)
    assert cv.pooled("after")["rmse"] == pytest.approx(math.sqrt((1 + 4 + 9 + 16) / 4))
    assert cv.fold_rmse("before") == pytest.approx([2 * v for v in cv.fold_rmse("after")])
    assert cv.standard_error() == pytest.approx(float(torch.tensor([1.0, 2, 3, 4]).std()) / 2)
    block = cv.describe()
    assert block["protocol"] == "loo" and block["folds"] == 4 and block["unseen_session_rows"] == 2
    words = cv.words()
    assert words.startswith("leave-one-out cross-validation over 4 rows (seed 1; folds of random rows)")
    assert "2 held-out rows in sessions with training rows" in words and "2 in sessions their fold's fit" in words
    assert "sessions" not in CrossValidation(Validation("loo"), cv.folds, 1).words()
