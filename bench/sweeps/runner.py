"""``calbench sweep``: plan a sweep file's cells, run the missing ones, keep every finished one.

:func:`run_sweep` opens (or reopens) the sweep folder under its lock, writes the sweep file, the
parsed grid and the plan, skips every cell whose id is done already (in the store or
checkpointed), runs the others on the chosen backend (:mod:`bench.sweeps.executors`) with a progress
bar over the whole sweep, checkpoints each cell the moment it is back, and at the end merges
the checkpoints into the Parquet store (:mod:`bench.sweeps.store`). A sweep killed at any point
(SIGKILL included) resumes with the same command and computes each cell once.

:func:`estimate` (``--dry-run``) times one case of each method in this process (a stack of up to
:data:`PROBE_STACK` cells for a method that runs on stacks), on the grid's middle case size, and scales it
by each cell's training rows (the methods' cost grows about linearly with them), divided by the workers.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from bench.records import is_reported
from bench.storage.environment import environment, probing
from bench.storage.run_folder import RunFolderError, write_atomically
from bench.sweeps.cells import WorkUnit, run_unit, work_units
from bench.sweeps.executors import run_cells
from bench.sweeps.report import is_sweep_folder
from bench.sweeps.spec import BEFORE, KEY_COLUMNS, CellTask, SweepSpec, counts_by, plan_cells
from bench.sweeps.store import ENV, PLAN, SWEEP_FILE, SWEEP_JSON, SweepStore, write_json
from kinematics import robot_from_spec
from optimizers.interrupt import RunInterrupted, stop_on_signals

LOG = logging.getLogger(__name__)

@dataclass(frozen=True)
class SweepOutcome:
    """What one invocation did: cells planned, done before it, computed by it, failed among those."""

    planned: int
    done_before: int
    computed: int
    failed: int
    seconds: float
    interrupted: bool = False


def robot_of(spec: SweepSpec):

    return robot_from_spec(spec.robot_path or spec.robot)


def n_train(task: CellTask) -> int:
    return round(task.key.train_fraction * task.key.case_size)


@dataclass(frozen=True)
class Estimate:
    seconds: float  # wall time of the remaining cells on the workers
    probe_seconds: dict[str, float]  # method → seconds of its probe cell
    probe_rows: int  # training rows of the probe case


BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed} elapsed, {remaining} left, {rate_fmt}{postfix}]"
"""The bar's format, the remaining time (ETA) always in view (as :data:`bench.cli.progress.BAR_FORMAT`)."""

PROBE_STACK = 8
"""The cells of the stack :func:`estimate` times for a method that runs on stacks (per cell: a stack of the
sweep's, often larger, costs less per cell, so the estimate errs long)."""


def estimate(tasks: list[CellTask], workers: int) -> Estimate:
    """Times one work unit per method (and ``before``) of ``tasks`` (:func:`bench.sweeps.spec.work_units`: one cell, or
    a stack of at most :data:`PROBE_STACK`) in this process with one torch thread, without the optimum cache, on
    the grid's middle case size where one is left, and scales each cell by its training rows."""
    if not tasks:
        return Estimate(0.0, {}, 0)
    sizes = sorted({t.key.case_size for t in tasks})
    middle = sizes[len(sizes) // 2]
    probes: dict[str, WorkUnit] = {}
    for unit in sorted(work_units(tasks), key=lambda u: u[0].key.case_size != middle):  # the middle size first
        probes.setdefault(unit[0].key.method, unit[:PROBE_STACK])

    with probing():  # one thread, as the workers run; no optimum cache
        seconds = {}
        for method, unit in probes.items():
            started = time.perf_counter()
            run_unit(unit)
            per_cell = (time.perf_counter() - started) / len(unit)
            seconds[method] = per_cell * middle / unit[0].key.case_size  # per middle-size case
    rows = round(tasks[0].key.train_fraction * middle)
    fallback = statistics.median(seconds.values())
    total = sum(seconds.get(t.key.method, fallback) * n_train(t) / rows for t in tasks)
    return Estimate(total / max(workers, 1), seconds, rows)


@dataclass(frozen=True)
class StoredEstimate:
    """The cost of a sweep from its folder's finished cells' own ``seconds`` (what each cell took as it ran: better
    than a probe, which times other cells in another process)."""

    stored: int  # planned cells with a stored time
    cell_seconds: float  # the sum of those cells' stored seconds
    grid_cell_seconds: float  # every planned cell: stored, or its method's mean per training row where not
    remaining_cell_seconds: float  # the cells not done
    wall_factor: float  # wall seconds × workers per cell second, of the invocations that computed them (env.json)

    def wall(self, cell_seconds: float, workers: int) -> float:
        return cell_seconds * self.wall_factor / max(workers, 1)


def _stored_times(folder: Path) -> pd.DataFrame:
    """``cell, method, seconds`` of every finished cell of the sweep folder (the store and the checkpoints)."""
    frames = []
    path = folder / "store" / "records.parquet"
    if path.is_file():
        frames.append(pd.read_parquet(path, columns=["cell", "method", "seconds"]))
    rows = []
    for checkpoint in sorted((folder / "cells").glob("*.json")) if (folder / "cells").is_dir() else []:
        try:
            record = json.loads(checkpoint.read_text())["cell"]["record"]
            rows.append({"cell": checkpoint.stem, "method": record["method"], "seconds": record["seconds"]})
        except (OSError, ValueError, KeyError):
            continue
    frames.append(pd.DataFrame(rows, columns=["cell", "method", "seconds"]))
    return pd.concat(frames, ignore_index=True).drop_duplicates("cell")


def stored_estimate(folder: Path, tasks: list[CellTask]) -> StoredEstimate | None:
    """:class:`StoredEstimate` of ``tasks`` from ``folder``; ``None`` where it holds no finished cell of them."""
    times = _stored_times(folder) if folder.is_dir() else pd.DataFrame(columns=["cell", "method", "seconds"])
    seconds = dict(zip(times["cell"], times["seconds"].astype(float), strict=True))
    known = [t for t in tasks if t.key.cell in seconds]
    if not known:
        return None
    per_row: dict[str, list[float]] = {}
    for t in known:
        per_row.setdefault(t.key.method, []).append(seconds[t.key.cell] / max(n_train(t), 1))
    overall = statistics.mean(v for values in per_row.values() for v in values)
    guess = {t.key.cell: seconds.get(t.key.cell, statistics.mean(per_row.get(t.key.method, [overall])) * n_train(t))
             for t in tasks}
    stored = sum(seconds[t.key.cell] for t in known)
    try:
        runs = [i for i in json.loads((folder / ENV).read_text()).get("invocations", []) if i.get("computed")]
    except (OSError, ValueError):
        runs = []
    wall = sum(float(i["seconds"]) * int(i.get("workers", 1)) for i in runs)
    computed = sum(int(i["computed"]) for i in runs)
    factor = wall / (stored * computed / len(known)) if wall > 0 and stored > 0 else 1.0
    remaining = sum(guess[t.key.cell] for t in tasks if t.key.cell not in seconds)
    return StoredEstimate(len(known), stored, sum(guess.values()), remaining, factor)


def stored_text(guess: StoredEstimate, tasks: int, workers: int) -> str:
    """The dry run's lines of a sweep folder with finished cells."""
    return (f"estimate from the stored cells' own seconds (better than a probe: these very cells, timed as they ran): "
            f"a fresh run of all {tasks} cells about {_duration(guess.wall(guess.grid_cell_seconds, workers))} on "
            f"{workers} worker(s); the {tasks - guess.stored} remaining cells about "
            f"{_duration(guess.wall(guess.remaining_cell_seconds, workers))}\n"
            f"  (cell time {guess.cell_seconds:.1f} s stored for {guess.stored} cells, "
            f"{guess.grid_cell_seconds:.1f} s for the grid; × {guess.wall_factor:.2f} wall seconds × workers per cell "
            f"second, from this folder's env.json invocations)")


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def dry_run_text(spec: SweepSpec, tasks: list[CellTask], done: set[str], workers: int, probe: bool = True,
                 folder: Path | None = None) -> str:
    """What ``--dry-run`` prints: the grid, the cell count (done and remaining) and the time estimate: from the
    stored cells' own seconds where ``folder`` holds finished cells (:func:`stored_estimate`: a fresh run of the
    grid, and the remaining cells), else, with ``probe``, from a probe (:func:`estimate`)."""
    remaining = [t for t in tasks if t.key.cell not in done]
    methods = counts_by(tasks, "method")
    cases = methods.get(BEFORE, 0)
    repeated = [m for m, count in methods.items() if count > cases]
    repeats = (f" ({', '.join(repeated)} with {spec.repeats} repeats each)" if repeated else "")
    lines = [f"sweep {spec.name}: {len(tasks)} cells = {cases} cases × "
             f"({len(methods) - 1} methods + before){repeats}; {len(tasks) - len(remaining)} done, "
             f"{len(remaining)} to run",
             f"  data: {', '.join(s.name for s in spec.data)}; robot: {spec.robot}; models: {', '.join(spec.models)}",
             f"  case sizes: {', '.join(map(str, spec.case_sizes))}; train fractions: "
             f"{', '.join(f'{f:g}' for f in spec.train_fractions)}; noise (synthetic): "
             f"{', '.join(f'{n:g} mm' for n in spec.noise_levels)}; stop: {', '.join(s['rule'] for s in spec.stops)}",
             f"  seeds: {len(spec.seeds)} ({spec.seeds[0]}..{spec.seeds[-1]}), {spec.cases} case(s) each; methods: "
             f"{', '.join(m for m in methods if m != BEFORE)}"]
    stored = stored_estimate(folder, tasks) if folder is not None and len(remaining) < len(tasks) else None
    if stored is not None:
        lines.append(stored_text(stored, len(tasks), workers))
    elif probe and remaining:
        guess = estimate(remaining, workers)
        timed = ", ".join(f"{m} {s:.2f} s" for m, s in guess.probe_seconds.items())
        lines.append(f"estimate: about {_duration(guess.seconds)} on {workers} worker(s) (one case of each method, "
                     f"a stack of up to {PROBE_STACK} where it runs on stacks, timed here with {guess.probe_rows} "
                     f"training rows: {timed}; scaled by each cell's rows)")
    return "\n".join(lines)


def _write_plan(folder: Path, spec: SweepSpec, tasks: list[CellTask]) -> None:

    write_atomically(folder / SWEEP_FILE, spec.text.encode())
    write_json(folder / SWEEP_JSON, {"format": 1, "name": spec.name, "cells": len(tasks), "grid": spec.describe()})
    plan = pd.DataFrame([asdict(t.key) for t in tasks], columns=list(KEY_COLUMNS))
    temp = folder / f".{PLAN}.tmp"
    plan.to_parquet(temp, index=False, engine="pyarrow")
    os.replace(temp, folder / PLAN)


def _environment(folder: Path, argv: list[str], invocation: dict) -> dict:


    path = folder / ENV
    history = []
    if path.is_file():
        try:
            history = json.loads(path.read_text()).get("invocations", [])
        except ValueError:
            history = []
    # the workers' torch threads, not this (driver) process's
    return {**environment(argv), "threads": invocation["threads"], "invocations": [*history, invocation]}


def run_sweep(spec: SweepSpec, out: Path, argv: list[str], backend: str = "local", workers: int = 1,
              threads: int = 1, address: str | None = None, quiet: bool = False, timeout: float | None = 600.0,
              memory_bytes: int | None = None, device: str = "cpu") -> SweepOutcome:
    """Runs every cell of ``spec`` not done yet into the sweep folder ``out`` (the methods on ``device``, the
    records on the CPU: :func:`bench.experiment.cells.setup_case`); see the module docstring."""


    started = time.perf_counter()
    if out.is_dir() and any(p for p in out.iterdir() if not p.name.startswith(".")) and not is_sweep_folder(out):
        raise RunFolderError(f"--out {out} holds files that are not a calbench sweep; choose another --out")
    tasks = [replace(t, timeout=timeout, memory_bytes=memory_bytes, device=device)
             for t in plan_cells(spec, robot_of(spec))]
    with SweepStore(out) as store:
        _write_plan(store.folder, spec, tasks)
        done = store.done_ids()
        todo = [t for t in tasks if t.key.cell not in done]
        done_before = len(tasks) - len(todo)
        if done_before and not quiet:
            LOG.info("resuming: %d of %d cells are done", done_before, len(tasks))
        bar = tqdm(total=len(tasks), initial=done_before, unit="cell", desc=spec.name, disable=quiet,
                   smoothing=0.05, file=sys.stderr, bar_format=BAR_FORMAT,
                   dynamic_ncols=True)
        failed = computed = 0

        def on_done(key, cell) -> None:
            nonlocal failed, computed
            store.put(key, cell)
            computed += 1
            if not is_reported(cell.record):
                failed += 1
            bar.set_postfix_str(f"failed {failed}, remaining {len(todo) - computed}")
            bar.update()

        interrupted = False
        try:
            with stop_on_signals():
                run_cells(todo, on_done, backend, workers, threads, address)
        except RunInterrupted:
            interrupted = True
            # what the folder holds: the signal may land in on_done after the cell's file, before its count
            computed = len(store.done_ids() & {t.key.cell for t in todo})
        bar.close()
        invocation = {"started": datetime.now(timezone.utc).isoformat(timespec="seconds"), "backend": backend,
                      "workers": workers, "threads": threads, "address": address, "device": device,
                      "planned": len(tasks),
                      "done_before": done_before, "computed": computed, "failed": failed,
                      "seconds": time.perf_counter() - started, "interrupted": interrupted}
        write_json(store.folder / ENV, _environment(store.folder, argv, invocation))
        if not interrupted:
            store.compact()
    return SweepOutcome(len(tasks), done_before, computed, failed, time.perf_counter() - started, interrupted)
