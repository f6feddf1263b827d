"""Two checkouts of calbench side by side: one calbench command in each, alternately, timed by CPU and wall seconds.

How the README's speed figures against another commit are measured (e.g. the C paths of 80cdcd4, in a worktree
made with ``git worktree add ../base 80cdcd4``)::

    python -m bench.performance.side_by_side --base ../base --rounds 2 \\
        --args "table --data ../shared/data/robotcali/RobotCali-new.xlsx --out {out} --force --quiet \\
                --rankings relative,budget --repeats 1" \\
        --base-args "table --data ../shared/data/robotcali/RobotCali-new.xlsx --out {out} --force --quiet"

Each run is ``python -m bench <args>`` in the checkout's folder with ``PYTHONPATH`` set to it (so each runs its own
code, whatever is installed), ``{out}`` replaced by a fresh folder of its own (removed first). Rounds alternate
base, then this checkout, so that a machine's drift (other work, its temperature) falls on both alike. A run's CPU
seconds are the user and system time of the command and every process it waited for (``RUSAGE_CHILDREN``), its
wall seconds the time it took. The summary (one JSON object on stdout, a line per run on stderr) gives each side's
median and the median of the per-round ratios (this checkout over the base). Timings on a shared machine are noisy:
compare ratios measured in one call, not seconds across calls.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

SIDES = ("base", "this")


@dataclass(frozen=True)
class TimedRun:
    """One run of one side: its round, CPU and wall seconds and exit status."""

    side: str
    round: int
    cpu_seconds: float
    wall_seconds: float
    returncode: int


def timed_run(checkout: Path, args: list[str], side: str, round_: int) -> tuple[TimedRun, str]:
    """``python -m bench <args>`` in ``checkout`` (its own code on ``PYTHONPATH``) with ``{out}`` a fresh folder:
    the run and the tail of its error output."""
    out = Path(tempfile.gettempdir()) / f"calbench-side-by-side-{side}-{os.getpid()}"
    shutil.rmtree(out, ignore_errors=True)
    command = [sys.executable, "-m", "bench", *(arg.replace("{out}", str(out)) for arg in args)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(command, cwd=checkout, env={**os.environ, "PYTHONPATH": str(checkout)},
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    shutil.rmtree(out, ignore_errors=True)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return TimedRun(side, round_, cpu, wall, done.returncode), done.stderr[-2000:]


def summary(runs: list[TimedRun]) -> dict:
    """Each side's median CPU and wall seconds and the median over the rounds of this side's over the base's."""
    by_side = {side: [run for run in runs if run.side == side] for side in SIDES}
    out: dict = {"runs": [asdict(run) for run in runs]}
    for side, own in by_side.items():
        out[side] = {"cpu_seconds": statistics.median(r.cpu_seconds for r in own),
                     "wall_seconds": statistics.median(r.wall_seconds for r in own)}
    pairs = list(zip(by_side["base"], by_side["this"]))
    out["ratio"] = {key: statistics.median(getattr(mine, key) / getattr(base, key) for base, mine in pairs)
                    for key in ("cpu_seconds", "wall_seconds")}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.performance.side_by_side",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, type=Path, help="the other checkout (a worktree of another commit)")
    parser.add_argument("--this", type=Path, default=Path(__file__).resolve().parents[2],
                        help="this checkout (default: the one this file is in)")
    parser.add_argument("--args", required=True,
                        help="the calbench arguments, one string ({out}: a fresh folder; --args='--x ...' when it "
                             "starts with a dash)")
    parser.add_argument("--base-args", default=None, help="the base's arguments where they differ (default: --args)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds: the base, then this (default: 2)")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    for label, folder in (("--base", args.base), ("--this", args.this)):
        if not (folder / "bench" / "__main__.py").is_file():
            parser.error(f"{label} {folder} is not a calbench checkout (no bench/__main__.py)")
    sides = {"base": (args.base.resolve(), shlex.split(args.base_args or args.args)),
             "this": (args.this.resolve(), shlex.split(args.args))}
    runs = []
    for round_ in range(args.rounds):
        for side in SIDES:
            checkout, side_args = sides[side]
            run, err = timed_run(checkout, side_args, side, round_)
            if run.returncode != 0:
                sys.stderr.write(f"side_by_side: the {side} run failed (exit {run.returncode}):\n{err}\n")
                return 1
            sys.stderr.write(f"round {round_} {side}: cpu {run.cpu_seconds:.1f} s, wall {run.wall_seconds:.1f} s\n")
            runs.append(run)
    sys.stdout.write(json.dumps(summary(runs), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
