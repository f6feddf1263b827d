"""Draw the figures of a ``calbench diagnose`` folder again from what it stores, without the diagnosis.

The figures show the residuals of the paper's model fitted on all rows. diagnose.json names the data file (its path,
SHA-256 and reading options) and the plain model's RMSE; the residuals are that one fit again (:func:`plain_fit`,
the bounded LM that :func:`bench.tasks.diagnose.diagnose` runs first: seconds, where the whole diagnosis takes
minutes). A file whose hash or whose fit's RMSE is not the stored one is refused, so a figure never shows other
data than its folder's tables. Unchanged figures are left as they are (:mod:`bench.reporting.figure_files`)::

    python -m bench.tasks.diagnose_figures results/reference/diagnose-robotcali-{new,130}
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from bench.data.datasets import Dataset, load_dataset
from bench.data.files import DataOptions
from bench.experiment.case_models import case_models
from bench.reporting.diagnose_figures import write_diagnose_figures
from bench.tasks.diagnose import fit
from kinematics import robot_from_spec
from kinematics.extensions import BASE_MODEL

ROOT = Path(__file__).resolve().parents[2]
"""The checkout: diagnose.json's data paths are relative to where diagnose ran (the repository root, README)."""
RMSE_TOLERANCE = 1e-9
"""Relative: the fit again gives the stored RMSE to rounding (the bounded LM is deterministic)."""


def plain_fit(dataset: Dataset) -> np.ndarray:
    """The residuals ``(N,)`` of the paper's model fitted on all rows of ``dataset``, as :func:`diagnose` has them."""
    everything = torch.arange(len(dataset))
    model, _ = case_models(dataset, everything, everything[:1], BASE_MODEL)
    x, _ = fit(model)
    return model.residuals(x[None])[0].numpy()


def stored_dataset(doc: dict, robot: str = "irb120") -> Dataset:
    """The data set diagnose.json's ``doc`` describes (``doc["data"]``), checked against its hash and robot."""
    data = doc["data"]
    path = Path(data["path"])
    if not path.is_absolute() and not path.is_file():
        path = ROOT / path
    dataset = load_dataset(str(path), robot=robot_from_spec(robot), options=DataOptions(**data["options"]))
    if dataset.sha256 != data["sha256"] or dataset.robot.name != doc["robot"]:
        raise ValueError(f"{path}: not the data diagnose.json describes (sha256 {str(dataset.sha256)[:12]} against "
                         f"{data['sha256'][:12]}, robot {dataset.robot.name!r} against {doc['robot']!r})")
    return dataset


def rebuild(folder: Path, robot: str = "irb120") -> list[Path]:
    """Draws the figures of the diagnose folder ``folder`` again (module docstring); returns their paths."""
    doc = json.loads((folder / "diagnose.json").read_text())
    dataset = stored_dataset(doc, robot)
    residuals = plain_fit(dataset)
    rmse = math.sqrt(float(np.mean(residuals**2)))
    if not math.isclose(rmse, doc["baseline_rmse"], rel_tol=RMSE_TOLERANCE):
        raise ValueError(f"{folder}: the fit gives {rmse!r} mm RMS, diagnose.json {doc['baseline_rmse']!r}")
    assert dataset.lengths is not None  # diagnose refuses tracker data
    return write_diagnose_figures(folder, dataset.name, residuals, dataset.groups,
                                  torch.rad2deg(dataset.q).numpy(), dataset.lengths.numpy())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.tasks.diagnose_figures", description=__doc__.split("\n")[0])
    parser.add_argument("folders", nargs="+", type=Path, help="diagnose output folders (each with diagnose.json)")
    parser.add_argument("--robot", default="irb120", help="the robot the diagnosis ran with (default: irb120)")
    args = parser.parse_args(argv)
    for folder in args.folders:
        rebuild(folder, args.robot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
