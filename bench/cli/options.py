"""What the commands share: the options of the data, the protocol, the stop rules, the jobs and the limits, the
run folder session and the run of the methods into it."""

from __future__ import annotations

import argparse
import importlib
import math
import os
import shlex
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

from bench.cli.device_flags import CPU, checked_device, jobs_on
from bench.cli.flag_values import add_loss_arguments, column_map, tool_point
from bench.cli.progress import progress_bar
from bench.cli.robot_flags import add_parameterisation_arguments, assumed_robot, parameterised
from optimizers.stop import (
    BUDGET,
    BUDGET_EVALS,
    BUDGET_SECONDS,
    EVALS_BUDGET,
    SECONDS_BUDGET,
    WEIGHTED_BUDGET,
    StopRule,
    default_rules,
)

DEFAULT_RESULTS = Path("results") / "runs"
INTERRUPTED = 130  # the exit code of a run stopped by SIGINT/SIGTERM (128 + SIGINT)
STOP_CAPS = {rule.rule: rule.max_iter for rule in default_rules()}
"""The stop rules and their default iteration caps (:mod:`optimizers.stop` imports no torch, so ``--help`` does not
either)."""

if TYPE_CHECKING:
    from bench.data.datasets import Dataset
    from bench.experiment.protocol import Protocol


def method_list(spec: str) -> list[str]:
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from optimizers import parse_methods

    return parse_methods(spec)


def add_data_source(parser: argparse.ArgumentParser, suite: bool = False) -> None:
    """``--scenario``, ``--data``, ``--sheet``, ``--robot`` and the flags of :func:`add_data_arguments` (read by
    :func:`load_data`); ``suite``: ``--scenario`` also takes a comma list or ``all`` (``calbench table``)."""
    parser.add_argument("--scenario", default=None,
                        help="a registered benchmark problem ('calbench scenarios' lists them): its robot, model, data "
                             "and protocol defaults" + (", or a comma list or 'all' to run the suite and rank the "
                                                        "methods across scenarios" if suite else "")
                             + " (instead of --data/--robot)")
    parser.add_argument("--data", default="synthetic",
                        help="'synthetic' (the embedded default, with a known truth) or a RobotCali .xlsx/.csv path")
    parser.add_argument("--sheet", default=None, help="read only this sheet of an .xlsx file (default: all non-empty)")
    parser.add_argument("--robot", default="irb120",
                        help="'irb120', 'ur5', 'arm7', a DH table TOML file or a URDF file (.urdf) (default: "
                             "irb120: give the robot your data were measured on)")
    parser.add_argument("--base-link", default=None,
                        help="URDF robots: the link the chain starts at (default: the tree's root)")
    parser.add_argument("--tool-link", default=None,
                        help="URDF robots: the link the chain ends at, where the measured point sits (default: the "
                             "leaf below the base, when there is one)")
    parser.add_argument("--tool", default=None,
                        help="tracker data (--model position or pose): the measured point in the flange frame, "
                             "'x,y,z' mm, the start of the tool parameters, which move within ±200 mm of it "
                             "(default: pre-fitted with the tracker's frame on the nominal arm)")
    add_parameterisation_arguments(parser)
    add_data_arguments(parser)


def add_protocol(parser: argparse.ArgumentParser, suite: bool = False, repeats: int = 0) -> None:
    """The data source and the protocol's options; ``repeats``: the default of ``--repeats`` (0: no such option)."""
    add_data_source(parser, suite)
    if repeats:
        parser.add_argument("--repeats", type=int, default=repeats,
                            help="generator seeds per case for every method that draws random numbers (the "
                                 "'stochastic' ones; the others run once), a 'repeat' column in the records; the "
                                 "paper's tables and tests read repeat 0, the verdicts of report.md each case's "
                                 f"median over the repeats (default: {repeats})")
    parser.add_argument("--cases", type=int, default=None, help="number of random cases (default: 10, or the "
                                                                  "scenario's)")
    parser.add_argument("--case-size", type=int, default=None, help="samples per case (default: 120, or the "
                                                                      "scenario's)")
    parser.add_argument("--train-fraction", type=float, default=None,
                        help="training share of a case (default: 0.8, or the scenario's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the case draws and the methods (default: 0)")
    parser.add_argument("--method-seed", type=int, default=None,
                        help="seed of the methods' generators alone, the cases staying those of --seed (default: "
                             "--seed's)")
    parser.add_argument("--split", choices=("random", "sessions"), default="random",
                        help="how a case's rows are drawn: 'random' (the paper's) or 'sessions' (whole measurement "
                             "sessions held out for validation: accuracy in a session the fit has not seen; the "
                             "sessions from a session/group column or detected) (default: random)")
    parser.add_argument("--box-scale", type=float, default=1.0,
                        help="scale the default box (±5 mm, ±8°, the port ±5 mm, a tracker's frame and tool ±200 mm, "
                             "±180°, around the start) by this factor: "
                             "where the fit ends on the box, 10 shows what the arm's optimum is (default: 1, the "
                             "paper's box)")
    add_loss_arguments(parser)
    add_stop_arguments(parser)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default: 1; the tensors of one case are small, so more "
                             "threads mostly add contention)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: results/runs/<data>-<time>)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no estimate")


def add_stop_arguments(parser: argparse.ArgumentParser, default: str = "paper") -> None:
    parser.add_argument("--stop", choices=tuple(STOP_CAPS), default=default,
                        help=f"stop rule, the same for every method (default: {default}): 'paper' (the objective "
                             "falls by less than --tol mm² between iterations, or --max-iter), 'relative' (falls by "
                             "less than --rtol of itself over --window iterations), 'budget' (--budget evaluations "
                             "per method and case, a Jacobian row counting its columns' worth: fair to the "
                             "derivative-free methods), 'budget-evals' (--budget-evals residual or Jacobian rows, "
                             "each counting one) or 'budget-seconds' (--budget-seconds of CPU time; not "
                             "reproducible bit for bit)")
    parser.add_argument("--tol", type=float, default=1e-3, help="paper rule: absolute fall, mm² (default: 1e-3)")
    parser.add_argument("--max-iter", type=int, default=None,
                        help="iteration cap (cascades split it; default: 60 for the paper rule, 400 for the "
                             "relative rule, 100000 for the budget rule)")
    parser.add_argument("--patience", type=int, default=1,
                        help="paper rule: iterations over which the fall is measured (default: 1, the paper's)")
    parser.add_argument("--rtol", type=float, default=1e-4,
                        help="relative rule: relative fall over the window (default: 1e-4)")
    parser.add_argument("--window", type=int, default=5, help="relative rule: iterations (default: 5)")
    parser.add_argument("--budget", type=int, default=WEIGHTED_BUDGET,
                        help="budget rule: evaluations per method and case, a residual row counting one and a "
                             f"Jacobian row its p columns (default: {WEIGHTED_BUDGET})")
    parser.add_argument("--budget-evals", type=int, default=EVALS_BUDGET,
                        help="budget-evals rule: residual and Jacobian rows per method and case, each counting one "
                             f"(default: {EVALS_BUDGET})")
    parser.add_argument("--budget-seconds", type=float, default=SECONDS_BUDGET,
                        help=f"budget-seconds rule: CPU seconds per method and case (default: {SECONDS_BUDGET:g})")


def stop_rule(args: argparse.Namespace, rule: str | None = None):
    """The :class:`optimizers.StopRule` of the flags (``rule`` overrides ``--stop``; the
    iteration cap is the rule's default unless ``--max-iter`` is given)."""
    rule = rule or args.stop
    cap = STOP_CAPS[rule] if args.max_iter is None else args.max_iter
    if rule == "paper":
        return StopRule(tol=args.tol, max_iter=cap, patience=args.patience)
    if rule == "relative":
        return StopRule.relative(rtol=args.rtol, window=args.window, max_iter=cap)
    budget = {BUDGET: args.budget, BUDGET_EVALS: args.budget_evals, BUDGET_SECONDS: args.budget_seconds}[rule]
    return StopRule.fixed_budget(budget=budget, max_iter=cap, rule=rule)


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of :class:`bench.data.files.DataOptions` (here, so that ``--help`` imports no torch)."""
    parser.add_argument("--angle-unit", choices=("deg", "rad"), default="deg",
                        help="unit of the joint angles q1..qn in the data file (default: deg, as RobotCali); "
                             "a file whose angles look like radians is refused unless this says rad")
    parser.add_argument("--length-unit", choices=("mm", "m"), default="mm",
                        help="unit of L and x, y, z in the data file (default: mm, as RobotCali; m is converted); "
                             "a file whose lengths look like metres is refused unless this says m")
    parser.add_argument("--truth", type=Path, default=None,
                        help="a truth file (TOML or JSON: the true DH table a, d, alpha, theta_offset and port = "
                             "[x, y, z] mm) beside a data file, to score the calibration against it (README)")
    parser.add_argument("--columns", default="",
                        help="the data file's column names for the format's: 'shoulder_pan_joint=q1,...,dist=L' or "
                             "a TOML file with a [columns] table of the same pairs (default: the file's header says "
                             "q1..qn, L, x, y, z)")
    parser.add_argument("--orientation", choices=("quat", "rotvec", "rpy", "matrix"), default="quat",
                        help="form of a tracker file's orientation columns: quat (qw, qx, qy, qz), rotvec (rx, ry, "
                             "rz: axis times angle), rpy (roll, pitch, yaw: fixed axes x, y, z, as ROS) or matrix "
                             "(r11..r33 by rows); angles in --angle-unit (default: quat)")
    parser.add_argument("--allow-duplicates", action="store_true",
                        help="accept a data file in which many rows repeat an earlier row exactly (same q and L), "
                             "e.g. genuine repeated measurements (default: refuse it, since a case would put "
                             "copies in training and validation)")
    parser.add_argument("--allow-misfit", action="store_true",
                        help="accept a data file in which more than a tenth of the rows disagree with the nominal "
                             "model by over 50 mm (default: refuse it, naming the rows: another unit, joint order "
                             "or robot is likelier than so large an error)")


def data_options(args: argparse.Namespace):
    """The :class:`bench.data.files.DataOptions` of the flags :func:`add_data_arguments` added."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.data.files import DataOptions

    return DataOptions(angle_unit=args.angle_unit, length_unit=args.length_unit,
                       allow_duplicates=args.allow_duplicates, allow_misfit=args.allow_misfit,
                       columns=column_map(getattr(args, "columns", "")),
                       orientation=getattr(args, "orientation", "quat"))


def scenario_of(args: argparse.Namespace):
    """The :class:`bench.data.scenarios.Scenario` of ``--scenario`` (``None`` for an ad-hoc --data/--robot run), with
    the protocol flags and ``--model`` left unset filled from it (or from the defaults)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.data.scenarios import lookup

    name = getattr(args, "scenario", None)
    scenario = None
    if name is not None:
        if "," in name or name.strip() == "all":
            raise ValueError(f"--scenario {name!r}: this command takes one scenario (a list or 'all' is for "
                             f"'calbench table')")
        flags = (("--data", args.data, "synthetic"), ("--robot", args.robot, "irb120"), ("--sheet", args.sheet, None),
                 ("--base-link", getattr(args, "base_link", None), None),
                 ("--tool-link", getattr(args, "tool_link", None), None),
                 ("--truth", args.truth, None), ("--angle-unit", args.angle_unit, "deg"),
                 ("--length-unit", args.length_unit, "mm"), ("--allow-duplicates", args.allow_duplicates, False),
                 ("--allow-misfit", args.allow_misfit, False),
                 ("--parameterisation", getattr(args, "parameterisation", "dh"), "dh"),
                 ("--base-frame", getattr(args, "base_frame", False), False))
        given = [flag for flag, value, default in flags if value != default]
        if given:
            raise ValueError(f"--scenario names the data, how they are read and the robot; drop {', '.join(given)} "
                             f"(or drop --scenario for an ad-hoc run)")
        scenario = lookup(name.strip())
    for flag, default in (("cases", 10), ("case_size", 120), ("train_fraction", 0.8), ("model", "cable")):
        if hasattr(args, flag) and getattr(args, flag) is None:
            setattr(args, flag, getattr(scenario, flag) if scenario is not None else default)
    return scenario


def load_data(args: argparse.Namespace) -> Dataset:
    """The data set of ``--scenario``, or of ``--data`` with ``--robot``, ``--sheet`` and the unit flags;
    warnings printed once."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.data.datasets import load_dataset
    from kinematics import robot_from_spec
    from kinematics.chain import with_frames

    scenario = scenario_of(args)
    if scenario is not None:
        dataset = scenario.dataset(seed=args.seed)
        for note in dataset.warnings:
            print(f"warning: {note}", file=sys.stderr)
        return dataset
    robot = parameterised(robot_from_spec(args.robot, getattr(args, "base_link", None),
                                          getattr(args, "tool_link", None)), args)
    tool = tool_point(getattr(args, "tool", None))
    if getattr(args, "model", None) in ("position", "pose"):
        robot = with_frames(robot, tool or (0.0, 0.0, 0.0))  # the tracker's frame and the reflector identified
    elif tool is not None:
        raise ValueError("--tool gives a tracker's measured point: it needs --model position or pose")
    dataset = load_dataset(args.data, robot=robot, sheet=args.sheet, seed=args.seed,
                           options=data_options(args), truth=args.truth)
    for note in (*dataset.warnings, *assumed_robot(args, dataset.name, dataset.robot.name)):
        print(f"warning: {note}", file=sys.stderr)
    return dataset


def check_threads(args: argparse.Namespace) -> None:
    jobs = getattr(args, "jobs", 1)
    if args.threads < 1 or (jobs != AUTO_JOBS and jobs < 1):
        raise ValueError(f"--threads and --jobs must be at least 1, got {args.threads} and {jobs}")


AUTO_JOBS = "auto"


def jobs_option(text: str) -> int | str:
    """``--jobs``: a count, or :data:`AUTO_JOBS` (resolved by :func:`resolved_jobs`)."""
    if text.strip().lower() == AUTO_JOBS:
        return AUTO_JOBS
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of worker processes or 'auto', got {text!r}") from None


def resolved_jobs(jobs: int | str, threads: int) -> int:
    """The worker processes of ``--jobs``: a count as given; ``auto``, the cores this process may run on divided by
    ``--threads`` where the workers are forked from this process (:func:`bench.experiment.processes.forks_here`:
    they start
    in milliseconds), else 1 (a worker of the fork server
    imports the harness itself, 2–3 s, which a short run does not win back). Asked after the data are loaded, when
    this process runs what it will run when it forks."""
    if jobs != AUTO_JOBS:
        return int(jobs)
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.processes import forks_here

    if not forks_here():
        return 1
    return max(1, len(os.sched_getaffinity(0)) // threads)  # Linux has sched_getaffinity


def add_jobs(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--jobs", type=jobs_option, default=AUTO_JOBS,
                        help="worker processes, one case and stop rule each at a time: a number, or 'auto' "
                             "(default): the cores divided by --threads on Linux, where the workers are forked from "
                             "calbench, else 1. The records are the same for any number; the seconds of Table 6 "
                             "come out higher when the jobs share the cores (about 17 %% with two on two cores "
                             "here): --jobs 1 measures each cell alone")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run into --out: only the missing method × case cells run")
    parser.add_argument("--force", action="store_true",
                        help="replace the run already in --out (it stays intact until the new one is complete)")
    parser.add_argument("--force-foreign", action="store_true",
                        help="--force, and remove as well the files in --out or its interrupted run that calbench did "
                             "not write (--force alone refuses and names them)")
    add_limit_arguments(parser, "one method may take on one case before it is recorded as 'timeout'",
                         "one method may allocate on one case before it is recorded as failed", " shared by the jobs")


def add_limit_arguments(parser: argparse.ArgumentParser, time_use: str, memory_use: str, shared: str = "") -> None:
    """``--timeout`` and ``--memory-limit`` (read by :func:`cell_limits`), described for the command."""
    parser.add_argument("--timeout", type=float, default=600.0,
                        help=f"seconds {time_use} (default: 600; 0: no limit)")
    parser.add_argument("--memory-limit", default="auto",
                        help=f"GiB {memory_use} (default: auto, 80%% of the available memory{shared}; 0: no limit)")


def positive_mm(text: str) -> float:
    """An argparse type: a positive, finite length in mm."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive length in mm, got {text}")
    return value


def add_report_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reference", default="amlm-bipso",
                        help="the method Table 7 tests against every other (default: amlm-bipso)")
    parser.add_argument("--table5-method", default=None,
                        help="the method whose calibrated DH table is Table 5 (default: the best by mean RMSE)")
    parser.add_argument("--margin", type=positive_mm, default=None, metavar="MM",
                        help="the practical margin of the verdicts in report.md, mm: a smaller difference between "
                             "two methods counts as none (default: the larger of 0.010 mm and 5%% of the data's "
                             "noise floor; bench.reporting.verdicts)")


@dataclass(frozen=True)
class Session:
    """What every command that runs cases shares: the data, the protocol, the folder, the start."""

    dataset: Dataset
    protocol: Protocol
    out: Path
    started: float
    sheet: str | None  # the --sheet the data were read from (None: every non-empty sheet)

    def fingerprint(self) -> dict:
        """What makes two runs the same experiment: data (as read: units, duplicates, sheet), robot,
        protocol (a resumed run must match)."""
        data = self.dataset.describe()
        robot = self.dataset.robot
        return {"data": {**{k: data.get(k) for k in ("name", "sha256", "rows", "noise_mm", "options", "truth")},
                         "sheet": self.sheet},
                "robot": robot.describe(),
                "protocol": self.protocol.describe()}

    def env(self, argv: list[str], **extra) -> dict:
        # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
        from bench.reporting.tables import nominal_kinematics
        from bench.storage.environment import environment

        robot, stop, protocol = self.dataset.robot, self.protocol.stop, self.protocol
        return {
            **environment(argv), "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "seconds": time.perf_counter() - self.started, "seed": protocol.seed, "cases": protocol.cases,
            "data": self.dataset.describe(), "robot": robot.name,
            **nominal_kinematics(robot),
            "stop": stop.describe(), "rankings": [rule.describe() for rule in protocol.rankings],
            "params": protocol.params.describe(), "model": protocol.model,
            "split": {"case_size": protocol.case_size, "train": protocol.n_train,
                      "validation": protocol.case_size - protocol.n_train, "rows": protocol.split},
            **({"method_seed": protocol.method_seed} if protocol.method_seed is not None else {}),
            **({"box_scale": protocol.box_scale} if protocol.box_scale != 1.0 else {}),
            **({} if protocol.robust.is_linear else protocol.robust.describe()),
            **extra,
        }


def session_of(args: argparse.Namespace, folder_prefix: str = "") -> Session:
    """The data, protocol and output folder of a command."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    import torch

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.case_models import case_models
    from bench.experiment.parameters import BASE
    from bench.experiment.protocol import Protocol

    check_threads(args)
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    scenario = scenario_of(args)
    rankings = getattr(args, "rankings", "")
    others = [r.strip() for r in rankings.split(",") if r.strip() and r.strip() != args.stop]
    unknown = sorted(set(others) - set(STOP_CAPS))
    if unknown:
        raise ValueError(f"--rankings takes stop rules out of {', '.join(STOP_CAPS)}; got {', '.join(unknown)}")
    protocol = Protocol(cases=args.cases, case_size=args.case_size, train_fraction=args.train_fraction,
                        seed=args.seed, stop=stop_rule(args), rankings=tuple(stop_rule(args, r) for r in others),
                        params=parameter_selection(args),
                        model=getattr(args, "model", None) or (scenario.model if scenario is not None else "cable"),
                        repeats=getattr(args, "repeats", 1), split=getattr(args, "split", "random"),
                        method_seed=getattr(args, "method_seed", None), box_scale=getattr(args, "box_scale", 1.0),
                        box_study=getattr(args, "box_study", False), loss=getattr(args, "loss", "linear"),
                        loss_scale=getattr(args, "loss_scale", 1.0),
                        device=checked_device(getattr(args, "device", CPU)))
    dataset = load_data(args)
    everything = torch.arange(len(dataset))
    model = case_models(dataset, everything, everything[:1], protocol.model)[0]  # the model on every row
    layout = model.layout
    protocol.params.check(layout.names)
    per_row = max(1, model.residuals(torch.zeros(1, layout.size, dtype=torch.float64)).shape[-1] // len(dataset))
    free = sum(protocol.params.user_free(layout.names))  # --params base: the data decide how many, at most their rank
    protocol.check(len(dataset), parameters=None if protocol.params.params == BASE else free,
                   residuals_per_row=per_row)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = args.out or DEFAULT_RESULTS / f"{folder_prefix}{dataset.name}-{stamp}"
    return Session(dataset, protocol, Path(out), started, scenario.sheet if scenario is not None else args.sheet)


def add_selection_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of :class:`bench.experiment.parameters.ParameterSelection`."""
    parser.add_argument("--params", choices=("all", "base"), default="all",
                        help="which parameters the methods estimate: 'all' (default) or 'base', the identifiable "
                             "set of each case (QR with column pivoting of its training Jacobian; the others held "
                             "at their start values; see 'calbench identify')")
    parser.add_argument("--fix", default="", help="parameters held at their start values, comma list "
                                                  "(e.g. dalpha6,dtheta6)")
    parser.add_argument("--free", default="", help="estimate only these parameters, comma list (the rest fixed)")


def add_model_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None,
                        help="the measurement model: 'cable' (default, paper eq. 1, or the scenario's) or "
                             "'cable+<extension>[+...]' "
                             "with extensions tool, group (an encoder zero per session), drift, scale, compliance; "
                             "'calbench diagnose' says which the data need; 'position', a laser tracker's x, y, z "
                             "(a file with x, y, z and no L); or 'pose', those and the tool's orientation (columns "
                             "qw, qx, qy, qz). With --robot the tracker's frame and the reflector, nominally at the "
                             "flange, are identified with the geometry")


def parameter_selection(args: argparse.Namespace):
    """The :class:`bench.experiment.parameters.ParameterSelection` of ``--params``, ``--fix``, ``--free`` (all
    parameters for a command without them)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.parameters import ParameterSelection

    return ParameterSelection.parse(getattr(args, "params", "all"), getattr(args, "fix", ""),
                                    getattr(args, "free", ""))


def cell_limits(args: argparse.Namespace, jobs: int = 1):
    """The per-cell limits of ``--timeout`` and ``--memory-limit`` (``auto``: 80 % of the memory
    available now, shared by the ``jobs`` worker processes)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from optimizers.run import CellLimits

    timeout = None if args.timeout == 0 else args.timeout
    if args.memory_limit == "auto":
        available = available_memory()
        memory = None if available is None else int(0.8 * available / max(1, jobs))
    else:
        try:
            gib = float(args.memory_limit)
        except ValueError:
            raise ValueError(f"--memory-limit takes a number of GiB or 'auto', got {args.memory_limit!r}") from None
        if not math.isfinite(gib) or gib < 0:
            raise ValueError(f"--memory-limit must be a finite number of GiB ≥ 0, got {args.memory_limit!r}")
        memory = None if gib == 0 else int(gib * 2**30)
    return CellLimits(timeout=timeout, memory_bytes=memory)


def available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def resume_command(args: argparse.Namespace, out: Path) -> str:

    argv = list(args.argv)
    if args.out is None:
        argv += ["--out", str(out)]
    if "--resume" not in argv:
        argv.append("--resume")
    return shlex.join(["calbench", *argv])


def run_methods(args: argparse.Namespace, methods: list[str], derive=None, on_plan=None,
         imports: Callable[[], tuple[str, ...]] | None = None, on_raw=None) -> Path | None:
    """Runs ``methods`` on the protocol's cases into the run folder; ``derive(folder)`` writes the
    derived files before the folder is swapped into place; ``on_plan(cells)`` hears the number of method ×
    case cells to run before they start. ``None`` when interrupted."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.cli.estimates import announce_table
    from bench.experiment.harness import run_experiment
    from bench.experiment.protocol import repeats_of
    from bench.storage.run_folder import Plan, RunFolder
    from optimizers.interrupt import RunInterrupted, stop_on_signals

    session = session_of(args)
    jobs = jobs_on(session.protocol.device, resolved_jobs(args.jobs, args.threads))
    limits = cell_limits(args, jobs)
    protocol = session.protocol
    plan = Plan(tuple(methods), tuple(range(protocol.cases)), session.fingerprint(),
                tuple(rule.rule for rule in protocol.stops), protocol.repeats,
                tuple(method for method in methods if repeats_of(method, protocol) > 1))
    with RunFolder(session.out) as folder:
        folder.open(plan, force=args.force, resume=args.resume, force_foreign=getattr(args, "force_foreign", False))
        if folder.already_complete:
            print(f"{session.out} holds this run complete already; nothing to resume", file=sys.stderr)
            return session.out
        done_before = sum(folder.store.done(*cell) for cell in plan.cells if cell[1] != "before")
        for path in folder.discarded:
            print(f"warning: {path} did not read back (left by a crash of the machine?); its cell is computed "
                  f"again", file=sys.stderr)
        if folder.resumed_cells:
            print(f"resuming: {folder.resumed_cells} of {len(plan.cells)} cells are done", file=sys.stderr)
        total = sum(1 for cell in plan.cells if cell[1] != "before")  # repeats included
        if on_plan is not None:
            on_plan(total - done_before)
        announce_table(args, session, plan, [cell for cell in plan.cells if not folder.store.done(*cell)], jobs, limits)
        bar, step = progress_bar(args, total, session.dataset.name, done_before)
        try:
            with stop_on_signals():
                computed = run_experiment(session.dataset, methods, session.protocol, on_step=step,
                                          jobs=jobs, limits=limits, sink=folder.store,
                                          on_started=importer(imports) if imports is not None and jobs > 1 else None)
        except RunInterrupted as signal_name:
            bar.close()
            kept = folder.store.count(plan)
            print(f"calbench: interrupted ({signal_name}); {kept} of {len(plan.cells)} cells are kept in "
                  f"{folder.staging}; continue with:\n  {resume_command(args, session.out)}", file=sys.stderr)
            return None
        bar.close()
        margin = {"margin_mm": args.margin} if getattr(args, "margin", None) is not None else {}
        env = session.env(args.argv, methods=methods, jobs=jobs, resumed_cells=folder.resumed_cells,
                          limits={"timeout_s": limits.timeout, "memory_bytes": limits.memory_bytes}, **margin)
        return folder.commit(plan, env, derive, on_raw, computed)


def importer(modules: Callable[[], tuple[str, ...]]) -> Callable[[], None]:
    """An ``on_started`` of :func:`bench.experiment.harness.run_experiment` that imports ``modules()`` (asked then)
    in a daemon
    thread, while the worker processes compute the cells and this process waits for them: what it needs afterwards
    (the report's modules, 0.5 s, when no figure worker writes the report) is then imported off the end of the run.
    With one job the cells run here, and it would take their time instead."""

    def start() -> None:
        names = modules()
        if names:
            threading.Thread(target=lambda: [importlib.import_module(name) for name in names], daemon=True,
                             name="calbench-imports").start()

    return start


def parameterisation_list(text: str) -> list[str]:
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.performance.throughput import PARAMETERISATIONS

    values = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [v for v in values if v not in PARAMETERISATIONS]
    if not values or unknown:
        raise argparse.ArgumentTypeError(f"expected a comma list out of {', '.join(PARAMETERISATIONS)}, got {text!r}")
    return values


def int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values
