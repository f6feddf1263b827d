"""Planned against random poses on the simulator (``calbench plan --study``): does measuring the planned poses
calibrate better than measuring as many random ones?

For each robot (:data:`STUDY_ROBOTS`) and seed, :func:`study_rows`

1. draws a true robot, nominal plus the simulator's random deviations (:func:`kinematics.simulate.random_truth`:
   0.8 mm and 0.2° sigma, the scenario's port or tracker frame), :data:`STUDY_CANDIDATES` candidate poses and
   :data:`HELD_OUT_POSES` held-out poses, all uniform within the scenario's joint ranges (its whole workspace);
2. plans each ``N`` of :data:`STUDY_POSES` with the default design of :mod:`kinematics.planning`, D-optimal,
   greedy then exchange, over the candidates' base parameters at the nominal point (nothing tuned: the
   literature's default), and takes the first ``N`` of one random permutation of the same candidates;
3. simulates the measurements of both pose sets with the scenario's noise, calibrates with the project's LM on the
   base parameters of each training set (``--params base``: QR with column pivoting of its Jacobian at its start,
   the port or the frame pre-fitted) under the relative stop rule (``calibrate``'s default), through
   :func:`optimizers.run.run_one`;
4. scores each calibration by the gauge-free position error: the RMS tool-position error over the held-out poses
   after the best rigid alignment of the calibrated positions onto the true ones
   (:func:`kinematics.truth.aligned_rmse`, the ``pos_err_aligned_mm`` of every record).

An ``N`` whose ``N·m`` measurements are fewer than the base parameters (the cable's 20 at ``N`` = 10 or 15) is left
out. study.csv holds one row per robot × seed × ``N`` × selection; the figure and the summary
(:mod:`bench.reporting.plan_figure`) are pure functions of it.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pandas as pd
import torch

from bench.data.datasets import CABLE
from bench.data.scenarios import TRACKER_FRAME, TRACKER_REFLECTOR_MM, UR5_RANGES_DEG, Scenario, lookup
from bench.experiment.parameters import BASE, ParameterSelection
from bench.reporting.figures import save
from bench.reporting.plan_figure import PLANNED, RANDOM, figure_plan_study, study_summary
from bench.storage.run_folder import write_atomically
from bench.tasks.plan import nominal_model, scenario_ranges
from kinematics import CableModel, PoseSet, PositionModel, positions
from kinematics.planning import base_design_matrix, exchange, greedy
from kinematics.simulate import random_joint_angles, random_truth, simulate_cable_lengths, simulate_positions
from kinematics.truth import aligned_rmse
from optimizers import Problem, StopRule, make
from optimizers.run import run_one

UR5_TRACKER = Scenario("ur5-tracker", "synthetic UR5 (axes 2-3-4 parallel) measured by a laser tracker: xyz of a "
                       "reflector, noise 0.02 mm per axis, Hayati's parameterisation; the tracker's frame and the "
                       "reflector are identified", robot="ur5", model="position", parameterisation="hayati",
                       noise_mm=0.02, base_frame=True, tool_point_mm=TRACKER_REFLECTOR_MM,
                       joint_ranges_deg=UR5_RANGES_DEG, true_frame=TRACKER_FRAME)
"""The study's UR arm with a tracker: ``irb120-tracker``'s tracker and reflector on ``ur5-hayati``'s arm (not a
registered scenario: the study's own)."""
STUDY_ROBOTS: dict[str, str | Scenario] = {"irb120-cable": "synthetic", "ur5-tracker": UR5_TRACKER}
"""The study's robots by the name its CSV gives them: the IRB 120 cable default and a UR5 with a tracker. Any
registered synthetic scenario's name works as well."""
STUDY_POSES = (10, 15, 20, 25, 30, 40, 60)
STUDY_SEEDS = 20
STUDY_CANDIDATES = 2000
HELD_OUT_POSES = 500
STUDY_SEED = 30_000
"""Seed ``s`` of the study draws its truth and poses from ``STUDY_SEED + s`` (apart from the synthetic data sets'
``10_000 + s``)."""
STUDY_FILES = ("study.csv", "study.json", "study.png", "study.svg")


def study_scenario(name: str) -> Scenario:
    """The scenario of a study robot's name (:data:`STUDY_ROBOTS`, else a registered synthetic scenario)."""
    known = STUDY_ROBOTS.get(name, name)
    scenario = known if isinstance(known, Scenario) else lookup(known)
    if not scenario.is_synthetic or scenario.model not in (CABLE, "position"):
        raise ValueError(f"--study-robots {name}: the study simulates its robots; give one of "
                         f"{', '.join(STUDY_ROBOTS)} or a synthetic cable or tracker scenario")
    return scenario


def study_rows(name: str, seed: int, poses=STUDY_POSES, candidates: int = STUDY_CANDIDATES,
               held_out: int = HELD_OUT_POSES, box_scale: float = 1.0) -> list[dict]:
    """The study's rows of one robot and seed (module docstring): one per ``N`` and selection."""
    scenario = study_scenario(name)
    robot = scenario.kinematics()
    true_robot = robot if scenario.truth_parameterisation is None else scenario.kinematics(
        scenario.truth_parameterisation)
    cable = scenario.model == CABLE
    generator = torch.Generator().manual_seed(STUDY_SEED + seed)
    truth = random_truth(true_robot, generator, anchor=scenario.anchor_mm if cable else None,
                         frame=dict(scenario.true_frame))
    ranges = scenario_ranges(scenario, robot)
    q_candidates = random_joint_angles(candidates, ranges, generator)  # (C, n)
    q_held = random_joint_angles(held_out, ranges, generator)  # (H, n)
    true_held = positions(PoseSet.from_angles(true_robot, q_held), truth.x[None])[0].numpy()  # (H, 3)
    model, x0 = nominal_model(robot, q_candidates, scenario.model, scenario.anchor_mm, scenario.true_frame)
    jac, _ = base_design_matrix(model, x0)  # (C, m, p)
    m, p = jac.shape[1:]
    usable = [n for n in poses if n * m >= p and n <= candidates]
    if not usable:
        return []
    prefix = greedy(jac, max(usable))  # the greedy design of every N is its first N
    order = torch.randperm(candidates, generator=generator)

    def error(indices: torch.Tensor, noise_seed: int) -> dict:
        q = q_candidates[indices]
        noise = torch.Generator().manual_seed(noise_seed)
        simulate = simulate_cable_lengths if cable else simulate_positions
        readings = simulate(true_robot, q, truth, scenario.noise_mm, noise)
        x, status, on_bound = calibrate_lm(robot, q, readings, cable, seed, box_scale)
        if x is None:
            return {"error_mm": math.nan, "status": status, "on_bound": on_bound}
        held = positions(PoseSet.from_angles(robot, q_held), x[None])[0].numpy()
        return {"error_mm": aligned_rmse(held, true_held), "status": status, "on_bound": on_bound}

    rows = []
    for n in usable:
        planned, _, _ = exchange(jac, prefix[:n])
        for selection, indices in ((PLANNED, planned), (RANDOM, order[:n])):
            noise_seed = STUDY_SEED * 1000 + seed * 1000 + n * 2 + (selection == RANDOM)
            rows.append({"robot": name, "seed": seed, "N": n, "selection": selection, **error(indices, noise_seed)})
    return rows


def calibrate_lm(robot, q: torch.Tensor, readings: torch.Tensor, cable: bool, seed: int, box_scale: float = 1.0
                 ) -> tuple[torch.Tensor | None, str, int]:
    """The project's LM (``optimizers.make("lm")`` through :func:`optimizers.run.run_one`) on the base parameters of
    the training set (``--params base``), from the nominal with the port or the frame pre-fitted, in the default box
    scaled by ``box_scale`` (``--box-scale``): the whole calibrated vector ``(P,)`` (``None`` when the fit failed),
    the outcome's status and how many of the estimated parameters ended on a bound."""
    poses = PoseSet.from_angles(robot, q)
    model = CableModel(poses, readings) if cable else PositionModel(poses, readings)
    x0 = model.start()
    mask = ParameterSelection(BASE).mask(model, x0)
    problem = Problem.from_model(model, x0)
    problem = (problem if box_scale == 1.0 else problem.widened(box_scale)).masked(mask)
    outcome = run_one(make("lm"), problem, StopRule.relative(), seed)
    if not outcome.usable or outcome.result is None:
        return None, outcome.status, 0
    x = outcome.result.x
    width = problem.upper - problem.lower
    on_bound = int(((x - problem.lower <= 1e-9 * width) | (problem.upper - x <= 1e-9 * width)).sum())
    return mask.embed(x), outcome.status, on_bound


def run_study(robots=tuple(STUDY_ROBOTS), seeds: int = STUDY_SEEDS, poses=STUDY_POSES,
              candidates: int = STUDY_CANDIDATES, held_out: int = HELD_OUT_POSES, progress=None,
              box_scale: float = 1.0) -> pd.DataFrame:
    """study.csv's rows for ``robots`` × seeds ``0..seeds-1``; ``progress(robot, seed)`` after each, if given."""
    if seeds < 1:
        raise ValueError(f"--study-seeds must be at least 1, got {seeds}")
    if not (math.isfinite(box_scale) and box_scale > 0):
        raise ValueError(f"--box-scale must be a positive finite number, got {box_scale}")
    rows = []
    for name in robots:
        study_scenario(name)  # refuse an unknown robot before any work
    for name in robots:
        for seed in range(seeds):
            rows += study_rows(name, seed, poses, candidates, held_out, box_scale)
            if progress is not None:
                progress(name, seed)
    return pd.DataFrame(rows, columns=["robot", "seed", "N", "selection", "error_mm", "status", "on_bound"])


def write_study(frame: pd.DataFrame, folder: Path, settings: dict) -> list[Path]:
    """study.csv, then, read back from it, the figure (study.png, .svg) and study.json (the settings, the wall
    time and the summary at every N), into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    csv = folder / "study.csv"
    write_atomically(csv, frame.to_csv(index=False, float_format="%.6g").encode())
    stored = pd.read_csv(csv)  # the figure and the summary from the file, as anyone would recompute them
    written = [csv, *save(figure_plan_study(stored), folder / "study")]
    doc = {**settings, "summary": study_summary(stored)}
    write_atomically(folder / "study.json", (json.dumps(doc, indent=2) + "\n").encode())
    return [*written, folder / "study.json"]


def study(folder: Path, robots=tuple(STUDY_ROBOTS), seeds: int = STUDY_SEEDS, poses=STUDY_POSES,
          candidates: int = STUDY_CANDIDATES, progress=None, box_scale: float = 1.0
          ) -> tuple[pd.DataFrame, list[Path], float]:
    """:func:`run_study`, timed, then :func:`write_study`: the rows, the files and the wall time (s)."""
    started = time.perf_counter()
    frame = run_study(robots, seeds, poses, candidates, HELD_OUT_POSES, progress, box_scale)
    seconds = time.perf_counter() - started
    settings = {"robots": list(robots), "seeds": seeds, "poses": list(poses), "candidates": candidates,
                "held_out_poses": HELD_OUT_POSES,
                "design": "D-optimal, greedy then Fedorov-style exchange, base parameters at the nominal "
                          "(kinematics.planning)",
                "calibration": "lm on the base parameters of each training set, relative stop rule",
                "box_scale": box_scale,
                "error": "gauge-free position error (RMS after rigid alignment) over the held-out poses, mm",
                "wall_seconds": round(seconds, 1), "threads": torch.get_num_threads()}
    return frame, write_study(frame, folder, settings), seconds
