"""``calbench plan``: which poses to measure (an optimal design over candidate poses), and ``--study``, planned
against random poses on the simulator."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from bench.cli.options import add_data_source, add_model_argument, check_threads, load_data, scenario_of

DEFAULT_CANDIDATES = 2000
DEFAULT_OUT = Path("results") / "plan" / "poses.csv"
DEFAULT_STUDY = Path("results") / "plan"
DEFAULT_TUNING = DEFAULT_STUDY / "tuning"


def cmd_plan(args: argparse.Namespace) -> int:

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    import torch

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.tasks.plan import plan_poses, write_plan

    check_threads(args)
    torch.set_num_threads(args.threads)
    if args.study is not None and args.tuning is not None:
        raise ValueError("--study and --tuning: give one (--tuning is the study on its own, disjoint seeds)")
    if args.study is not None or args.tuning is not None:
        return _study(args)
    candidates = _candidates(args)
    plan = plan_poses(candidates, args.poses, args.criterion.strip().lower(), args.selection.strip().lower(),
                      args.seed)
    csv, companion = write_plan(plan, args.out)
    print(plan.text())
    print(f"written: {csv} ({args.poses} poses, q1..q{candidates.robot.n_joints} in degrees, 'candidate' their "
          f"index in the candidate set) and {companion} (the criteria of the plan and of a random plan)")
    return 0


def _candidates(args: argparse.Namespace):
    """The candidate set of the flags: a scenario's, a data file's rows, or random poses within the limits."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.cli.flag_values import three_numbers, tool_point
    from bench.cli.robot_flags import parameterised
    from bench.tasks.plan import (
        DEFAULT_PORT_MM,
        candidate_ranges,
        file_candidates,
        random_candidates,
        scenario_candidates,
    )
    from kinematics import robot_from_spec
    from kinematics.chain import with_frames

    scenario = scenario_of(args)  # fills --model from the scenario (or 'cable')
    count = DEFAULT_CANDIDATES if args.candidates is None else args.candidates
    from_file = (scenario is None and args.data != "synthetic") or (scenario is not None and not scenario.is_synthetic)
    if from_file:
        given = [flag for flag, value in (("--candidates", args.candidates), ("--limits", args.limits),
                                          ("--port", args.port)) if value is not None]
        if given:
            raise ValueError(f"{', '.join(given)}: the candidates are the data file's rows, its port fitted to its "
                             f"readings; drop {' and '.join(given)} (or plan over random poses without --data)")
        return file_candidates(load_data(args), args.model)
    if scenario is not None:
        if args.port is not None:
            raise ValueError(f"--port: scenario {scenario.name!r} has its port; drop --port or --scenario")
        robot = scenario.kinematics()
        return scenario_candidates(scenario, count, args.seed, joint_limits(args.limits, robot.n_joints))
    robot = parameterised(robot_from_spec(args.robot, args.base_link, args.tool_link), args)
    tool = tool_point(args.tool)
    if args.model in ("position", "pose"):
        robot = with_frames(robot, tool or (0.0, 0.0, 0.0))
    elif tool is not None:
        raise ValueError("--tool gives a tracker's measured point: it needs --model position")
    limits = candidate_ranges(robot, joint_limits(args.limits, robot.n_joints))
    port = DEFAULT_PORT_MM if args.port is None else three_numbers(args.port, "--port")
    return random_candidates(robot, count, limits, args.seed, args.model, port)


def joint_limits(text: str | None, joints: int) -> tuple[tuple[float, float], ...] | None:
    """``--limits``: ``L`` (±L° on every joint), ``low:high`` (every joint) or one ``low:high`` per joint, comma
    separated, degrees; ``None`` when not given."""
    if text is None:
        return None
    parts = [part.strip() for part in text.split(",") if part.strip()]
    try:
        ranges = [(-abs(float(part)), abs(float(part))) if ":" not in part else
                  (float(part.split(":")[0]), float(part.split(":")[1])) for part in parts]
    except (ValueError, IndexError):
        ranges = []
    if not ranges or any(not (math.isfinite(low) and math.isfinite(high) and low < high) for low, high in ranges) \
            or len(ranges) not in (1, joints):
        raise ValueError(f"--limits takes L (±L degrees on every joint), low:high, or {joints} low:high ranges "
                         f"(degrees, low < high; write --limits=-165:165,... for a negative start), got {text!r}")
    return tuple(ranges) * (joints if len(ranges) == 1 else 1)


def _study(args: argparse.Namespace) -> int:
    """``--study``: the planned-against-random study into the folder it names (``--tuning``: the tuning run)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.plan_figure import study_summary
    from bench.tasks.plan_study import STUDY_POSES, STUDY_ROBOTS, STUDY_SEEDS, TUNING_SEEDS, study

    robots = tuple(r.strip() for r in (args.study_robots or ",".join(STUDY_ROBOTS)).split(",") if r.strip())
    try:
        poses = tuple(int(v) for v in args.study_poses.split(",") if v.strip()) if args.study_poses else STUDY_POSES
    except ValueError:
        raise ValueError(f"--study-poses takes a comma list of integers, got {args.study_poses!r}") from None
    if not robots or not poses or min(poses) < 1:
        raise ValueError("--study-robots and --study-poses must name at least one robot and positive pose counts")
    tuning = args.tuning is not None
    seeds = args.study_seeds if args.study_seeds is not None else TUNING_SEEDS if tuning else STUDY_SEEDS
    started = time.perf_counter()

    def progress(robot: str, seed: int) -> None:
        if seed + 1 == seeds:
            print(f"{robot}: {seeds} seeds done ({time.perf_counter() - started:.0f} s)", file=sys.stderr)

    count = DEFAULT_CANDIDATES if args.candidates is None else args.candidates
    folder = args.tuning if tuning else args.study
    frame, written, seconds = study(folder, robots, seeds, poses, count, progress, args.box_scale, tuning)
    for robot, by_n in study_summary(frame).items():
        for n, at in by_n.items():
            medians = ", ".join(f"{key[:-len('_median_mm')]} {value:.4g} mm" for key, value in at.items()
                                if key.endswith("_median_mm"))
            ratios = ", ".join(f"{key} {value:.3f}" for key, value in at.items() if key.endswith("ratio"))
            print(f"{robot:14} N {n:>3}: {medians}; {ratios} (median of {at['seeds']} seeds)")
    print(f"{'tuning' if tuning else 'study'}: {seconds:.0f} s wall time; written: "
          f"{', '.join(str(path) for path in written)}")
    return 0


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    plan = sub.add_parser(
        "plan", help="which poses to measure: an optimal design over candidate poses, written for the controller",
        description="Choose --poses poses out of a candidate set (random within joint limits, a scenario's "
                    "workspace, or the rows of a data file) that maximise an observability criterion of the base "
                    "parameters at the nominal point (D-optimal log det by default, or I-optimal: the mean variance "
                    "of the gauge-free tool position over the candidates; columns scaled as 'calbench identify' "
                    "scales them), by greedy selection then Fedorov-style exchange. Writes --out, a CSV "
                    "of pose, candidate and q1..qn in degrees (add the readings, L or x, y, z, and 'calbench run "
                    "--data' reads it), and beside it a JSON with log det, O1, O3, the condition number and the I "
                    "value of the plan and of a random plan of the same size. --study compares planned and random "
                    "poses on the simulator instead.")
    add_data_source(plan)
    add_model_argument(plan)
    plan.add_argument("--poses", type=int, default=30, help="how many poses to plan (default: 30)")
    plan.add_argument("--candidates", type=int, default=None,
                      help=f"how many random candidate poses to choose from (default: {DEFAULT_CANDIDATES}; with "
                           f"--data FILE the file's rows are the candidates)")
    plan.add_argument("--criterion", default="d",
                      help="d (D-optimal: log det of the information, the default), o1 (Borm & Menq's O1, which "
                           "selects the same poses as d), o3 (the smallest singular value; slower) or i "
                           "(I-optimal: the smallest mean variance of the tool position over the candidates' "
                           "workspace, trace((J^T J)^-1 M), rigid motions projected out of M, i.e. the "
                           "gauge-free position error a calibration is judged on; the study's design)")
    plan.add_argument("--selection", default="exchange",
                      help="greedy, or exchange (greedy then Fedorov-style exchange: the default)")
    plan.add_argument("--limits", default=None,
                      help="joint limits of random candidates, degrees: L (±L on every joint), low:high, or one "
                           "low:high per joint, comma separated (write --limits=-165:165,... when it starts with "
                           "a minus); default: the robot's own limits (a URDF's <limit>, a robot file's lower and "
                           "upper) and ±170 on every joint without, or a scenario's joint ranges")
    plan.add_argument("--port", default=None,
                      help="cable model, random candidates: the cable-encoder port x,y,z in the base frame, mm "
                           "(default: RobotCali's, 242.8,-454.5,9.1; a data file's is fitted to its lengths)")
    plan.add_argument("--seed", type=int, default=0,
                      help="seed of the random candidates and of the random plan compared with (default: 0)")
    plan.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    plan.add_argument("--out", type=Path, default=DEFAULT_OUT,
                      help=f"the plan's CSV; its criteria go beside it with .json (default: {DEFAULT_OUT})")
    add_study_arguments(plan)
    plan.set_defaults(handler=cmd_plan)


def add_study_arguments(plan) -> None:
    """``--study``, ``--tuning`` and their settings, on the plan parser."""
    plan.add_argument("--study", type=Path, nargs="?", const=DEFAULT_STUDY, default=None, metavar="FOLDER",
                      help=f"instead of a plan: calibration error against the number of poses, planned "
                           f"(I-optimal) and D-optimal against random, on the simulator (IRB 120 cable and a UR5 "
                           f"with a tracker; LM on the base parameters; gauge-free error on 500 held-out poses); "
                           f"writes study.csv, study.png/.svg "
                           f"and study.json into FOLDER (default: {DEFAULT_STUDY})")
    plan.add_argument("--tuning", type=Path, nargs="?", const=DEFAULT_TUNING, default=None, metavar="FOLDER",
                      help=f"instead of a plan: the study on its tuning seeds (1000..1009, disjoint from the "
                           f"study's 0..19), D-optimal against I-optimal against random, and the rule that chose "
                           f"the study's design; writes the study's files into FOLDER (default: {DEFAULT_TUNING})")
    plan.add_argument("--study-seeds", type=int, default=None,
                      help="--study, --tuning: seeds (true robots) per robot (default: 20; --tuning: 10)")
    plan.add_argument("--study-poses", default=None,
                      help="--study, --tuning: the pose counts N, comma list (default: 10,15,20,25,30,40,60; an N "
                           "with fewer measurements than base parameters is left out)")
    plan.add_argument("--study-robots", default=None,
                      help="--study, --tuning: comma list of irb120-cable, ur5-tracker or synthetic scenarios "
                           "(default: irb120-cable,ur5-tracker)")
    plan.add_argument("--box-scale", type=float, default=1.0,
                      help="--study, --tuning: the calibrations' box, the default (±5 mm, ±8°, the port ±5 mm "
                           "around its pre-fit) scaled by this factor (default: 1, as 'calbench calibrate')")
