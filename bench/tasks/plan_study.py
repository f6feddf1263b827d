"""Planned against random poses on the simulator (``calbench plan --study``): does measuring the planned poses
calibrate better than measuring as many random ones?

For each robot (:data:`STUDY_ROBOTS`) and seed, :func:`study_rows`

1. draws a true robot, nominal plus the simulator's random deviations (:func:`kinematics.simulate.random_truth`:
   0.8 mm and 0.2° sigma, the scenario's port or tracker frame), :data:`STUDY_CANDIDATES` candidate poses and
   :data:`HELD_OUT_POSES` held-out poses, all uniform within the scenario's joint ranges (its whole workspace);
2. plans each ``N`` of :data:`STUDY_POSES` over the candidates' base parameters at the nominal point, greedy then
   exchange (:mod:`kinematics.planning`), with two criteria (:data:`STUDY_LABELS`): the study's design,
   ``planned``, I-optimal (the mean variance of the gauge-free tool position over the candidates' own workspace,
   :func:`kinematics.planning.workspace_reference`: nothing of the held-out poses), and beside it the literature's
   D-optimal design, ``d-optimal``; and takes the first ``N`` of one random permutation of the same candidates;
3. simulates the measurements of each pose set with the scenario's noise, calibrates with the project's LM on the
   base parameters of each training set (``--params base``: QR with column pivoting of its Jacobian at its start,
   the port or the frame pre-fitted) under the relative stop rule (``calibrate``'s default), through
   :func:`optimizers.run.run_one`;
4. scores each calibration by the gauge-free position error: the RMS tool-position error over the held-out poses
   after the best rigid alignment of the calibrated positions onto the true ones
   (:func:`kinematics.truth.aligned_rmse`, the ``pos_err_aligned_mm`` of every record).

**How the study's design was chosen.** On the tuning seeds alone (:data:`TUNING_FIRST_SEED`: seeds 1000..1009,
truths and poses from ``STUDY_SEED + s``, disjoint from the study's 0..19; ``calbench plan --tuning``, committed in
results/plan/tuning/), the D-optimal and the I-optimal designs ran the same protocol, and :data:`TUNING_RULE`,
fixed before the run, chose: geometric mean of the ratio over random across both robots and every ``N``, 0.534
for D-optimal, 0.495 for I-optimal, so I-optimal is the study's ``planned``. Nothing else was tuned: the candidate
count (2000), the exchange (greedy start, at most 20 passes; every run stopped before; the I exchange's second
start, the D-optimal design, answers the criterion's own value: :func:`kinematics.planning.i_exchange`), the
reference (the candidates' gauge-free information: the error the study scores, by construction) and the base
parameters (the tracker's frame stays in them: the I criterion's reference gives a rigid motion, hence the frame,
no weight, while the frame's correlation with the arm's parameters stays in ``(JᵀJ)⁻¹``) are the ones the design's
definition gives.

**What a design can do here.** To first order the expected squared error of a design is ``σ² I``, and
:func:`kinematics.planning.i_lower_bound` bounds ``I`` over every ``N`` of the candidates. For the UR5 with a
tracker at ``N`` = 30 (the study's seeds, medians): that limit is 0.0139 mm RMS, the I-optimal design's 0.0142 mm
(its median error in the study agrees), a random design's expected error 0.0208 mm, but random poses' median error
0.0182 mm (a random design's error sits in a few poorly seen directions: a long upper tail, a lower median). So
the 0.7 bar at ``N`` = 30 (0.0127 mm) lies below what any 30 of these candidates can be expected to give.

An ``N`` whose ``N·m`` measurements are fewer than the base parameters (the cable's 20 at ``N`` = 10 or 15) is left
out. study.csv holds one row per robot × seed × ``N`` × selection (``planned``, ``d-optimal``, ``random``); the
figure and the summary (:mod:`bench.reporting.plan_figure`) are pure functions of it.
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
from kinematics.planning import (
    CRITERIA,
    D_OPTIMAL,
    I_OPTIMAL,
    O1,
    O3,
    base_design_matrix,
    exchange,
    greedy,
    i_exchange,
    workspace_reference,
)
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
STUDY_CRITERION = I_OPTIMAL
"""The study's design ("planned"): chosen on the tuning seeds (module docstring), never on the study's."""
STUDY_LABELS = {STUDY_CRITERION: PLANNED, D_OPTIMAL: "d-optimal"}
"""The study's designs, ``{criterion: selection label}``: the planned poses, then the literature's D-optimal
design beside them."""
TUNING_FIRST_SEED, TUNING_SEEDS = 1000, 10
"""The tuning set: seeds 1000..1009 (truths and poses from ``STUDY_SEED + s``), disjoint from the study's 0..19."""
TUNING_LABELS = {D_OPTIMAL: "d-optimal", I_OPTIMAL: "i-optimal"}
"""The designs the tuning compares, each labelled by its criterion."""
TUNING_RULE = ("the design whose median error over random poses' median error, geometric mean over the robots and "
               "every N, is the smallest on the tuning seeds")
"""How the study's design was chosen (fixed before the tuning ran)."""
NOISE_SLOT = {D_OPTIMAL: 0, O1: 0, I_OPTIMAL: 500, O3: 700}
"""The noise of the readings of a design of criterion ``c`` at ``N`` poses comes from seed
``STUDY_SEED·1000 + s·1000 + 2N + NOISE_SLOT[c]`` (the random poses': ``+ 1``), so that a D-optimal design's noise
is the one it had before the I criterion joined the study."""


def study_scenario(name: str) -> Scenario:
    """The scenario of a study robot's name (:data:`STUDY_ROBOTS`, else a registered synthetic scenario)."""
    known = STUDY_ROBOTS.get(name, name)
    scenario = known if isinstance(known, Scenario) else lookup(known)
    if not scenario.is_synthetic or scenario.model not in (CABLE, "position"):
        raise ValueError(f"--study-robots {name}: the study simulates its robots; give one of "
                         f"{', '.join(STUDY_ROBOTS)} or a synthetic cable or tracker scenario")
    return scenario


def study_rows(name: str, seed: int, poses=STUDY_POSES, candidates: int = STUDY_CANDIDATES,
               held_out: int = HELD_OUT_POSES, box_scale: float = 1.0, labels=None) -> list[dict]:
    """The study's rows of one robot and seed (module docstring): one per ``N`` and selection; ``labels``: the
    designs, ``{criterion: selection label}`` (default :data:`STUDY_LABELS`), each beside the random poses."""
    labels = STUDY_LABELS if labels is None else labels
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
    jac, ident = base_design_matrix(model, x0)  # (C, m, p)
    m, p = jac.shape[1:]
    usable = [n for n in poses if n * m >= p and n <= candidates]
    if not usable:
        return []
    reference = workspace_reference(model, x0, ident.base)  # the candidates' own workspace, gauge-free
    needed = [*labels, *([D_OPTIMAL] if I_OPTIMAL in labels and D_OPTIMAL not in labels else [])]  # I: from D too
    prefixes = {c: greedy(jac, max(usable), c, reference) for c in needed}  # the greedy design of N: its first N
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
        chosen = {c: exchange(jac, prefixes[c][:n], c, reference=reference)[0] for c in needed if c != I_OPTIMAL}
        if I_OPTIMAL in labels:  # as planning.plan: from the I-greedy and from the D-optimal design, the better
            chosen[I_OPTIMAL] = i_exchange(jac, (prefixes[I_OPTIMAL][:n], chosen[D_OPTIMAL]), reference)[0]
        designs = [(label, chosen[c], NOISE_SLOT[c]) for c, label in labels.items()]
        for selection, indices, slot in (*designs, (RANDOM, order[:n], 1)):
            noise_seed = STUDY_SEED * 1000 + seed * 1000 + n * 2 + slot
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
              box_scale: float = 1.0, first_seed: int = 0, labels=None) -> pd.DataFrame:
    """study.csv's rows for ``robots`` × seeds ``first_seed..first_seed+seeds-1`` (the tuning set:
    :data:`TUNING_FIRST_SEED`) and the designs ``labels`` (:func:`study_rows`); ``progress(robot, seed)`` after each,
    if given."""
    if seeds < 1:
        raise ValueError(f"--study-seeds must be at least 1, got {seeds}")
    if not (math.isfinite(box_scale) and box_scale > 0):
        raise ValueError(f"--box-scale must be a positive finite number, got {box_scale}")
    rows = []
    for name in robots:
        study_scenario(name)  # refuse an unknown robot before any work
    for name in robots:
        for seed in range(first_seed, first_seed + seeds):
            rows += study_rows(name, seed, poses, candidates, held_out, box_scale, labels)
            if progress is not None:
                progress(name, seed - first_seed)
    return pd.DataFrame(rows, columns=["robot", "seed", "N", "selection", "error_mm", "status", "on_bound"])


def write_study(frame: pd.DataFrame, folder: Path, settings: dict, tuning: bool = False) -> list[Path]:
    """study.csv, then, read back from it, the figure (study.png, .svg) and study.json (the settings, the wall
    time, the summary at every N and, for a tuning run, the rule's choice), into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    csv = folder / "study.csv"
    write_atomically(csv, frame.to_csv(index=False, float_format="%.6g").encode())
    stored = pd.read_csv(csv)  # the figure and the summary from the file, as anyone would recompute them
    written = [csv, *save(figure_plan_study(stored), folder / "study")]
    summary = study_summary(stored)
    doc = {**settings, "summary": summary, **({"tuning": tuning_choice(summary)} if tuning else {})}
    write_atomically(folder / "study.json", (json.dumps(doc, indent=2) + "\n").encode())
    return [*written, folder / "study.json"]


def tuning_choice(summary: dict) -> dict:
    """The tuning rule (module docstring) applied to a tuning run's ``summary`` (:func:`study_summary`): per design,
    the geometric mean of its ratio over random across every robot and ``N``, and the design with the smallest."""
    means = {}
    for criterion, label in TUNING_LABELS.items():
        ratios = [at[f"{label}_ratio"] for by_n in summary.values() for at in by_n.values()
                  if math.isfinite(at.get(f"{label}_ratio", math.nan))]
        means[criterion] = math.exp(sum(math.log(r) for r in ratios) / len(ratios)) if ratios else math.nan
    finite = {c: v for c, v in means.items() if math.isfinite(v)}
    return {"rule": TUNING_RULE, "geometric_mean_ratio": means,
            "chosen": min(finite, key=finite.__getitem__) if finite else None}


def study(folder: Path, robots=tuple(STUDY_ROBOTS), seeds: int = STUDY_SEEDS, poses=STUDY_POSES,
          candidates: int = STUDY_CANDIDATES, progress=None, box_scale: float = 1.0, tuning: bool = False
          ) -> tuple[pd.DataFrame, list[Path], float]:
    """:func:`run_study`, timed, then :func:`write_study`: the rows, the files and the wall time (s). With
    ``tuning``, the tuning run instead: seeds from :data:`TUNING_FIRST_SEED`, the designs of :data:`TUNING_LABELS`,
    and the rule's choice (:func:`tuning_choice`) in study.json."""
    first, labels = (TUNING_FIRST_SEED, TUNING_LABELS) if tuning else (0, STUDY_LABELS)
    started = time.perf_counter()
    frame = run_study(robots, seeds, poses, candidates, HELD_OUT_POSES, progress, box_scale, first, labels)
    seconds = time.perf_counter() - started
    settings = {"robots": list(robots), "seeds": seeds, "first_seed": first, "poses": list(poses),
                "candidates": candidates, "held_out_poses": HELD_OUT_POSES,
                "designs": {label: f"{CRITERIA[c]}; greedy then Fedorov-style exchange, base parameters at the "
                                   f"nominal (kinematics.planning)" for c, label in labels.items()},
                "reference": "I criterion: the candidates' tool-position information, rigid motions projected out "
                             "(kinematics.planning.workspace_reference)",
                "calibration": "lm on the base parameters of each training set, relative stop rule",
                "box_scale": box_scale,
                "error": "gauge-free position error (RMS after rigid alignment) over the held-out poses, mm",
                "wall_seconds": round(seconds, 1), "threads": torch.get_num_threads()}
    files = write_study(frame, folder, settings, tuning)
    return frame, files, seconds
