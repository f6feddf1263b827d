"""The ``calbench`` command (also ``python -m bench``)."""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

from optimizers.stop import StopRule

DEFAULT_RESULTS = Path("results") / "runs"
INTERRUPTED = 130  # the exit code of a run stopped by SIGINT/SIGTERM (128 + SIGINT)
STOP_CAPS = {rule.rule: rule.max_iter for rule in (StopRule(), StopRule.relative(), StopRule.fixed_budget())}
"""The stop rules and their default iteration caps (:mod:`optimizers.stop` imports no torch, so ``--help`` does not
either)."""

if TYPE_CHECKING:
    from bench.data.datasets import Dataset
    from bench.experiment.harness import Protocol


def _methods(spec: str) -> list[str]:
    from optimizers import parse_methods

    return parse_methods(spec)


def _add_data_source(parser: argparse.ArgumentParser, suite: bool = False) -> None:
    """``--scenario``, ``--data``, ``--sheet``, ``--robot`` and the flags of :func:`_add_data_arguments` (read by
    :func:`_load`); ``suite``: ``--scenario`` also takes a comma list or ``all`` (``calbench table``)."""
    parser.add_argument("--scenario", default=None,
                        help="a registered benchmark problem ('calbench scenarios' lists them): its robot, model, data "
                             "and protocol defaults" + (", or a comma list or 'all' to run the suite and rank the "
                                                        "methods across scenarios" if suite else "")
                             + " (instead of --data/--robot)")
    parser.add_argument("--data", default="synthetic",
                        help="'synthetic' (the embedded default, with a known truth) or a RobotCali .xlsx/.csv path")
    parser.add_argument("--sheet", default=None, help="read only this sheet of an .xlsx file (default: all non-empty)")
    parser.add_argument("--robot", default="irb120", help="'irb120' or a DH table TOML file (default: irb120)")
    _add_data_arguments(parser)


def _add_protocol(parser: argparse.ArgumentParser, suite: bool = False, repeats: bool = False) -> None:
    _add_data_source(parser, suite)
    if repeats:
        parser.add_argument("--repeats", type=int, default=1,
                            help="generator seeds per case for every method that draws random numbers (the "
                                 "'stochastic' ones; the others run once), a 'repeat' column in the records; the "
                                 "tables and tests read repeat 0 (default: 1)")
    parser.add_argument("--cases", type=int, default=None, help="number of random cases (default: 10, or the "
                                                                  "scenario's)")
    parser.add_argument("--case-size", type=int, default=None, help="samples per case (default: 120, or the "
                                                                      "scenario's)")
    parser.add_argument("--train-fraction", type=float, default=None,
                        help="training share of a case (default: 0.8, or the scenario's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the case draws and the methods (default: 0)")
    _add_stop_arguments(parser)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default: 1; the tensors of one case are small, so more "
                             "threads mostly add contention)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: results/runs/<data>-<time>)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_stop_arguments(parser: argparse.ArgumentParser, default: str = "paper") -> None:
    parser.add_argument("--stop", choices=tuple(STOP_CAPS), default=default,
                        help=f"stop rule, the same for every method (default: {default}): 'paper' (the objective "
                             "falls by less than --tol mm² between iterations, or --max-iter), 'relative' (falls by "
                             "less than --rtol of itself over --window iterations) or 'budget' (--budget pose "
                             "evaluations per method and case)")
    parser.add_argument("--tol", type=float, default=1e-3, help="paper rule: absolute fall, mm² (default: 1e-3)")
    parser.add_argument("--max-iter", type=int, default=None,
                        help="iteration cap (cascades split it; default: 60 for the paper rule, 400 for the "
                             "relative rule, 100000 for the budget rule)")
    parser.add_argument("--patience", type=int, default=1,
                        help="paper rule: iterations over which the fall is measured (default: 1, the paper's)")
    parser.add_argument("--rtol", type=float, default=1e-4,
                        help="relative rule: relative fall over the window (default: 1e-4)")
    parser.add_argument("--window", type=int, default=5, help="relative rule: iterations (default: 5)")
    parser.add_argument("--budget", type=int, default=50_000,
                        help="budget rule: pose evaluations (residual and Jacobian rows) per method and case "
                             "(default: 50000)")


def stop_rule(args: argparse.Namespace, rule: str | None = None):
    """The :class:`optimizers.StopRule` of the flags (``rule`` overrides ``--stop``; the
    iteration cap is the rule's default unless ``--max-iter`` is given)."""
    rule = rule or args.stop
    cap = STOP_CAPS[rule] if args.max_iter is None else args.max_iter
    if rule == "paper":
        return StopRule(tol=args.tol, max_iter=cap, patience=args.patience)
    if rule == "relative":
        return StopRule.relative(rtol=args.rtol, window=args.window, max_iter=cap)
    return StopRule.fixed_budget(budget=args.budget, max_iter=cap)


def _add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of :class:`bench.data.datasets.DataOptions` (here, so that ``--help`` imports no torch)."""
    parser.add_argument("--angle-unit", choices=("deg", "rad"), default="deg",
                        help="unit of the joint angles q1..qn in the data file (default: deg, as RobotCali); "
                             "a file whose angles look like radians is refused unless this says rad")
    parser.add_argument("--length-unit", choices=("mm", "m"), default="mm",
                        help="unit of L and x, y, z in the data file (default: mm, as RobotCali; m is converted); "
                             "a file whose lengths look like metres is refused unless this says m")
    parser.add_argument("--truth", type=Path, default=None,
                        help="a truth file (TOML or JSON: the true DH table a, d, alpha, theta_offset and port = "
                             "[x, y, z] mm) beside a data file, to score the calibration against it (README)")
    parser.add_argument("--allow-duplicates", action="store_true",
                        help="accept a data file in which many rows repeat an earlier row exactly (same q and L), "
                             "e.g. genuine repeated measurements (default: refuse it, since a case would put "
                             "copies in training and validation)")


def data_options(args: argparse.Namespace):
    """The :class:`bench.data.datasets.DataOptions` of the flags :func:`_add_data_arguments` added."""
    from bench.data.datasets import DataOptions

    return DataOptions(angle_unit=args.angle_unit, length_unit=args.length_unit,
                       allow_duplicates=args.allow_duplicates)


def _scenario(args: argparse.Namespace):
    """The :class:`bench.data.scenarios.Scenario` of ``--scenario`` (``None`` for an ad-hoc --data/--robot run), with
    the protocol flags and ``--model`` left unset filled from it (or from the defaults)."""
    from bench.data.scenarios import lookup

    name = getattr(args, "scenario", None)
    scenario = None
    if name is not None:
        if "," in name or name.strip() == "all":
            raise ValueError(f"--scenario {name!r}: this command takes one scenario (a list or 'all' is for "
                             f"'calbench table')")
        flags = (("--data", args.data, "synthetic"), ("--robot", args.robot, "irb120"), ("--sheet", args.sheet, None),
                 ("--truth", args.truth, None), ("--angle-unit", args.angle_unit, "deg"),
                 ("--length-unit", args.length_unit, "mm"), ("--allow-duplicates", args.allow_duplicates, False))
        given = [flag for flag, value, default in flags if value != default]
        if given:
            raise ValueError(f"--scenario names the data, how they are read and the robot; drop {', '.join(given)} "
                             f"(or drop --scenario for an ad-hoc run)")
        scenario = lookup(name.strip())
    for flag, default in (("cases", 10), ("case_size", 120), ("train_fraction", 0.8), ("model", "cable")):
        if hasattr(args, flag) and getattr(args, flag) is None:
            setattr(args, flag, getattr(scenario, flag) if scenario is not None else default)
    return scenario


def _load(args: argparse.Namespace) -> Dataset:
    """The data set of ``--scenario``, or of ``--data`` with ``--robot``, ``--sheet`` and the unit flags;
    warnings printed once."""
    from bench.data.datasets import load_dataset
    from kinematics import robot_from_spec
    from kinematics.chain import with_frames

    scenario = _scenario(args)
    if scenario is not None:
        dataset = scenario.dataset(seed=args.seed)
        for note in dataset.warnings:
            print(f"warning: {note}", file=sys.stderr)
        return dataset
    robot = robot_from_spec(args.robot)
    if getattr(args, "model", None) in ("position", "pose"):
        robot = with_frames(robot)  # the tracker's frame and the reflector (nominally at the flange) identified
    dataset = load_dataset(args.data, robot=robot, sheet=args.sheet, seed=args.seed,
                           options=data_options(args), truth=args.truth)
    for note in dataset.warnings:
        print(f"warning: {note}", file=sys.stderr)
    return dataset


def _check_threads(args: argparse.Namespace) -> None:
    jobs = getattr(args, "jobs", 1)
    if args.threads < 1 or (jobs != AUTO_JOBS and jobs < 1):
        raise ValueError(f"--threads and --jobs must be at least 1, got {args.threads} and {jobs}")


AUTO_JOBS = "auto"


def _jobs_option(text: str) -> int | str:
    """``--jobs``: a count, or :data:`AUTO_JOBS` (resolved by :func:`_resolved_jobs`)."""
    if text.strip().lower() == AUTO_JOBS:
        return AUTO_JOBS
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of worker processes or 'auto', got {text!r}") from None


def _resolved_jobs(jobs: int | str, threads: int) -> int:
    """The worker processes of ``--jobs``: a count as given; ``auto``, the cores this process may run on divided by
    ``--threads`` where the workers are forked from this process (:func:`bench.experiment.processes.forks_here`:
    they start
    in milliseconds), else 1 (a worker of the fork server
    imports the harness itself, 2–3 s, which a short run does not win back). Asked after the data are loaded, when
    this process runs what it will run when it forks."""
    if jobs != AUTO_JOBS:
        return int(jobs)
    from bench.experiment.processes import forks_here

    if not forks_here():
        return 1
    return max(1, len(os.sched_getaffinity(0)) // threads)  # Linux has sched_getaffinity


def _add_jobs(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--jobs", type=_jobs_option, default=AUTO_JOBS,
                        help="worker processes, one case and stop rule each at a time: a number, or 'auto' "
                             "(default): the cores divided by --threads on Linux, where the workers are forked from "
                             "calbench, else 1. The records are the same for any number; the seconds of Table 6 "
                             "come out higher when the jobs share the cores (about 17 %% with two on two cores "
                             "here): --jobs 1 measures each cell alone")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run into --out: only the missing method × case cells run")
    parser.add_argument("--force", action="store_true",
                        help="replace the run already in --out (it stays intact until the new one is complete)")
    _add_limit_arguments(parser, "one method may take on one case before it is recorded as 'timeout'",
                         "one method may allocate on one case before it is recorded as failed", " shared by the jobs")


def _add_limit_arguments(parser: argparse.ArgumentParser, time_use: str, memory_use: str, shared: str = "") -> None:
    """``--timeout`` and ``--memory-limit`` (read by :func:`_limits`), described for the command."""
    parser.add_argument("--timeout", type=float, default=600.0,
                        help=f"seconds {time_use} (default: 600; 0: no limit)")
    parser.add_argument("--memory-limit", default="auto",
                        help=f"GiB {memory_use} (default: auto, 80%% of the available memory{shared}; 0: no limit)")


def _add_report_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reference", default="amlm-bipso",
                        help="the method Table 7 tests against every other (default: amlm-bipso)")
    parser.add_argument("--table5-method", default=None,
                        help="the method whose calibrated DH table is Table 5 (default: the best by mean RMSE)")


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
                      "validation": protocol.case_size - protocol.n_train},
            **extra,
        }


def _session(args: argparse.Namespace, folder_prefix: str = "") -> Session:
    """The data, protocol and output folder of a command."""
    import torch

    from bench.experiment.case_models import case_models
    from bench.experiment.harness import Protocol

    _check_threads(args)
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    scenario = _scenario(args)
    rankings = getattr(args, "rankings", "")
    others = [r.strip() for r in rankings.split(",") if r.strip() and r.strip() != args.stop]
    unknown = sorted(set(others) - set(STOP_CAPS))
    if unknown:
        raise ValueError(f"--rankings takes stop rules out of {', '.join(STOP_CAPS)}; got {', '.join(unknown)}")
    protocol = Protocol(cases=args.cases, case_size=args.case_size, train_fraction=args.train_fraction,
                        seed=args.seed, stop=stop_rule(args), rankings=tuple(stop_rule(args, r) for r in others),
                        params=parameter_selection(args),
                        model=getattr(args, "model", None) or (scenario.model if scenario is not None else "cable"),
                        repeats=getattr(args, "repeats", 1))
    dataset = _load(args)
    everything = torch.arange(len(dataset))
    layout = case_models(dataset, everything, everything[:1], protocol.model)[0].layout  # the model on every row
    protocol.params.check(layout.names)
    protocol.check(len(dataset), parameters=layout.size)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = args.out or DEFAULT_RESULTS / f"{folder_prefix}{dataset.name}-{stamp}"
    return Session(dataset, protocol, Path(out), started, scenario.sheet if scenario is not None else args.sheet)


def _add_selection_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of :class:`bench.experiment.parameters.ParameterSelection`."""
    parser.add_argument("--params", choices=("all", "base"), default="all",
                        help="which parameters the methods estimate: 'all' (default) or 'base', the identifiable "
                             "set of each case (QR with column pivoting of its training Jacobian; the others held "
                             "at their start values; see 'calbench identify')")
    parser.add_argument("--fix", default="", help="parameters held at their start values, comma list "
                                                  "(e.g. dalpha6,dtheta6)")
    parser.add_argument("--free", default="", help="estimate only these parameters, comma list (the rest fixed)")


def _add_model_argument(parser: argparse.ArgumentParser) -> None:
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
    from bench.experiment.parameters import ParameterSelection

    return ParameterSelection.parse(getattr(args, "params", "all"), getattr(args, "fix", ""),
                                    getattr(args, "free", ""))


def _progress(args: argparse.Namespace, total: int, desc: str, initial: int = 0):
    """A progress bar on stderr and the ``on_step(name, case)`` callback that advances it."""
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: the bar redraws at each step, and cell workers are forked from
    # this process only while it runs a single thread (bench.experiment.processes.cell_context)
    bar = tqdm(total=total, initial=initial, unit="run", disable=args.quiet, file=sys.stderr, desc=desc)

    def step(name: str, case: int) -> None:
        bar.set_postfix_str(f"{name} case {case}")
        bar.update()

    return bar, step


def _limits(args: argparse.Namespace, jobs: int = 1):
    """The per-cell limits of ``--timeout`` and ``--memory-limit`` (``auto``: 80 % of the memory
    available now, shared by the ``jobs`` worker processes)."""
    from optimizers.run import CellLimits

    timeout = None if args.timeout == 0 else args.timeout
    if args.memory_limit == "auto":
        available = _available_memory()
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


def _available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _resume_command(args: argparse.Namespace, out: Path) -> str:
    import shlex

    argv = list(args.argv)
    if args.out is None:
        argv += ["--out", str(out)]
    if "--resume" not in argv:
        argv.append("--resume")
    return shlex.join(["calbench", *argv])


def _run(args: argparse.Namespace, methods: list[str], derive=None, on_plan=None,
         imports: Callable[[], tuple[str, ...]] | None = None, on_raw=None) -> Path | None:
    """Runs ``methods`` on the protocol's cases into the run folder; ``derive(folder)`` writes the
    derived files before the folder is swapped into place; ``on_plan(cells)`` hears the number of method ×
    case cells to run before they start. ``None`` when interrupted."""
    from bench.experiment.harness import repeats_of, run_experiment
    from bench.storage.run_folder import Plan, RunFolder
    from optimizers.run import RunInterrupted, stop_on_signals

    session = _session(args)
    jobs = _resolved_jobs(args.jobs, args.threads)
    limits = _limits(args, jobs)
    protocol = session.protocol
    plan = Plan(tuple(methods), tuple(range(protocol.cases)), session.fingerprint(),
                tuple(rule.rule for rule in protocol.stops), protocol.repeats,
                tuple(method for method in methods if repeats_of(method, protocol) > 1))
    with RunFolder(session.out) as folder:
        folder.open(plan, force=args.force, resume=args.resume)
        if folder.already_complete:
            print(f"{session.out} holds this run complete already; nothing to resume", file=sys.stderr)
            return session.out
        done_before = sum(folder.store.done(*cell) for cell in plan.cells if cell[1] != "before")
        for path in folder.discarded:
            print(f"warning: {path} did not read back (left by a crash of the machine?); its cell is computed "
                  f"again", file=sys.stderr)
        if folder.resumed_cells:
            print(f"resuming: {folder.resumed_cells} of {len(plan.cells)} cells are done", file=sys.stderr)
        total = session.protocol.cases * len(methods) * len(session.protocol.stops)
        if on_plan is not None:
            on_plan(total - done_before)
        bar, step = _progress(args, total, session.dataset.name, done_before)
        try:
            with stop_on_signals():
                computed = run_experiment(session.dataset, methods, session.protocol, on_step=step,
                                          jobs=jobs, limits=limits, sink=folder.store,
                                          on_started=_importer(imports) if imports is not None and jobs > 1 else None)
        except RunInterrupted as signal_name:
            bar.close()
            kept = folder.store.count(plan)
            print(f"calbench: interrupted ({signal_name}); {kept} of {len(plan.cells)} cells are kept in "
                  f"{folder.staging}; continue with:\n  {_resume_command(args, session.out)}", file=sys.stderr)
            return None
        bar.close()
        env = session.env(args.argv, methods=methods, jobs=jobs, resumed_cells=folder.resumed_cells,
                          limits={"timeout_s": limits.timeout, "memory_bytes": limits.memory_bytes})
        return folder.commit(plan, env, derive, on_raw, computed)


def _importer(modules: Callable[[], tuple[str, ...]]) -> Callable[[], None]:
    """An ``on_started`` of :func:`bench.experiment.harness.run_experiment` that imports ``modules()`` (asked then)
    in a daemon
    thread, while the worker processes compute the cells and this process waits for them: what it needs afterwards
    (the report's modules, 0.5 s, when no figure worker writes the report) is then imported off the end of the run.
    With one job the cells run here, and it would take their time instead."""
    import importlib
    import threading

    def start() -> None:
        names = modules()
        if names:
            threading.Thread(target=lambda: [importlib.import_module(name) for name in names], daemon=True,
                             name="calbench-imports").start()

    return start


def cmd_run(args: argparse.Namespace) -> int:
    from bench.reporting.summary import summary_text, write_table6

    run_dir = _run(args, _methods(args.methods), derive=write_table6)
    if run_dir is None:
        return INTERRUPTED
    print(summary_text(run_dir))
    print(f"run folder: {run_dir}")
    return 0


def _adequacy_inputs(args: argparse.Namespace) -> list[tuple[Path, str]]:
    """The files ``--diagnosis`` and ``--baseline`` put into the run folder (source, name), checked
    before the run: a diagnose.json, and a complete run folder of the same data and cases."""
    if args.diagnosis is None and args.baseline is None:
        return []  # (and the run starts without importing the report's modules)
    from bench.reporting.report import BASELINE_FILE, DIAGNOSIS_FILE
    from bench.storage.run_folder import validate_run

    copies = []
    if args.diagnosis is not None:
        if not args.diagnosis.is_file():
            raise ValueError(f"--diagnosis {args.diagnosis}: not a file (give the diagnose.json of calbench diagnose)")
        copies.append((args.diagnosis, DIAGNOSIS_FILE))
    if args.baseline is not None:
        problems = validate_run(args.baseline)
        if problems:
            raise ValueError(f"--baseline {args.baseline}: not a complete run folder ({problems[0]})")
        import json

        env = json.loads((args.baseline / "env.json").read_text())
        mine = {"cases": args.cases, "seed": args.seed, "case_size": args.case_size}
        theirs = {"cases": env.get("cases"), "seed": env.get("seed"),
                  "case_size": env.get("split", {}).get("case_size")}
        if mine != theirs:
            raise ValueError(f"--baseline {args.baseline} ran other cases ({theirs}) than this run ({mine})")
        copies.append((args.baseline / "records.csv", BASELINE_FILE))
    return copies


def _is_suite(args: argparse.Namespace) -> bool:
    name = getattr(args, "scenario", None)
    return name is not None and ("," in name or name.strip() == "all")


def cmd_table(args: argparse.Namespace) -> int:
    from bench.experiment.processes import start_server

    start_server()  # its imports run while this process does its own
    if _is_suite(args):
        return _table_suite(args)
    return _table_one(args)


def _table_suite(args: argparse.Namespace) -> int:
    """``--scenario all`` or a list: one ``calbench table`` per scenario into ``OUT/<scenario>``, then the suite
    report across them (:mod:`bench.sweeps.suite`). A scenario that fails is left out and named; the others complete."""
    from bench.data.datasets import DataError
    from bench.data.scenarios import ScenarioError, scenarios, select
    from bench.sweeps.suite import build_suite_report, write_suite_manifest

    if args.diagnosis is not None or args.baseline is not None:
        raise ValueError("--diagnosis and --baseline belong to one data set; run them with one --scenario")
    chosen = select(args.scenario)
    _methods(args.methods)  # the settings every scenario shares are checked once, before any run
    first = argparse.Namespace(**{**vars(args), "scenario": chosen[0].name})
    _scenario(first)
    stop_rule(first)
    parameter_selection(first)
    skipped = {s.name: "its data file is not found (set CALBENCH_DATA)" for s in scenarios().values()
               if args.scenario.strip() == "all" and not s.available()}
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = Path(args.out or DEFAULT_RESULTS / f"suite-{stamp}")
    done = []
    for scenario in chosen:
        print(f"scenario {scenario.name}", file=sys.stderr)
        one = argparse.Namespace(**{**vars(args), "scenario": scenario.name, "out": out / scenario.name})
        try:
            code = _table_one(one, quiet_summary=True)
        except (ScenarioError, DataError) as err:  # this scenario's data; anything else stops the suite
            print(f"calbench: scenario {scenario.name} left out: {err}", file=sys.stderr)
            skipped[scenario.name] = str(err)
            continue
        if code == INTERRUPTED:
            return code
        done.append(scenario.name)
    if not done:
        raise ValueError(f"no scenario of {args.scenario!r} completed ({'; '.join(skipped.values())})")
    write_suite_manifest(out, done, skipped)
    print(f"suite report: {build_suite_report(out)}")
    return 0


def _table_one(args: argparse.Namespace, quiet_summary: bool = False) -> int:
    import shutil

    from bench.experiment.processes import FigureWorkers

    _scenario(args)
    copies = _adequacy_inputs(args)
    workers = FigureWorkers()  # they draw the figures and write the report (a run of 60 cells or more)
    log_y = True  # Fig. 4's axis, for the figures handed out early and the report alike (calbench report --linear-y)

    def on_raw(folder: Path) -> None:  # the raw files are written: the workers start on the report and figures
        for source, name in copies:
            shutil.copyfile(source, folder / name)
        workers.submit(folder, log_y, report=(args.reference, args.table5_method))

    def derive(folder: Path) -> None:
        if workers.finished(folder, log_y):
            return
        from bench.reporting.report import (
            build_report,  # here: the cells start without the report's imports (scipy.stats)
        )

        build_report(folder, reference=args.reference, table5_method=args.table5_method, log_y=log_y,
                     workers=workers)  # table6.md and .csv among the tables

    def report_imports() -> tuple[str, ...]:  # what this process will need: nothing when the workers write it
        return () if workers.wanted else ("bench.reporting.report",)

    with workers:
        run_dir = _run(args, _methods(args.methods), derive=derive, on_plan=workers.start, imports=report_imports,
                       on_raw=on_raw)
    if run_dir is None:
        return INTERRUPTED
    if not quiet_summary:
        print((run_dir / "table6.md").read_text())
    print(f"report: {run_dir / 'report.md'}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from bench.reporting.report import build_report
    from bench.storage.run_folder import RunFolder, validate_run
    from bench.sweeps.report import build_sweep_report, is_sweep_folder
    from bench.sweeps.suite import build_suite_report, is_suite_folder

    if is_sweep_folder(args.run_dir):
        print(f"report: {build_sweep_report(args.run_dir, allow_partial=args.allow_partial)}")
        return 0
    if is_suite_folder(args.run_dir):
        print(f"report: {build_suite_report(args.run_dir)}")
        return 0

    problems = validate_run(args.run_dir)
    if problems and not args.allow_partial:
        listed = "; ".join(problems[:3]) + (f"; and {len(problems) - 3} more" if len(problems) > 3 else "")
        raise ValueError(f"{args.run_dir} fails validation: {listed}. Nothing was written; --allow-partial "
                         f"reports what is there and lists what is wrong")
    with RunFolder(args.run_dir) as folder:
        def derive(work: Path) -> None:
            build_report(work, reference=args.reference, table5_method=args.table5_method, log_y=not args.linear_y,
                         problems=problems)

        folder.rebuild(derive)
    for problem in problems:
        print(f"warning: {problem}", file=sys.stderr)
    print(f"report: {Path(args.run_dir) / 'report.md'}")
    return 0


def cmd_peers(args: argparse.Namespace) -> int:
    import json

    from bench.performance.peers import PEERS, run_peers, write_peers

    pairs = list(PEERS) if args.pairs == "all" else [p.strip() for p in args.pairs.split(",") if p.strip()]
    unknown = [p for p in pairs if p not in PEERS]
    if unknown:
        raise ValueError(f"unknown pair(s) {', '.join(unknown)}; pairs: {', '.join(PEERS)}")
    session = _session(args, folder_prefix="peers-")
    bar, step = _progress(args, session.protocol.cases * len(pairs), f"peers {session.dataset.name}")
    frame = run_peers(session.dataset, session.protocol, pairs, on_step=step)
    bar.close()
    write_peers(frame, session.out)
    (session.out / "env.json").write_text(json.dumps(session.env(args.argv, pairs=pairs), indent=2) + "\n")
    print((session.out / "peers.md").read_text())
    print(f"peers folder: {session.out}")
    return 0


def _parameterisation_list(text: str) -> list[str]:
    from bench.performance.throughput import PARAMETERISATIONS

    values = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [v for v in values if v not in PARAMETERISATIONS]
    if not values or unknown:
        raise argparse.ArgumentTypeError(f"expected a comma list out of {', '.join(PARAMETERISATIONS)}, got {text!r}")
    return values


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def cmd_throughput(args: argparse.Namespace) -> int:
    import json

    import pandas as pd

    from bench.performance.throughput import measure_throughput, parameterisation_table, scaling_table
    from bench.reporting.tables import markdown_table

    kernel = "compiled" if args.compiled else args.kernel
    headline = measure_throughput(200, 96, kernel=kernel, threads=args.threads[0])
    by_kind = [measure_throughput(200, 96, kernel=kernel, threads=args.threads[0], parameterisation=kind,
                                  ceiling=False) for kind in args.parameterisation]
    rows = scaling_table(args.batch, args.poses, args.threads, kernel)
    frame = pd.DataFrame(rows)
    shown = frame.assign(residual_ms=frame.residual_ms.map("{:.3f}".format),
                         poses_per_second=frame.poses_per_second.map(lambda v: f"{v / 1e6:.1f} M"),
                         ceiling_poses_per_second=frame.ceiling_poses_per_second.map(lambda v: f"{v / 1e6:.1f} M"),
                         fraction_of_ceiling=frame.fraction_of_ceiling.map(lambda v: f"{100 * v:.1f} %"),
                         first_call_seconds=frame.first_call_seconds.map("{:.3f}".format),
                         peak_rss_mib=frame.peak_rss_mib.map("{:.0f}".format))
    text = (f"Cable residuals, {headline['kernel']}, B = 200 x N = 96, {headline['threads']} thread(s): "
            f"{headline['poses_per_second'] / 1e6:.1f} M pose evaluations/s (median; best round "
            f"{headline['poses_per_second_best'] / 1e6:.1f} M/s); the C reference of the same formulation "
            f"({headline['ceiling_note']}): {headline['ceiling_poses_per_second'] / 1e6:.1f} M/s, so the kernel "
            f"runs at {100 * headline['fraction_of_ceiling']:.1f} % of that ceiling (results agree to "
            f"{headline['ceiling_max_difference_mm']:.1e} mm). Jacobian B = 1, N = 96: closed form "
            f"{1e3 * headline['jacobian_analytic_seconds']:.3f} ms, torch.func "
            f"{1e3 * headline['jacobian_autodiff_seconds']:.3f} ms ({headline['jacobian_speedup']:.0f}x).\n\n"
            f"Per parameterisation (the IRB 120; B = 200 x N = 96 residuals, {headline['kernel']} for dh, eager chains "
            f"otherwise; Jacobian B = 1, N = 96):\n\n{markdown_table(parameterisation_table(by_kind))}\n\n"
            f"Scaling (median residual time per call; the C ceiling is one thread; peak RSS of the process so "
            f"far):\n\n"
            f"{markdown_table(shown)}\n")
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "throughput.md").write_text(text)
        (args.out / "throughput.json").write_text(json.dumps({"headline": headline, "parameterisations": by_kind,
                                                              "scaling": rows}, indent=2) + "\n")
        print(f"written: {args.out / 'throughput.md'}, {args.out / 'throughput.json'}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import json

    import torch

    from bench.reporting.figures import figure_correlation, save
    from bench.storage.run_folder import RunFolderError, write_atomically
    from bench.tasks.calibrate import calibrate
    from kinematics.robot import robot_toml

    _check_threads(args)
    if args.out.exists() and not args.out.is_dir():
        raise RunFolderError(f"--out {args.out} is a file, not a folder")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunFolderError(f"cannot create --out {args.out}: {err.strerror or err}") from None
    if not os.access(args.out, os.W_OK):
        raise RunFolderError(f"--out {args.out} is not writable")
    torch.set_num_threads(args.threads)
    dataset = _load(args)
    stop = stop_rule(args)
    selection = parameter_selection(args)
    result = calibrate(dataset, args.method, stop, holdout=args.holdout, seed=args.seed, limits=_limits(args),
                       params=selection, model=args.model)
    from kinematics import DHTable
    from kinematics.urdf import write_urdf

    summary = result.summary()
    written = [args.out / "calibrated.urdf"]
    if isinstance(result.robot, DHTable):  # a chain (MDH, Hayati, URDF) has no DH table: its URDF says it all
        anchor = ", ".join(f"{v:.6f}" for v in result.anchor)
        comment = (f"{args.method} on {dataset.name} ({summary['train_rows']} rows); "
                   f"cable-encoder port P_E = ({anchor}) mm")
        if args.model != "cable":
            extra = [n for n in result.layout.names[result.layout.n_base:]]
            comment += (f"\nmeasurement model {args.model}: its {len(extra)} further parameters ({', '.join(extra[:6])}"
                        f"{', ...' if len(extra) > 6 else ''}) are in calibration.json")
        write_atomically(args.out / "calibrated.toml", robot_toml(result.robot, comment).encode())
        written.insert(0, args.out / "calibrated.toml")

    temp = write_urdf(result.robot, args.out / ".calibrated.urdf.tmp", tool_link="flange")
    os.replace(temp, args.out / "calibrated.urdf")
    write_atomically(args.out / "calibration.json", (json.dumps(summary, indent=2) + "\n").encode())
    save(figure_correlation(result.identifiability, f"Correlation of the estimates, {args.method} on {dataset.name}"),
         args.out / "correlation")
    where = summary["evaluated_on"]
    print(f"{args.method} on {dataset.name}: {where} RMSE {summary['before']['rmse']:.3f} -> "
          f"{summary['after']['rmse']:.3f} mm, MAX {summary['before']['max']:.3f} -> {summary['after']['max']:.3f} mm "
          f"({summary['iterations']} iterations, {summary['status']})")
    print(f"calibrated robot: {' and '.join(map(str, written))} (use with --robot); "
          f"details: {args.out / 'calibration.json'}, correlations: {args.out / 'correlation.png'}")
    for finding in result.findings:
        print(f"warning: {finding.text}", file=sys.stderr)
    if result.findings:
        print("warning: see 'calbench identify' for the full analysis; '--params base' estimates the "
              "identifiable set only", file=sys.stderr)
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    import json

    import torch

    from bench.experiment.case_models import case_models
    from bench.experiment.harness import Protocol, make_cases
    from bench.experiment.identify import analyse_poses

    _check_threads(args)
    torch.set_num_threads(args.threads)
    dataset = _load(args)
    if args.case is None:
        rows, where = torch.arange(len(dataset)), f"{dataset.name}, all {len(dataset)} rows"
    else:
        protocol = Protocol(cases=args.case + 1, case_size=args.case_size, train_fraction=args.train_fraction,
                            seed=args.seed)
        if args.case < 0:
            raise ValueError(f"--case must be ≥ 0, got {args.case}")
        rows = make_cases(len(dataset), protocol)[args.case].train
        where = f"{dataset.name}, training rows of case {args.case} ({len(rows)} of {len(dataset)}, seed {args.seed})"
    model, _ = case_models(dataset, rows, rows[:1], args.model)
    analysis = analyse_poses(model, args.method, stop_rule(args), args.seed, _limits(args))
    doc = {"data": dataset.describe(), "robot": dataset.robot.name, "rows": where, **analysis.describe()}
    if args.out is not None:
        from bench.reporting.figures import figure_correlation, save
        from bench.storage.run_folder import write_atomically

        args.out.mkdir(parents=True, exist_ok=True)
        write_atomically(args.out / "identify.json", (json.dumps(doc, indent=2) + "\n").encode())
        save(figure_correlation(analysis.solution, f"Correlation of the estimates at the {args.method} solution\n"
                                                   f"({where})"), args.out / "correlation")
    print(json.dumps(doc, indent=2) if args.json else analysis.text(where))
    if args.out is not None and not args.json:
        print(f"\nwritten: {args.out / 'identify.json'}, {args.out / 'correlation.png'} (and .svg)")
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    import json

    import torch

    from bench.reporting.figures import figure_residual_joints, figure_residual_order, save
    from bench.storage.run_folder import write_atomically
    from bench.tasks.diagnose import CANDIDATES, diagnose

    _check_threads(args)
    torch.set_num_threads(args.threads)
    dataset = _load(args)
    candidates = CANDIDATES if args.candidates == "default" else tuple(
        c.strip() for c in args.candidates.split(",") if c.strip())
    from kinematics.extensions import parse_model

    for candidate in candidates:
        try:
            parse_model(candidate)
        except ValueError as err:
            raise ValueError(f"--candidates: {err}".replace("--model must", "a model must")) from None
    bar, step = _progress(args, len(candidates), f"diagnose {dataset.name}")
    found = diagnose(dataset, folds=args.folds, seed=args.seed, candidates=candidates,
                     on_step=lambda model: step(model, 0))
    bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    doc = {"data": dataset.describe(), "robot": dataset.robot.name, **found.describe()}
    write_atomically(args.out / "diagnose.json", (json.dumps(doc, indent=2) + "\n").encode())
    text = found.markdown(dataset.name)
    write_atomically(args.out / "diagnose.md", text.encode())
    save(figure_residual_order(found.residuals, found.session_labels,
                               f"{dataset.name}: residuals of the paper's model against the sample order"),
         args.out / "diagnose-order")
    assert dataset.lengths is not None  # diagnose refuses tracker data
    save(figure_residual_joints(found.residuals, torch.rad2deg(dataset.q).numpy(), dataset.lengths.numpy(),
                                f"{dataset.name}: residuals against each joint and the length"),
         args.out / "diagnose-joints")
    print(text)
    print(f"written: {args.out / 'diagnose.md'}, {args.out / 'diagnose.json'} and the figures")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from bench.sweeps.runner import dry_run_text, robot_of, run_sweep
    from bench.sweeps.spec import load_sweep, plan_cells
    from bench.sweeps.store import SweepStore

    if args.jobs < 1 or args.threads < 1:
        raise ValueError(f"--jobs and --threads must be at least 1, got {args.jobs} and {args.threads}")
    spec = load_sweep(args.sweep_file)
    if args.repeats is not None:
        if args.repeats < 1:
            raise ValueError(f"--repeats must be at least 1, got {args.repeats}")
        spec = dataclasses.replace(spec, repeats=args.repeats)
    out = args.out or Path("results") / "sweeps" / spec.name
    if args.dry_run:
        done = SweepStore(out).done_ids() if out.is_dir() else set()
        print(dry_run_text(spec, plan_cells(spec, robot_of(spec)), done, args.jobs, probe=not args.no_probe))
        return 0
    limits = _limits(args, args.jobs)
    outcome = run_sweep(spec, out, args.argv, backend=args.backend, workers=args.jobs, threads=args.threads,
                        address=args.address, quiet=args.quiet, timeout=limits.timeout, memory_bytes=limits.memory_bytes
                        if args.backend == "local" else None)
    if outcome.interrupted:
        import shlex

        print(f"calbench: interrupted; {outcome.done_before + outcome.computed} of {outcome.planned} cells are kept "
              f"in {out}; continue with:\n  {shlex.join(['calbench', *args.argv])}", file=sys.stderr)
        return INTERRUPTED
    print(f"sweep {spec.name}: {outcome.planned} cells, {outcome.done_before} done before, {outcome.computed} "
          f"computed ({outcome.failed} failed) in {outcome.seconds:.1f} s on {args.backend} with {args.jobs} "
          f"worker(s)")
    if not args.no_report:
        from bench.sweeps.report import build_sweep_report

        report = build_sweep_report(out)
        print(f"report: {report}")
    print(f"sweep folder: {out}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from bench.data.scenarios import data_roots, scenarios

    known = scenarios()
    width = max(len(n) for n in known)
    for name, scenario in known.items():
        note = "" if scenario.available() else "  (data not found; set CALBENCH_DATA)"
        print(f"{name:<{width}}  {scenario.line()}{note}")
    print(f"\ndata files are looked for under {', '.join(map(str, data_roots()))}; run one with "
          f"'calbench table --scenario NAME', all with '--scenario all'")
    return 0


def cmd_methods(args: argparse.Namespace) -> int:
    from optimizers import available, describe, paper_methods

    names = paper_methods() + sorted(set(available()) - set(paper_methods()))
    width = max(len(n) for n in names)
    for name in names:
        paper_id = getattr(available()[name], "paper_id", None) or ""
        print(f"{name:<{width}}  {paper_id:<3}  {describe(name)}")
    print("\ncombine any two as 'first>second' (e.g. --methods 'lm>bipso', quoted for the shell); "
          "set hyper-parameters as 'name:key=value,...'")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calbench",
        description="Benchmark robot geometric (DH) calibration methods on the AMLM-BIPSO paper's protocol.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run methods on random cases and write a run folder",
                         description="Run every method on every case; writes records.csv, params.csv, traces.csv, "
                                     "residuals.csv, cases.csv, env.json and table6.md into the run folder.")
    _add_protocol(run, repeats=True)
    _add_model_argument(run)
    _add_selection_arguments(run)
    _add_jobs(run)
    run.add_argument("--methods", default="paper",
                     help="'paper' (M1-M9, default), 'all' (every registered method), or a comma list of "
                          "names/specs such as lm,amlm,lm>bipso,pso:swarm_size=50")
    run.set_defaults(handler=cmd_run)
    table = sub.add_parser("table", help="the paper's whole experiment: run, then Tables 5-7, Figs. 3-5, report.md",
                           description="Run the methods on the cases, then write Tables 5, 6, 7, the Friedman test, "
                                       "Figs. 3-5 (PNG and SVG) and report.md into the run folder.")
    _add_protocol(table, suite=True, repeats=True)
    _add_model_argument(table)
    _add_selection_arguments(table)
    _add_jobs(table)
    table.add_argument("--methods", default="paper", help="as for 'run' (default: paper, M1-M9)")
    table.add_argument("--rankings", default="relative,budget",
                       help="further stop rules every method also runs under, for the rankings beside the "
                            "main table (default: relative,budget; '' for none)")
    _add_report_options(table)
    table.add_argument("--diagnosis", type=Path, default=None,
                       help="the diagnose.json of 'calbench diagnose' on these data, for report.md's Model adequacy "
                            "section (copied into the run folder)")
    table.add_argument("--baseline", type=Path, default=None,
                       help="a run folder of the same cases with the plain model, whose Table 6 report.md puts "
                            "beside this run's (its records.csv is copied in)")
    table.set_defaults(handler=cmd_table)
    report = sub.add_parser("report", help="rebuild the tables, figures and report.md of a run folder",
                            description="Rebuild every table, figure and report.md from a run folder's raw records "
                                        "(no optimizer runs).")
    report.add_argument("run_dir", type=Path, help="a run folder written by 'calbench run' or 'calbench table', or a "
                                                   "sweep folder written by 'calbench sweep'")
    _add_report_options(report)
    report.add_argument("--linear-y", action="store_true", help="linear RMSE axis in Fig. 4 (default: log)")
    report.add_argument("--allow-partial", action="store_true",
                        help="report a folder that fails validation (missing cells, changed files); the report "
                             "lists what is wrong")
    report.set_defaults(handler=cmd_report)
    peers = sub.add_parser("peers", help="our methods against library solvers (scipy, pyswarms, pycma, filterpy)",
                           description="Solve the same cases with the libraries a user would pick instead "
                                       "(scipy.optimize.least_squares lm/trf, pyswarms, pycma, filterpy EKF/UKF) and "
                                       "write peers.csv, peers.md (time and validation RMSE side by side, ratios) and "
                                       "env.json. The optional libraries: pip install 'calbench[peers]'.")
    _add_protocol(peers)
    peers.add_argument("--pairs", default="all", help="'all' (default) or a comma list of pair names")
    peers.set_defaults(handler=cmd_peers)
    throughput = sub.add_parser("throughput", help="FK/Jacobian throughput and how time grows with poses and swarm",
                                description="Time the cable-residual kernel (B parameter sets x N poses) and the "
                                            "Jacobian on synthetic IRB 120 poses; print a scaling table.")
    throughput.add_argument("--batch", type=_int_list, default=[1, 10, 100, 200, 1000],
                            help="parameter sets per call (swarm sizes), comma list (default: 1,10,100,200,1000)")
    throughput.add_argument("--poses", type=_int_list, default=[96, 1042],
                            help="poses per call, comma list (default: 96,1042)")
    throughput.add_argument("--threads", type=_int_list, default=[1, 2],
                            help="torch threads, comma list (default: 1,2)")
    # bench.performance.throughput.KERNELS (tests/test_fk_speed.py checks they agree)
    kernels = ("default", "eager", "compiled")
    throughput.add_argument("--kernel", choices=kernels, default="default",
                            help="the cable kernel path: 'default' (what calbench table runs: CALBENCH_COMPILE's "
                                 "choice, compiled for large batches), 'eager' (eager torch) or 'compiled' "
                                 "(torch.compile)")
    throughput.add_argument("--compiled", action="store_true", help="the same as --kernel compiled")
    throughput.add_argument("--parameterisation", type=_parameterisation_list, default=["dh", "mdh", "hayati", "urdf"],
                            help="kinematic parameterisations timed side by side, comma list (default: "
                                 "dh,mdh,hayati,urdf; urdf: the joint origins of the IRB 120's URDF)")
    throughput.add_argument("--out", type=Path, default=None, help="also write throughput.md and throughput.json here")
    throughput.set_defaults(handler=cmd_throughput)
    calibrate = sub.add_parser("calibrate", help="calibrate one robot: fit a method, write the calibrated DH table",
                               description="Fit one method on a data set (a seeded share held out to check it) and "
                                           "write calibrated.toml (the DH table, readable by --robot), calibrated.urdf "
                                           "(the same chain as a URDF) and calibration.json (parameters, anchor, "
                                           "metrics).")
    _add_data_source(calibrate)
    calibrate.add_argument("--method", default="ukf-vslm", help="a method name or spec (default: ukf-vslm)")
    calibrate.add_argument("--holdout", type=float, default=0.2,
                           help="share of rows held out to report on (default: 0.2; 0 fits every row)")
    calibrate.add_argument("--seed", type=int, default=0, help="seed of the hold-out draw and the method (default: 0)")
    _add_stop_arguments(calibrate, default="relative")
    _add_model_argument(calibrate)
    _add_selection_arguments(calibrate)
    calibrate.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    _add_limit_arguments(calibrate, "the fit may take", "the fit may allocate")
    calibrate.add_argument("--out", type=Path, default=Path("results") / "calibration",
                           help="output folder (default: results/calibration)")
    calibrate.set_defaults(handler=cmd_calibrate)
    identify = sub.add_parser(
        "identify", help="what the measurements can identify: rank, base parameters, observability, uncertainty",
        description="Analyse the Jacobian of the cable model at the nominal parameters and at a solution: singular "
                    "values and rank, the base parameters (QR with column pivoting) with the combinations the data "
                    "determine, the condition number and observability indices O1-O4, the standard deviation of "
                    "each parameter and their correlations, and the warnings an engineer needs.")
    _add_data_source(identify)
    identify.add_argument("--case", type=int, default=None,
                          help="analyse the training rows of this case of the protocol (default: every row)")
    identify.add_argument("--case-size", type=int, default=120, help="samples per case (default: 120)")
    identify.add_argument("--train-fraction", type=float, default=0.8, help="training share of a case (default: 0.8)")
    identify.add_argument("--seed", type=int, default=0, help="seed of the case draws and the method (default: 0)")
    identify.add_argument("--method", default="lm", help="the method that finds the solution (default: lm)")
    _add_model_argument(identify)
    _add_stop_arguments(identify, default="relative")
    identify.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    _add_limit_arguments(identify, "the fit may take", "the fit may allocate")
    identify.add_argument("--json", action="store_true", help="print the analysis as JSON (for scripts)")
    identify.add_argument("--out", type=Path, default=None,
                          help="also write identify.json and the correlation heat map (correlation.png/.svg) here")
    identify.set_defaults(handler=cmd_identify)
    diagnose = sub.add_parser(
        "diagnose", help="model adequacy: structure in the residuals, and which model extension removes it",
        description="Fit the paper's cable model on every row, test its residuals for structure (sample order, "
                    "joint angles, length, sessions) and rank the measurement-model extensions (tool, group, drift, "
                    "scale, compliance) by cross-validated RMSE, AIC and BIC; writes diagnose.md, diagnose.json "
                    "and figures.")
    _add_data_source(diagnose)
    diagnose.add_argument("--folds", type=int, default=5, help="cross-validation folds (default: 5)")
    diagnose.add_argument("--seed", type=int, default=0, help="seed of the folds (default: 0)")
    diagnose.add_argument("--candidates", default="default",
                          help="comma list of models to rank (default: cable and each extension, cable+tool+group "
                               "and all together)")
    diagnose.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    diagnose.add_argument("--quiet", action="store_true", help="no progress bar")
    diagnose.add_argument("--out", type=Path, default=Path("results") / "diagnose",
                          help="output folder (default: results/diagnose)")
    diagnose.set_defaults(handler=cmd_diagnose)
    sweep = sub.add_parser(
        "sweep", help="run a grid of cells (data, methods with hyper-parameters, protocols, seeds) from a TOML file",
        description="Run every cell of a sweep file (one method on one case of one data set under one protocol "
                    "point) that is not done yet, locally or on Ray, into a sweep folder: a checkpoint per finished "
                    "cell, then one Parquet store (store/<kind>.parquet) and report.md with figures. The same "
                    "command resumes a sweep stopped at any point. The file format: README, 'Sweeps'.")
    sweep.add_argument("sweep_file", type=Path, help="the sweep file (TOML)")
    sweep.add_argument("--out", type=Path, default=None, help="sweep folder (default: results/sweeps/<name>)")
    sweep.add_argument("--backend", choices=("local", "ray"), default="local",
                       help="local processes (default) or Ray (pip install -e '.[ray]')")
    sweep.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                       help=f"workers: local processes, or the CPUs of a local Ray (default: {os.cpu_count() or 1}, "
                            f"the cores here)")
    sweep.add_argument("--address", default=None,
                       help="with --backend ray: the address of a running Ray cluster (default: start a local one)")
    sweep.add_argument("--threads", type=int, default=1, help="torch threads per worker (default: 1)")
    sweep.add_argument("--repeats", type=int, default=None,
                       help="generator seeds per case for every method that draws random numbers (the 'stochastic' "
                            "ones; the others run once), a 'repeat' column in the store; the report reads repeat 0 "
                            "(default: the sweep file's 'repeats', else 1)")
    sweep.add_argument("--dry-run", action="store_true",
                       help="print the cell count and an estimate of the time (times one case of each method here); "
                            "runs nothing")
    sweep.add_argument("--no-probe", action="store_true", help="with --dry-run: the cell count alone, no timing")
    sweep.add_argument("--no-report", action="store_true", help="do not build report.md and the figures at the end")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_limit_arguments(sweep, "one cell may take before it is recorded as 'timeout'",
                         "one cell may allocate before it is recorded as failed (local backend)", " shared by the jobs")
    sweep.set_defaults(handler=cmd_sweep)
    listing = sub.add_parser("scenarios", help="list the registered benchmark scenarios, one line each")
    listing.set_defaults(handler=cmd_scenarios)
    methods = sub.add_parser("methods", help="list the registered methods")
    methods.set_defaults(handler=cmd_methods)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv)
    args.argv = argv
    try:
        return args.handler(args)
    except (ValueError, KeyError, FileNotFoundError) as err:  # bad input: a message, not a traceback
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"calbench: error: {message}", file=sys.stderr)
        return 2
    except OSError as err:  # the disk: full, read-only, gone
        print(f"calbench: error: {err.filename or ''}: {err.strerror or err}; finished cells are kept, "
              f"--resume continues", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # also optimizers.run.RunInterrupted, outside the cells
        print("calbench: interrupted", file=sys.stderr)
        return INTERRUPTED


def console() -> None:
    """The ``calbench`` command: :func:`main`, then the exit functions (``atexit``: worker pools, Ray) and an exit
    that skips the interpreter's teardown of its modules. Everything a command writes is written and flushed
    by then; tearing torch, pandas, scipy and matplotlib down object by object takes another 0.4–0.7 s that
    nothing needs. Before anything is imported, the process is kept from starting library threads
    (:func:`bench.experiment.processes.keep_single_threaded`), so that ``--jobs`` workers are forked from it."""
    from bench.experiment.processes import keep_single_threaded

    keep_single_threaded()
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    atexit._run_exitfuncs()
    os._exit(code)


if __name__ == "__main__":
    console()
