"""Cost up front: one ``estimate:`` line on stderr before a long command starts its work.

Each command says where its number comes from:

* ``table`` (one scenario or data file, any ``--model``): **stored timings** where a committed reference run
  (``results/reference/**``) ran the same data, model and parameter selection: its wall time (``env.json``'s
  ``seconds``, and its companion runs' where this table runs them too), scaled by this run's work over the
  reference's (the reference's mean seconds per cell of each method and stop rule, summed over the cells to run,
  times the training rows) and by the workers. Otherwise a **probe**: one case of each method under the primary
  rule, timed here, within :data:`PROBE_BUDGET_S` (the methods not timed by then count at the median), scaled by the
  cells to run (the box study, the companion runs and the report are not in it, and the line says so);
* ``table --scenario all`` (a suite): the stored timings of each scenario, summed (no probe: one would have to load
  every scenario's data; :mod:`bench.cli.suite_estimate`);
* ``diagnose``: a probe, one fit of each candidate model on one case's training rows (within the same budget; the
  candidates not timed by then count at the slowest one's time), times the fits each candidate gets (all rows, the
  folds, the cases);
* ``sweep``: :func:`bench.sweeps.runner.estimate` (a probe), or the stored cells' own seconds where the sweep folder
  holds finished cells (:func:`bench.sweeps.runner.stored_estimate`).

The line is printed only where the estimate is at least :data:`ESTIMATE_AFTER_S` (a minute; the environment
variable ``CALBENCH_ESTIMATE_AFTER`` sets another number of seconds, 0 for always), and never with ``--quiet`` or
``--no-estimate``. Nothing here writes a file: a probe runs its cells without the run folder and without the optimum
cache, so the records are the same with and without it. No torch at import (``--help``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

ESTIMATE_AFTER_S = 60.0
"""The shortest estimate that is printed (seconds): a command expected to end within a minute goes without one."""
THRESHOLD_VARIABLE = "CALBENCH_ESTIMATE_AFTER"
PROBE_BUDGET_S = 3.0
"""What a probe may spend (seconds): it stops timing once it has, and what it did not time counts at the median."""
REFERENCE = Path(__file__).resolve().parents[2] / "results" / "reference"
COMPANIONS = ("sessions", "wide-box", "robust")  # the companion run folders of a table (bench.cli.commands.run_table)


def add_estimate_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-estimate", action="store_true",
                        help="do not print the 'estimate:' line before the work starts (it is printed where the "
                             "estimate is a minute or more, from stored timings or a probe of a few seconds; "
                             "--quiet leaves it out too)")


def threshold() -> float:
    try:
        return float(os.environ.get(THRESHOLD_VARIABLE, ESTIMATE_AFTER_S))
    except ValueError:
        return ESTIMATE_AFTER_S


def wanted(args: argparse.Namespace) -> bool:
    """Whether ``args`` let an estimate be made at all (a probe costs seconds: none where the line cannot show)."""
    return not getattr(args, "quiet", False) and not getattr(args, "no_estimate", False)


def duration(seconds: float) -> str:
    if seconds < 9.95:
        return f"{seconds:.2g} s"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def announce(seconds: float, workers: int, source: str) -> None:
    """Prints ``estimate: about … on N worker(s) (source)`` to stderr where ``seconds`` reaches :func:`threshold`."""
    if math.isfinite(seconds) and seconds >= threshold():
        print(f"estimate: about {duration(seconds)} on {workers} worker(s) ({source})", file=sys.stderr)


def timed(items: Iterable[str], run: Callable[[str], object], budget: float = PROBE_BUDGET_S) -> dict[str, float]:
    """Seconds of ``run(item)`` for each item in turn until ``budget`` is spent (at least one item is timed)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.storage.environment import probing

    seconds: dict[str, float] = {}
    started = time.perf_counter()
    with probing():
        for item in items:
            if seconds and time.perf_counter() - started > budget:
                break
            begin = time.perf_counter()
            run(item)
            seconds[item] = time.perf_counter() - begin
    return seconds


# --- stored timings: the committed reference runs ----------------------------------------------------------------

@dataclass(frozen=True)
class Reference:
    folder: Path
    env: dict
    per_cell: dict[tuple[str, str], float]  # (method, stop rule) → mean seconds of its cells
    cells: tuple[tuple[str, str], ...]  # (method, stop rule) of every record
    companions: dict[str, float]  # companion folder → its wall seconds

    @property
    def n_train(self) -> int:
        return int(self.env["split"]["train"])

    def cell_seconds(self, method: str, rule: str) -> float:
        """The mean seconds of ``method``'s cells under ``rule``; else under any rule; else the median method's."""
        if (method, rule) in self.per_cell:
            return self.per_cell[method, rule]
        mine = [s for (m, _), s in self.per_cell.items() if m == method]
        return statistics.mean(mine) if mine else statistics.median(self.per_cell.values())

    def work(self, cells: Iterable[tuple[str, str]]) -> float:
        return sum(self.cell_seconds(method, rule) for method, rule in cells)


def _records(folder: Path) -> list[tuple[str, str, float]]:
    with open(folder / "records.csv", newline="") as handle:
        return [(row["method"], row["stop_rule"], float(row["seconds"] or 0.0)) for row in csv.DictReader(handle)]


def _reference(folder: Path) -> Reference | None:
    try:
        env = json.loads((folder / "env.json").read_text())
        rows = _records(folder)
        companions = {name: float(json.loads((folder / name / "env.json").read_text())["seconds"])
                      for name in COMPANIONS if (folder / name / "env.json").is_file()}
        float(env["seconds"]), env["split"]["train"], env["data"]["name"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    sums: dict[tuple[str, str], list[float]] = {}
    for method, rule, seconds in rows:
        sums.setdefault((method, rule), []).append(seconds)
    per_cell = {key: statistics.mean(values) for key, values in sums.items()}
    if not per_cell or sum(per_cell.values()) <= 0:
        return None
    return Reference(folder, env, per_cell, tuple((m, r) for m, r, _ in rows), companions)


@lru_cache(maxsize=4)
def references(root: Path = REFERENCE) -> tuple[Reference, ...]:
    """Every committed table run under ``root`` (a folder with records.csv and env.json that is not a companion)."""
    found = []
    for env in sorted(root.rglob("env.json")) if root.is_dir() else []:
        folder = env.parent
        if (folder.parent / "env.json").is_file() or not (folder / "records.csv").is_file():
            continue  # a companion run, inside its table's folder; or no records (diagnose)
        reference = _reference(folder)
        if reference is not None:
            found.append(reference)
    return tuple(found)


def matching_reference(names: Iterable[str], model: str, params: str, rules: Iterable[str]) -> Reference | None:
    """The reference run of the same data (by name or folder), model and ``--params`` that holds the most of
    ``rules``, then the most records; ``None`` where none does."""
    wanted_names = {name.lower() for name in names if name}
    rules = set(rules)
    fits = [ref for ref in references()
            if wanted_names & {str(ref.env["data"]["name"]).lower(), ref.folder.name.lower()}
            and ref.env.get("model", "cable") == model and ref.env.get("params", {}).get("params", "all") == params]
    if not fits:
        return None
    return max(fits, key=lambda ref: (len(rules & {rule for _, rule in ref.per_cell}), len(ref.cells)))


def stored_seconds(ref: Reference, cells: list[tuple[str, str]], n_train: int, cases: int, jobs: int,
                   companions: Iterable[str]) -> float:
    """Wall seconds of ``cells`` ((method, rule) each) on ``jobs`` workers from ``ref``: its wall time scaled by the
    work (:meth:`Reference.work`) and the training rows, plus its ``companions`` that this run runs too, scaled by
    the cases and rows."""
    rows = n_train / ref.n_train
    workers = int(ref.env.get("jobs") or 1) / max(jobs, 1)
    main = float(ref.env["seconds"]) * ref.work(cells) / ref.work(ref.cells) * rows * workers
    again = sum(ref.companions.get(name, 0.0) for name in companions) * cases / int(ref.env["cases"]) * rows * workers
    return main + again


def stored_source(ref: Reference, cells: int) -> str:
    return (f"stored timings of {cells} cells from {ref.folder.relative_to(REFERENCE.parent.parent)}, "
            f"{float(ref.env['seconds']):.0f} s for {len(ref.cells)} cells on {ref.env.get('jobs', 1)} worker(s), "
            f"scaled by the cells, rows and workers")


def companions_of(args: argparse.Namespace) -> list[str]:
    """The companion runs a table with ``args`` runs where its data call for them (``run`` runs none)."""
    table = hasattr(args, "box_study")
    return [name for name, on in (("sessions", table and getattr(args, "sessions", False)
                                   and getattr(args, "split", "random") == "random"),
                                  ("wide-box", table and getattr(args, "box_study", False)),
                                  ("robust", table and getattr(args, "loss", "linear") == "linear")) if on]


# --- the commands ---------------------------------------------------------------------------------------------

def announce_table(args: argparse.Namespace, session, plan, todo: list, jobs: int, limits) -> None:
    """The estimate of a table (or ``run``) about to compute the cells ``todo`` (``(case, method, rule, repeat)``
    of ``plan``'s): stored timings where a reference run matches, else a probe (module docstring)."""
    if not wanted(args) or not todo:
        return
    protocol = session.protocol
    cells = [(method, rule) for _, method, rule, _ in todo]
    ref = matching_reference((getattr(args, "scenario", None) or "", session.dataset.name), protocol.model,
                             protocol.params.describe()["params"], (rule.rule for rule in protocol.stops))
    if ref is not None:
        seconds = stored_seconds(ref, cells, protocol.n_train, protocol.cases, jobs, companions_of(args))
        announce(seconds, jobs, stored_source(ref, len(cells)))
        return
    probe = probe_methods(session, list(plan.methods), limits)
    fallback = statistics.median(probe.values())
    seconds = sum(probe.get(method, fallback) for method, _ in cells if method != "before") / max(jobs, 1)
    times = ", ".join(f"{method} {s:.2f} s" for method, s in probe.items())
    announce(seconds, jobs, f"from a probe of one case of {len(probe)} of {len(plan.methods)} methods here: {times}; "
                            f"no stored timings of these data and model; the {len(cells)} cells only, the box "
                            f"study, companion runs and report come on top")


def probe_methods(session, methods: list[str], limits) -> dict[str, float]:
    """Seconds of one cell of each method (in turn, within :data:`PROBE_BUDGET_S`) on the protocol's first case
    under its primary rule, in this process, into no run folder."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.harness import run_cells
    from bench.experiment.protocol import make_cases

    dataset = session.dataset
    protocol = replace(session.protocol, cases=1, rankings=(), repeats=1, box_study=False)
    case = make_cases(len(dataset), protocol, dataset.groups)[0]
    return timed(methods, lambda method: run_cells(dataset, [(case, 0)], method, (protocol.stop,), protocol, limits))


def suite_note(estimates: dict[str, float | None], names: list[str], index: int, elapsed: float) -> str:
    """What the progress bar of the suite's ``index``-th scenario (of ``names``) adds to its label: its place and
    the suite's remaining time after it (the stored estimates of the rest, corrected by how the scenarios done so far
    went against theirs)."""
    place = f" [{index + 1}/{len(names)}"
    known = {name: s for name, s in estimates.items() if s is not None}
    if not estimates or len(known) < len(names):
        return place + "]"
    done, later = sum(known[n] for n in names[:index]), sum(known[n] for n in names[index + 1:])
    ratio = elapsed / done if index and done > 0 else 1.0
    return place + (f"; the suite ~{duration(ratio * later)} after this one]" if index + 1 < len(names) else
                    ", the last]")


def announce_diagnose(args: argparse.Namespace, dataset, candidates: tuple[str, ...]) -> None:
    """The estimate of ``calbench diagnose``: a probe (module docstring)."""
    if not wanted(args):
        return
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.case_models import case_models
    from bench.tasks.diagnose import BASE_MODEL, PROTOCOL_CASES, fit, paper_cases

    case = paper_cases(dataset, args.seed)[0]
    specs = list(dict.fromkeys((BASE_MODEL, *candidates)))
    probe = timed(specs, lambda spec: fit(case_models(dataset, case.train, case.validation, spec)[0]))
    sessions = len(set(dataset.groups)) if dataset.groups else 0
    grouped = min(args.folds, sessions) if sessions >= 2 else 0
    fits = 1 + args.folds + grouped + PROTOCOL_CASES * (2 if sessions >= 2 else 1)
    fallback = max(probe.values())  # the candidates left untimed are the larger combinations, at the end
    seconds = sum(probe.get(spec, fallback) for spec in specs) * fits
    times = ", ".join(f"{spec} {s:.2f} s" for spec, s in probe.items())
    announce(seconds, 1, f"from a probe: one fit of {len(probe)} of {len(specs)} candidate models on one case's "
                         f"{len(case.train)} training rows here ({times}), times the {fits} fits of each: all rows, "
                         f"the folds and the cases")


__all__ = ["announce", "announce_diagnose", "announce_table", "companions_of", "duration", "matching_reference",
           "references", "stored_seconds", "suite_note", "timed", "wanted"]
