"""Several reflectors per pose (issue 28, item 2): files with x1, y1, z1, x2, ... (any names through --columns),
each reflector its own residuals (``--model position``) or three of them as a frame (``--model pose``), the
simulator with known offsets, the refusals, and what the extra points identify."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
import torch

from bench.cli.flag_values import tool_point
from bench.cli.main import main
from bench.data.datasets import Simulator, load_table
from bench.data.files import DataError, DataOptions
from bench.experiment.case_models import case_models
from kinematics import IRB120
from kinematics.chain import with_frames
from kinematics.identifiability import model_identifiability
from kinematics.jacobian import batched_jacobian
from kinematics.measurement import PositionModel
from kinematics.reflectors import ReflectorsModel, points_frame
from optimizers import Problem, StopRule, make

ROBOT = with_frames(IRB120)
"""What ``--model position`` makes of ``--robot irb120``: the tracker's frame and a tool point at the flange."""
FRAME = (("base_x", 1200.0), ("base_y", 300.0), ("base_z", -200.0), ("base_rz", -0.4))
OFFSETS = ((30.0, 0.0, 80.0), (-60.0, 50.0, 90.0), (20.0, -70.0, 110.0))
"""Three SMRs on a nest a decimetre off the flange (mm, flange frame)."""
RANGES = ((-150, 150), (-60, 60), (-60, 50), (-150, 150), (-100, 100), (-150, 150))
NOISE = 0.02
JOINTS = ("shoulder", "upper_arm", "fore_arm", "wrist_1", "wrist_2", "wrist_3")


def simulated(rows: int, offsets=OFFSETS, seed: int = 3):
    simulator = Simulator(measurement="position", ranges_deg=RANGES, frame=FRAME, reflectors=offsets)
    return simulator.dataset(ROBOT, torch.Generator().manual_seed(seed), rows, NOISE, "smr")


def smr_file(tmp_path, rows: int = 150):
    """A K = 3 tracker file as an instrument might write it: joints by name in radians, points ``smr{k}_{axis}``."""
    data = simulated(rows)
    table = pd.DataFrame(data.q.numpy(), columns=list(JOINTS))
    points = data.reflectors.numpy()
    for k in range(3):
        for j, axis in enumerate("xyz"):
            table[f"smr{k + 1}_{axis}"] = points[:, k, j]
    path = tmp_path / "smr.csv"
    table.to_csv(path, index=False)
    mapping = ",".join([f"{name}=q{i + 1}" for i, name in enumerate(JOINTS)]
                       + [f"smr{k}_{a}={a}{k}" for k in (1, 2, 3) for a in "xyz"])
    return path, data, mapping


def test_a_three_reflector_file_calibrates_end_to_end_to_the_noise(tmp_path):
    """Joint-named columns in radians and renamed SMR columns (--columns), ``calibrate --model position`` with the
    offsets pre-fitted: the held-out RMSE over the 9 coordinates of each pose is within 2× the simulated noise."""
    path, data, mapping = smr_file(tmp_path)
    out = tmp_path / "cal"
    assert main(["calibrate", "--data", str(path), "--columns", mapping, "--angle-unit", "rad", "--model", "position",
                 "--method", "lm", "--stop", "relative", "--out", str(out)]) == 0
    summary = json.loads((out / "calibration.json").read_text())
    assert summary["before"]["rmse"] > 10 * NOISE
    assert summary["after"]["rmse"] < 2 * NOISE
    fitted = [summary["parameters"][f"tool_{a}{k + 1}"] for k in range(3) for a in "xyz"]
    assert max(abs(f - t) for f, t in zip(fitted, sum(OFFSETS, ()))) < 5.0  # the offsets up to the arm's gauge
    dataset = load_table(path, robot=ROBOT, options=DataOptions(angle_unit="rad", columns=tool_columns(mapping)))
    torch.testing.assert_close(dataset.reflectors, data.reflectors, rtol=0, atol=1e-9)
    assert dataset.describe()["reflectors"] == 3 and dataset.models == ("position", "pose")


def tool_columns(mapping: str) -> tuple[tuple[str, str], ...]:
    return tuple(tuple(item.split("=")) for item in mapping.split(","))  # type: ignore[misc]


def test_the_frame_of_three_reflectors_fits_the_pose_model(tmp_path):
    """``--model pose`` on three reflectors: each pose's frame by Gram–Schmidt (origin at reflector 1, e1 toward 2)
    fitted with the layout's rotation; the held-out error, positions and weighted orientations, is near the noise."""
    data = simulated(120)
    train, check = case_models(data, torch.arange(96), torch.arange(96, 120), "pose")
    assert train.layout.names[-6:] == ("tool_x", "tool_y", "tool_z", "tool_rz", "tool_ry", "tool_rx")
    frame = points_frame(data.reflectors[:1])[0]
    torch.testing.assert_close(frame.T @ frame, torch.eye(3, dtype=torch.float64))
    assert float(torch.det(frame)) == pytest.approx(1.0)
    x0 = train.start()
    jac = train.jacobian(x0[None])[0]
    torch.testing.assert_close(jac, batched_jacobian(train.residuals, x0[None])[0], atol=1e-7, rtol=1e-7)
    result = make("lm").minimize(Problem.from_model(train, x0), x0, StopRule.relative(),
                                 torch.Generator().manual_seed(0))
    solution = result.x
    assert float(check.residuals(x0[None]).square().mean().sqrt()) > 10 * NOISE
    assert float(check.residuals(solution[None]).square().mean().sqrt()) < 2 * NOISE


def test_each_reflector_has_its_own_offset_and_three_residuals():
    """K tool points: 3 parameters each (``tool_x{k}`` ...), after the flange chain's parameters in the tracker
    chain's order, bounded like the one tool point (±200 mm, searched at ±5 mm); 3K residuals per pose; the
    closed-form Jacobian is autodiff's; a single reflector's entries are the position model's."""
    data = simulated(20)
    model = case_models(data, torch.arange(20), torch.arange(2), "position")[0]
    assert isinstance(model, ReflectorsModel)
    single = PositionModel(data.poses(), data.measured)
    names = model.layout.names
    assert len(names) == single.layout.size + 6
    assert names[: single.layout.size - 3] == single.layout.names[:-3]
    assert names[-9:] == tuple(f"tool_{a}{k}" for k in (1, 2, 3) for a in "xyz")
    x = model.start()
    assert model.residuals(x[None]).shape == (1, 20 * 9)
    lower, upper = model.layout.bounds(x)  # the tool group's own bounds (±200 mm), the arm's search box (±5 mm)
    assert torch.allclose(upper[-9:] - x[-9:], torch.full((9,), 200.0, dtype=torch.float64))
    search_lower, search_upper = model.layout.search_bounds(x)
    assert torch.allclose(search_upper[-9:] - x[-9:], torch.full((9,), 5.0, dtype=torch.float64))
    probe = x[None] + 1e-3 * torch.randn(2, len(names), generator=torch.Generator().manual_seed(0),
                                         dtype=torch.float64)
    torch.testing.assert_close(model.jacobian(probe), batched_jacobian(model.residuals, probe), atol=1e-8, rtol=1e-8)
    on_chain = x[: single.layout.size]  # the tracker chain's vector: reflector 1 as its tool point
    torch.testing.assert_close(model.residuals(x[None]).reshape(20, 3, 3)[:, 0], single.residuals(on_chain[None])
                               .reshape(20, 3))


def test_tool_starts_per_reflector():
    """``--tool x,y,z;x,y,z;x,y,z`` gives each reflector its start (the tracker's frame alone pre-fitted); one point
    or a wrong count for three reflectors is refused naming --tool."""
    assert tool_point("1,2,3;4,5,6") == ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    assert tool_point("1,2,3") == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError, match="one x,y,z per reflector"):
        tool_point("1,2,3;4,5")
    data = simulated(30)
    robot = with_frames(IRB120, OFFSETS)
    model = ReflectorsModel(PositionModel(data.poses(), data.measured).poses.__class__.from_angles(robot, data.q),
                            data.reflectors)
    assert model.start()[-9:].abs().max() == 0.0  # at the given starts
    assert float(model.residuals(model.start()[None]).square().mean().sqrt()) < 5.0
    for tool, message in ((OFFSETS[:2], "--tool gives 2 points, the data have 3 reflectors"),
                          (OFFSETS[0], "--tool gives one point, the data have 3 reflectors")):
        poses = data.poses().__class__.from_angles(with_frames(IRB120, tool), data.q)
        with pytest.raises(ValueError, match=message):
            ReflectorsModel(poses, data.reflectors)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.drop(columns="smr2_z"), r"smr.csv: the reflector columns are incomplete: missing z2"),
    (lambda t: t.assign(smr3_y=t["smr3_y"].where(t.index != 4)),
     r"smr.csv, row 6, column 'y3' \(file column 'smr3_y'\): an empty cell"),
    (lambda t: t.assign(smr1_x=t["smr1_x"].astype(object).where(t.index != 0, "nan")),
     r"smr.csv, row 2, column 'x1' \(file column 'smr1_x'\): 'nan', not a finite number"),
    (lambda t: t.assign(x=1.0, y=1.0, z=1.0), r"both x, y, z and reflector columns"),
])
def test_reflector_files_are_refused_naming_row_and_column(tmp_path, edit, message, capsys):
    """A missing coordinate (an incomplete reflector column set), an empty or NaN cell: one line naming the file,
    row (the header is row 1) and column, through the CLI as well."""
    path, _, mapping = smr_file(tmp_path, rows=20)
    edit(pd.read_csv(path)).to_csv(path, index=False)
    columns = tuple(pair for pair in tool_columns(mapping) if pair[0] in pd.read_csv(path, nrows=0).columns)
    with pytest.raises(DataError, match=message):
        load_table(path, robot=ROBOT, options=DataOptions(angle_unit="rad", columns=columns))
    if "row" in message:
        assert main(["identify", "--data", str(path), "--columns", mapping, "--angle-unit", "rad", "--model",
                     "position"]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_three_reflectors_identify_more_than_one_on_the_same_poses():
    """On the same 40 poses, three reflectors determine more of the arm than one (``calbench identify``'s
    analysis, :mod:`kinematics.identifiability`): a higher rank and a better-conditioned base set, and every
    geometry parameter the single point estimates on its own the three do too. (Both at their starts: the single
    point's offset pre-fitted with the frame, as the three's, not at the flange, on joint 6's axis, where it
    would leave more of the wrist in combinations.)"""
    data = simulated(40)
    three = case_models(data, torch.arange(40), torch.arange(2), "position")[0]
    one = PositionModel(data.poses(), data.measured)
    analyses = {name: model_identifiability(model, model.start()) for name, model in (("one", one), ("three", three))}
    geometry = {name: {n for n, role in zip(a.names, a.roles()) if role == "base"
                       and not n.startswith(("base_", "tool_"))} for name, a in analyses.items()}
    assert analyses["three"].rank > analyses["one"].rank
    assert geometry["one"] <= geometry["three"]
    assert analyses["three"].condition < analyses["one"].condition
    assert not math.isnan(analyses["three"].condition)
