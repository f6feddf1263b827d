"""The estimate of a suite (``calbench table --scenario all`` or a list): each scenario's stored timings
(:mod:`bench.cli.estimates`), summed. No torch at import."""

from __future__ import annotations

import argparse

from bench.cli.estimates import announce, companions_of, matching_reference, stored_seconds, wanted
from bench.cli.options import method_list, resolved_jobs, scenario_of


def suite_estimates(args: argparse.Namespace, chosen: list, jobs: int) -> dict[str, float | None]:
    """Scenario name → the stored-timings estimate of its table with ``args`` (``None`` where no reference run
    matches)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.protocol import Protocol, repeats_of

    rules = [args.stop, *(r.strip() for r in args.rankings.split(",") if r.strip() and r.strip() != args.stop)]
    methods = method_list(args.methods)
    found: dict[str, float | None] = {}
    for scenario in chosen:
        one = argparse.Namespace(**{**vars(args), "scenario": scenario.name})
        scenario_of(one)  # its cases, case size, train fraction and model where the flags leave them
        protocol = Protocol(cases=one.cases, case_size=one.case_size, train_fraction=one.train_fraction,
                            repeats=one.repeats)
        cells = [(m, r) for r in rules for m in methods for _ in range(repeats_of(m, protocol))]
        cells = (cells + [("before", rules[0])]) * one.cases
        ref = matching_reference((scenario.name,), one.model, one.params, rules)
        found[scenario.name] = None if ref is None else stored_seconds(ref, cells, protocol.n_train, one.cases, jobs,
                                                                       companions_of(one))
    return found


def announce_suite(args: argparse.Namespace, chosen: list) -> dict[str, float | None]:
    """Prints the suite's estimate (the sum of its scenarios'); returns them for the progress notes."""
    if not wanted(args):
        return {}
    jobs = resolved_jobs(args.jobs, args.threads)
    found = suite_estimates(args, chosen, jobs)
    known = [seconds for seconds in found.values() if seconds is not None]
    missing = [name for name, seconds in found.items() if seconds is None]
    left_out = f"; not counted, without stored timings: {', '.join(missing)}" if missing else ""
    if known:
        announce(sum(known), jobs, f"stored timings of each scenario's committed reference run under results/"
                                   f"reference, {len(known)} of {len(found)} scenarios, scaled by the cells, rows and "
                                   f"workers{left_out}")
    return found


__all__ = ["announce_suite", "suite_estimates"]
