"""``calbench scenarios`` and ``calbench methods``: what is registered."""

from __future__ import annotations

import argparse


def cmd_scenarios(args: argparse.Namespace) -> int:
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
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
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from optimizers import available, describe, paper_methods

    names = paper_methods() + sorted(set(available()) - set(paper_methods()))
    width = max(len(n) for n in names)
    for name in names:
        paper_id = getattr(available()[name], "paper_id", None) or ""
        print(f"{name:<{width}}  {paper_id:<3}  {describe(name)}")
    print("\ncombine any two as 'first>second' (e.g. --methods 'lm>bipso', quoted for the shell); "
          "set hyper-parameters as 'name:key=value,...'")
    return 0


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    listing = sub.add_parser("scenarios", help="list the registered benchmark scenarios, one line each")
    listing.set_defaults(handler=cmd_scenarios)
    methods = sub.add_parser("methods", help="list the registered methods")
    methods.set_defaults(handler=cmd_methods)
