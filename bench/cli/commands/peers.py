"""``calbench peers``: our methods against the library solvers a user would pick instead."""

from __future__ import annotations

import argparse
import json

from bench.cli.options import (
    add_protocol,
    progress_bar,
    session_of,
)


def cmd_peers(args: argparse.Namespace) -> int:

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.performance.peers import PEERS, run_peers, write_peers

    pairs = list(PEERS) if args.pairs == "all" else [p.strip() for p in args.pairs.split(",") if p.strip()]
    unknown = [p for p in pairs if p not in PEERS]
    if unknown:
        raise ValueError(f"unknown pair(s) {', '.join(unknown)}; pairs: {', '.join(PEERS)}")
    session = session_of(args, folder_prefix="peers-")
    bar, step = progress_bar(args, session.protocol.cases * len(pairs), f"peers {session.dataset.name}")
    frame = run_peers(session.dataset, session.protocol, pairs, on_step=step)
    bar.close()
    write_peers(frame, session.out)
    (session.out / "env.json").write_text(json.dumps(session.env(args.argv, pairs=pairs), indent=2) + "\n")
    print((session.out / "peers.md").read_text())
    print(f"peers folder: {session.out}")
    return 0


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    peers = sub.add_parser("peers", help="our methods against library solvers (scipy, pyswarms, pycma, filterpy)",
                           description="Solve the same cases with the libraries a user would pick instead "
                                       "(scipy.optimize.least_squares lm/trf, pyswarms, pycma, filterpy EKF/UKF) and "
                                       "write peers.csv, peers.md (time and validation RMSE side by side, ratios) and "
                                       "env.json. The optional libraries: pip install 'calbench[peers]'.")
    add_protocol(peers)
    peers.add_argument("--pairs", default="all", help="'all' (default) or a comma list of pair names")
    peers.set_defaults(handler=cmd_peers)
