"""``calbench run`` and ``calbench table``: the methods on the cases into a run folder; the table adds Tables 5–7,
the figures and report.md (one scenario, or a suite of them)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from bench.cli.device_flags import add_device_argument
from bench.cli.estimates import add_estimate_flag
from bench.cli.options import (
    DEFAULT_RESULTS,
    INTERRUPTED,
    add_jobs,
    add_model_argument,
    add_protocol,
    add_report_options,
    add_selection_arguments,
    method_list,
    parameter_selection,
    run_methods,
    scenario_of,
    stop_rule,
)

TABLE_REPEATS = 5
"""``table``'s default ``--repeats``: five seeds per case for the stochastic methods, so that the verdicts of report.md
rest on each case's median over seeds and show the seeds' spread (a deterministic method runs once)."""


def cmd_run(args: argparse.Namespace) -> int:
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.summary import summary_text, write_table6

    run_dir = run_methods(args, method_list(args.methods), derive=write_table6)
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
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.protocols import BASELINE_SESSIONS_FILE, SESSIONS_FOLDER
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

        env = json.loads((args.baseline / "env.json").read_text())
        mine = {"cases": args.cases, "seed": args.seed, "case_size": args.case_size}
        theirs = {"cases": env.get("cases"), "seed": env.get("seed"),
                  "case_size": env.get("split", {}).get("case_size")}
        if mine != theirs:
            raise ValueError(f"--baseline {args.baseline} ran other cases ({theirs}) than this run ({mine})")
        their_data = env.get("data", {})
        given = Path(args.data) if getattr(args, "scenario", None) is None else None
        if given is not None and given.is_file():
            # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
            from bench.data.files import file_sha256

            if file_sha256(given) != their_data.get("sha256"):
                raise ValueError(f"--baseline {args.baseline} ran on other data ({their_data.get('path')}, sha256 "
                                 f"{str(their_data.get('sha256'))[:12]}…) than this run's {given}")
        elif given is not None and their_data.get("name") != str(args.data):
            raise ValueError(f"--baseline {args.baseline} ran on {their_data.get('name')!r}, this run on "
                             f"{str(args.data)!r}")
        copies.append((args.baseline / "records.csv", BASELINE_FILE))
        if (args.baseline / SESSIONS_FOLDER / "records.csv").is_file():  # its leave-sessions-out companion's
            copies.append((args.baseline / SESSIONS_FOLDER / "records.csv", BASELINE_SESSIONS_FILE))
    return copies


def _is_suite(args: argparse.Namespace) -> bool:
    name = getattr(args, "scenario", None)
    return name is not None and ("," in name or name.strip() == "all")


def cmd_table(args: argparse.Namespace) -> int:
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.processes import start_server

    start_server()  # its imports run while this process does its own
    if _is_suite(args):
        return _table_suite(args)
    return _table_one(args)


def _table_suite(args: argparse.Namespace) -> int:
    """``--scenario all`` or a list: one ``calbench table`` per scenario into ``OUT/<scenario>``, then the suite
    report across them (:mod:`bench.sweeps.suite`). A scenario that fails is left out and named; the others complete."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.cli.estimates import suite_note
    from bench.cli.suite_estimate import announce_suite
    from bench.data.files import DataError
    from bench.data.scenarios import ScenarioError, scenarios, select
    from bench.sweeps.suite import build_suite_report, write_suite_manifest

    if args.diagnosis is not None or args.baseline is not None:
        raise ValueError("--diagnosis and --baseline belong to one data set; run them with one --scenario")
    chosen = select(args.scenario)
    method_list(args.methods)  # the settings every scenario shares are checked once, before any run
    first = argparse.Namespace(**{**vars(args), "scenario": chosen[0].name})
    scenario_of(first)
    stop_rule(first)
    parameter_selection(first)
    skipped = {s.name: "its data file is not found (set CALBENCH_DATA)" for s in scenarios().values()
               if args.scenario.strip() == "all" and not s.available()}
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = Path(args.out or DEFAULT_RESULTS / f"suite-{stamp}")
    estimates = announce_suite(args, chosen)  # the suite's line; none per scenario
    names, started = [s.name for s in chosen], time.perf_counter()
    done = []
    for index, scenario in enumerate(chosen):
        print(f"scenario {scenario.name}", file=sys.stderr)
        one = argparse.Namespace(**{**vars(args), "scenario": scenario.name, "out": out / scenario.name,
                                    "no_estimate": True, "progress_note": suite_note(
                                        estimates, names, index, time.perf_counter() - started)})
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


def _companion(args: argparse.Namespace, folder: Path, name: str, changes: dict, flags: list[str], what: str) -> None:
    """The same methods with ``changes`` to the table's arguments (``flags`` on its command line), the primary stop
    rule only and one seed per case, into ``folder/name``: a run folder of its own, resumable as the table is. One
    that cannot be run (a ``ValueError``: the data or the protocol's checks) is a warning, and the table goes on."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.summary import write_table6
    from bench.storage.errors import RunFolderError

    out = folder / name
    flags = [*flags, "--rankings", "", "--repeats", "1", "--out", str(out), "--resume"]
    companion = argparse.Namespace(**{**vars(args), **changes, "rankings": "", "repeats": 1, "out": out,
                                      "force": False, "force_foreign": False, "resume": True, "quiet": True,
                                      "argv": [*(a for a in args.argv if a not in ("--force", "--force-foreign")),
                                               *flags]})
    print(f"the same methods {what} into {out}", file=sys.stderr)
    try:
        run_methods(companion, method_list(args.methods), derive=write_table6)
    except ValueError as err:
        print(f"warning: no companion run in {name}/: {err}", file=sys.stderr)
        if not isinstance(err, RunFolderError):  # the data or the protocol refused it before any cell ran
            shutil.rmtree(folder / f".{name}.partial", ignore_errors=True)
    finally:  # its writer lock, in the table's own staging folder, which no other process writes
        (folder / f".{name}.lock").unlink(missing_ok=True)


def _sessions_companion(args: argparse.Namespace, folder: Path) -> None:
    """On data with measurement sessions, the same methods on cases whose validation rows come from sessions without
    training rows (``--split sessions``) into ``folder/sessions``: the table of such data reports both protocols
    (report.md, "Held-out sessions"), since a random-row case validates inside sessions whose offset and wrist
    angles its training rows share."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.protocols import SESSIONS_FOLDER, session_count

    sessions = session_count(json.loads((folder / "env.json").read_text()))
    if getattr(args, "split", "random") != "random" or sessions < 2 or not args.sessions:
        return
    _companion(args, folder, SESSIONS_FOLDER, {"split": "sessions"}, ["--split", "sessions"],
               f"with whole sessions held out ({sessions} sessions)")


def _wide_box_companion(args: argparse.Namespace, folder: Path) -> None:
    """Where the default box binds (:func:`bench.reporting.box.box_binds`: widened ×10 it gives a lower objective),
    the same methods in the box widened ×10 (``--box-scale 10``) into ``folder/wide-box``:
    report.md's "The box" flags a method whose rank changes with the box."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.box import WIDE_BOX_FOLDER, WIDE_BOX_SCALE, box_binds

    if not args.box_study or not box_binds(folder):
        return
    _companion(args, folder, WIDE_BOX_FOLDER, {"box_scale": WIDE_BOX_SCALE}, ["--box-scale", f"{WIDE_BOX_SCALE:g}"],
               f"in the box widened ×{WIDE_BOX_SCALE:g}, where the default box binds,")


def _robust_companion(args: argparse.Namespace, folder: Path) -> None:
    """On a scenario with gross errors (:attr:`bench.data.scenarios.Scenario.robust_loss`), a least-squares table's
    methods again with the scenario's robust loss (``--loss soft_l1 --loss-scale 3σ``) into ``folder/robust``, without
    the box study: report.md's "Robust fit" sets both losses side by side."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.data.scenarios import lookup
    from bench.reporting.robust import ROBUST_FOLDER

    name = getattr(args, "scenario", None)
    rule = None if name is None or args.loss != "linear" else lookup(name.strip()).robust_loss
    if rule is None:
        return
    loss, scale = rule
    _companion(args, folder, ROBUST_FOLDER, {"loss": loss, "loss_scale": scale, "box_study": False},
               ["--loss", loss, "--loss-scale", f"{scale:g}", "--no-box-study"],
               f"with the robust loss {loss} (scale {scale:g} mm, 3σ of the scenario's noise)")


def _table_one(args: argparse.Namespace, quiet_summary: bool = False) -> int:

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.processes import FigureWorkers

    scenario_of(args)
    copies = _adequacy_inputs(args)
    workers = FigureWorkers()  # they draw the figures and write the report (a run of 60 cells or more)
    log_y = True  # Fig. 4's axis, for the figures handed out early and the report alike (calbench report --linear-y)

    def on_raw(folder: Path) -> None:  # the raw files are written: the workers start on the report and figures
        for source, name in copies:
            shutil.copyfile(source, folder / name)
        _sessions_companion(args, folder)  # before the report, which puts them beside the table's own cases
        _wide_box_companion(args, folder)
        _robust_companion(args, folder)
        workers.submit(folder, log_y, report=(args.reference, args.table5_method))

    def derive(folder: Path) -> None:
        if workers.finished(folder, log_y):
            return
        # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
        from bench.reporting.report import (
            build_report,  # here: the cells start without the report's imports (scipy.stats)
        )

        build_report(folder, reference=args.reference, table5_method=args.table5_method, log_y=log_y,
                     workers=workers)  # table6.md and .csv among the tables

    def report_imports() -> tuple[str, ...]:  # what this process will need: nothing when the workers write it
        return () if workers.wanted else ("bench.reporting.report",)

    with workers:
        run_dir = run_methods(args, method_list(args.methods), derive=derive, on_plan=workers.start,
                              imports=report_imports, on_raw=on_raw)
    if run_dir is None:
        return INTERRUPTED
    if not quiet_summary:
        print((run_dir / "table6.md").read_text())
    print(f"report: {run_dir / 'report.md'}")
    return 0


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    run = sub.add_parser("run", help="run methods on random cases and write a run folder",
                         description="Run every method on every case; writes records.csv, params.csv, traces.csv, "
                                     "residuals.csv, cases.csv, env.json and table6.md into the run folder.")
    add_protocol(run, repeats=1)
    add_model_argument(run)
    add_selection_arguments(run)
    add_jobs(run)
    add_device_argument(run)
    run.add_argument("--methods", default="paper",
                     help="'paper' (M1-M9, default), 'all' (every registered method), or a comma list of "
                          "names/specs such as lm,amlm,lm>bipso,pso:swarm_size=50")
    run.set_defaults(handler=cmd_run)
    table = sub.add_parser("table", help="the paper's whole experiment: run, then Tables 5-7, Figs. 3-5, report.md",
                           description="Run the methods on the cases, then write Tables 5, 6, 7, the Friedman test, "
                                       "Figs. 3-5 (PNG and SVG) and report.md into the run folder.")
    add_protocol(table, suite=True, repeats=TABLE_REPEATS)
    add_model_argument(table)
    add_selection_arguments(table)
    add_jobs(table)
    add_device_argument(table)
    table.add_argument("--methods", default="paper", help="as for 'run' (default: paper, M1-M9)")
    table.add_argument("--rankings", default="relative,budget,budget-evals",
                       help="further stop rules every method also runs under, for the rankings beside the "
                            "main table (default: relative,budget,budget-evals; '' for none)")
    add_report_options(table)
    add_estimate_flag(table)
    table.add_argument("--no-sessions", dest="sessions", action="store_false",
                       help="on data with measurement sessions, do not also run the methods with whole sessions held "
                            "out (by default a random-row table does, into <out>/sessions, and report.md puts both "
                            "protocols side by side)")
    table.add_argument("--no-box-study", dest="box_study", action="store_false",
                       help="leave out the box study: by default each case's reference optimum is solved again in the "
                            "box widened x10, without bounds and on the identifiable subset, and where the box binds "
                            "the methods run again in the box x10 (into <out>/wide-box); report.md's 'The box' sets "
                            "them beside the default box and flags the methods whose rank changes")
    table.add_argument("--diagnosis", type=Path, default=None,
                       help="the diagnose.json of 'calbench diagnose' on these data, for report.md's Model adequacy "
                            "section (copied into the run folder)")
    table.add_argument("--baseline", type=Path, default=None,
                       help="a run folder of the same cases with the plain model, whose Table 6 report.md puts "
                            "beside this run's (its records.csv is copied in)")
    table.set_defaults(handler=cmd_table)
