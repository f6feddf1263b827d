"""The run folder: written atomically, checkpointed cell by cell, resumable, validated on read.

A run folder ``OUT`` is only ever replaced whole. A run writes into the staging folder
``.OUT.partial`` beside it; each finished cell (one method, or the ``before`` baseline, on
one case; :class:`~bench.records.Cell`) is checkpointed there at once as
``cells/<case>-<digest of the method>.json``. When every cell is done, the raw files, the
derived tables and the manifest ``run.json`` are written into the staging folder, which
then takes ``OUT``'s place in one ``rename`` (Linux ``renameat2(RENAME_EXCHANGE)`` when
``OUT`` already holds a run, so at every instant ``OUT`` is either the previous complete run
or the new complete run). ``.OUT.lock`` (``flock``) keeps a second writer out.

Files of a complete folder (CSV with a header; lengths mm, angles degrees; columns from
the record types of :mod:`bench.records`): ``records.csv``, ``params.csv``, ``traces.csv``,
``residuals.csv``, ``cases.csv``, ``env.json`` (protocol, data, versions, threads, seed,
commit, command) and ``run.json``: the expected methods × cases, the protocol fingerprint
a resumed run must match, and the sha256, size and row count of every file.

:func:`validate_run` checks a folder against its manifest (checksums, one record per
expected method × case, statuses from the fixed vocabulary, finite non-negative metrics,
params/traces/residuals/cases rows that go with the records); ``report`` refuses a folder
that fails unless told to report what is there.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench.records import (
    BEFORE,
    NON_NEGATIVE,
    RECORD_KINDS,
    RECORD_STATUSES,
    REPORTED_STATUSES,
    Cell,
    CellKey,
    cell_key,
    checked_cell,
    frames,
    read_raw,
)
from bench.storage.errors import RunFolderError
from bench.storage.foreign import CELLS, MANIFEST, is_run_folder, refuse_foreign
from bench.storage.locks import refuse_link, release_lock, writer_lock

FORMAT = 1
RAW_FILES = tuple(f"{name}.csv" for name in RECORD_KINDS) + ("env.json",)
MIN_FREE_BYTES = 64 * 2**20  # refuse to start a run with less free space than this beside --out
METRICS = ("rmse", "mae", "std", "max", "train_rmse")


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


FILE_MODE = 0o666 & ~_umask()  # what open() would have given the file


def write_atomically(path: Path, data: bytes, durable: bool = True) -> None:
    """``path`` holds either its old content or ``data``, never a part (temp file, fsync, rename). ``durable=False``
    leaves out the fsync: still whole or absent for a killed process (the kernel holds the data), but a crash of the
    machine may lose the file or leave it garbled (for a file that is cheap to make again and checked when read)."""
    handle, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(handle, FILE_MODE)
        with os.fdopen(handle, "wb") as out:
            out.write(data)
            out.flush()
            if durable:
                os.fsync(out.fileno())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def _method_digest(method: str) -> str:
    return hashlib.sha256(method.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class CellStore:
    """The checkpoints of a run: one JSON file per finished cell (picklable, so worker
    processes write their cells themselves and a killed run keeps every finished one).
    JSON keeps float64 exactly (``repr`` round-trips), so a resumed run assembles the same
    records as an uninterrupted one.

    A checkpoint is written whole or not at all, but not forced to the disk (``durable=False``): a killed or
    interrupted run keeps every finished cell, and a crash of the machine may lose the cells of its last seconds
    or garble one, which ``--resume`` then computes again (:meth:`read_back`). The fsync per cell cost
    0.3–0.7 s of the workers' time in a ``calbench table`` (1–2.5 ms a cell on this machine's disk), for cells of
    about 20 ms each. The raw files and ``run.json``, the result, are forced to the disk."""

    directory: Path

    def path(self, case: int, method: str, rule: str, repeat: int = 0) -> Path:
        again = f"-r{repeat}" if repeat else ""  # repeat 0 keeps the name of a checkpoint written before --repeats
        return self.directory / f"case{case:05d}-{rule}-{_method_digest(method)}{again}.json"

    def done(self, case: int, method: str, rule: str, repeat: int = 0) -> bool:
        return self.path(case, method, rule, repeat).is_file()

    def put(self, cell: Cell) -> None:
        record = cell.record
        doc = {"method": record.method, "case": record.case, "stop_rule": record.stop_rule, "repeat": record.repeat,
               "cell": cell.to_json()}
        write_atomically(self.path(*cell_key(record)), json.dumps(doc).encode(), durable=False)

    def get(self, case: int, method: str, rule: str, repeat: int = 0) -> Cell:
        path = self.path(case, method, rule, repeat)
        try:
            doc = json.loads(path.read_text())
            if (doc["method"], doc["case"], doc["stop_rule"], doc.get("repeat", 0)) != (method, case, rule, repeat):
                raise ValueError(f"holds {doc['method']!r} case {doc['case']} under {doc['stop_rule']}, "
                                 f"repeat {doc.get('repeat', 0)}")
            return Cell.from_json(doc["cell"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise RunFolderError(f"{path}: unreadable checkpoint of {method} case {case} ({err}); "
                                 f"delete it and --resume to compute that cell again") from None

    def count(self, plan: Plan) -> int:
        return sum(self.done(*cell) for cell in plan.cells)

    def read_back(self, plan: Plan) -> tuple[list[Cell], list[Path]]:
        """The checkpointed cells of ``plan`` that read back, and the checkpoints that do not (what a crash of the
        machine may leave, :class:`CellStore`), which are removed so that their cells are computed again."""
        cells, discarded = [], []
        for cell in plan.cells:
            if self.done(*cell):
                try:
                    cells.append(self.get(*cell))
                except RunFolderError:
                    path = self.path(*cell)
                    path.unlink()
                    discarded.append(path)
        return cells, discarded


@dataclass(frozen=True)
class Plan:
    """What a run is to compute: the methods (labels as given, ``before`` not included), the
    case indices, the stop rules (the primary one first), the fingerprint (data, robot,
    protocol) a resumed run must match, and the ``repeats`` (seeds per case) of the ``repeated`` methods (the
    stochastic ones; the others run once)."""

    methods: tuple[str, ...]
    cases: tuple[int, ...]
    fingerprint: dict
    rules: tuple[str, ...] = ("paper",)
    repeats: int = 1
    repeated: tuple[str, ...] = ()

    @property
    def cells(self) -> list[CellKey]:
        """``(case, method, stop rule, repeat)`` of every cell, in the order the raw files list them."""
        return [cell for case in self.cases
                for cell in [(case, BEFORE, self.rules[0], 0)]
                + [(case, method, rule, repeat) for rule in self.rules for method in self.methods
                   for repeat in range(self.repeats if method in self.repeated else 1)]]

    def to_json(self) -> dict:
        again = {"repeats": self.repeats, "repeated": list(self.repeated)} if self.repeats > 1 else {}
        return {"methods": list(self.methods), "cases": list(self.cases), "rules": list(self.rules),
                "fingerprint": self.fingerprint, **again}


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    notes = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            notes += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            notes.append(f"{prefix}{key}: {a!r} then, {b!r} now")
    return notes


def _planned(manifest: dict, plan: Plan) -> dict:
    """The entries of a manifest that describe a plan (compared with ``plan.to_json()``)."""
    return {key: manifest.get(key) for key in plan.to_json()}


def out_folder(target: Path) -> Path:
    """``--out`` as an absolute path (not resolved: a linked folder stays where the link is); a
    :class:`RunFolderError` where it has no name of its own to put ``.NAME.lock`` and ``.NAME.partial`` beside
    it, inside its parent: a filesystem root, or a path that ends in ``..``."""
    folder = Path(target).absolute()
    if folder.name in ("", ".", ".."):
        what = "a filesystem root" if not folder.name else f"a path that ends in {folder.name!r}"
        raise RunFolderError(f"--out {target} is {what}; calbench writes .NAME.lock and .NAME.partial beside --out, "
                             f"in its parent folder, so give a folder with a name of its own, such as results/run")
    return folder


def _exchange(a: Path, b: Path) -> bool:
    """Swaps two directories in one step (Linux ``renameat2``); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(b))


class RunFolder:
    """One run folder being written: staging, lock, checkpoints, the final swap.

    Use: ``open(plan)`` (checks, lock, staging), run the cells into :attr:`store`, then
    ``commit(env, derive)``; ``close()`` releases the lock (a context manager does both)."""

    def __init__(self, target: Path) -> None:
        self.target = out_folder(target)  # absolute: a plug-in that changes the working directory moves nothing
        self.staging = self.beside("partial")
        self.lock_path = self.beside("lock")
        self.store = CellStore(self.staging / CELLS)
        self._lock: int | None = None
        self.resumed: list[Cell] = []  # the cells a resume read back, taken as they are at the commit
        self.discarded: list[Path] = []  # unreadable checkpoints a resume computes again
        self.already_complete = False
        self.force_foreign = False

    @property
    def resumed_cells(self) -> int:
        """How many cells a resume found done."""
        return len(self.resumed)

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- opening ---------------------------------------------------------------------------

    def beside(self, suffix: str) -> Path:
        """``.NAME.<suffix>`` beside the target: the staging folder ``partial``, a rebuild's copy, a swap's ``old``."""
        return self.target.parent / f".{self.target.name}.{suffix}"

    def lock(self) -> None:
        """Takes the writer's lock (before any other check, so two writers cannot both pass them), then refuses a
        staging folder (or a rebuild's or a swap's) that is a symbolic link: calbench removes them whole."""
        self._lock = writer_lock(self.lock_path, self.target)
        try:
            for path in (self.staging, self.beside("rebuild"), self.beside("old")):
                refuse_link(path)
        except RunFolderError:
            self.close()
            raise

    def open(self, plan: Plan, force: bool = False, resume: bool = False, force_foreign: bool = False) -> None:
        """Checks and prepares the staging folder for ``plan``; raises :class:`RunFolderError`
        before any computation if the folder cannot or must not be written. ``force`` replaces a run in the target
        and discards an interrupted one; either holding files calbench did not write (:mod:`bench.storage.foreign`)
        is refused unless ``force_foreign`` (which implies ``force``) says to remove them too."""
        force = force or force_foreign
        self.force_foreign = force_foreign
        self.lock()
        if self.target.is_dir() and any(self.target.iterdir()):
            if not is_run_folder(self.target):
                raise RunFolderError(f"--out {self.target} holds files that are not a calbench run; "
                                     f"choose another --out (--force replaces run folders only)")
            if resume and self._holds_complete(self.target, plan):
                self.already_complete = True
                return
            if not force:
                raise RunFolderError(f"--out {self.target} holds a run already; pass --force to replace it "
                                     f"(it stays intact until the new run is complete) or choose another --out")
            refuse_foreign(self.target, f"--out {self.target}", force_foreign)
        if self.staging.exists():
            if resume and self._holds_complete(self.staging, plan):  # killed between its last write and the swap
                self.swap_in()
                self.already_complete = True
                return
            if resume:
                self._check_resumable(plan)
                if (self.staging / CELLS).is_dir():
                    self.resumed, self.discarded = self.store.read_back(plan)
            elif force:
                refuse_foreign(self.staging, f"the interrupted run {self.staging}", force_foreign)
                shutil.rmtree(self.staging)
            else:
                raise RunFolderError(f"an interrupted run into {self.target} is kept in {self.staging}; continue it "
                                     f"with --resume (the same command) or discard it with --force")
        self._check_free_space()
        try:
            (self.staging / CELLS).mkdir(parents=True, exist_ok=True)
            write_atomically(self.staging / MANIFEST, _json({"format": FORMAT, "complete": False,
                                                              **plan.to_json()}))
        except OSError as err:
            raise RunFolderError(f"cannot write the run folder {self.staging}: {err.strerror or err}") from None

    @staticmethod
    def _holds_complete(folder: Path, plan: Plan) -> bool:
        """``folder`` holds a complete run of ``plan`` (by its ``run.json``)."""
        try:
            manifest = json.loads((folder / MANIFEST).read_text())
        except (OSError, ValueError):
            return False
        return manifest.get("complete") is True and _planned(manifest, plan) == plan.to_json()

    def _check_resumable(self, plan: Plan) -> None:
        try:
            manifest = json.loads((self.staging / MANIFEST).read_text())
        except (OSError, ValueError) as err:
            if not any((self.staging / CELLS).glob("*.json")):  # killed while starting: nothing to keep
                refuse_foreign(self.staging, f"the interrupted run {self.staging}", self.force_foreign)
                shutil.rmtree(self.staging)
                return
            raise RunFolderError(f"{self.staging}: no readable {MANIFEST} ({err}); discard it with --force") from None
        notes = _differences(_planned(manifest, plan), plan.to_json())
        if notes:
            raise RunFolderError(f"--resume: the interrupted run in {self.staging} was started with other settings "
                                 f"({'; '.join(notes[:4])}); run the same command, or discard it with --force")

    def _check_free_space(self) -> None:
        try:
            stats = os.statvfs(self.target.parent)
        except OSError:
            return
        free = stats.f_bavail * stats.f_frsize
        if free < MIN_FREE_BYTES:
            raise RunFolderError(f"only {free / 2**20:.0f} MiB free beside --out {self.target}; a run needs at least "
                                 f"{MIN_FREE_BYTES / 2**20:.0f} MiB")

    # --- committing ------------------------------------------------------------------------

    def commit(self, plan: Plan, env: dict, derive: Callable[[Path], None] | None = None,
               on_raw: Callable[[Path], None] | None = None, computed: Sequence[Cell] = ()) -> Path:
        """Assembles the checkpoints of ``plan`` into the raw files, lets ``derive(staging)`` write
        the derived files (tables, figures), writes ``run.json`` and swaps the folder into place.
        ``on_raw(staging)`` hears of the raw files as soon as they are written, before they are validated (to
        start drawing figures from them: a folder that fails validation is never swapped in). ``computed``: the
        cells this process computed or received since the run started, which are their checkpoints' content (JSON
        keeps every double) and are taken as they are instead of read back, as are those a resume read back when the
        folder was opened; any other is read from its checkpoint."""
        missing = [cell for cell in plan.cells if not self.store.done(*cell)]
        if missing:
            raise RunFolderError(f"{len(missing)} cells are not computed yet (first: {missing[0][1]} case "
                                 f"{missing[0][0]}); --resume computes them")
        known = {cell_key(cell.record): cell
                 for cell in (*self.resumed, *computed)}
        cells = [checked_cell(known[cell] if cell in known else self.store.get(*cell)) for cell in plan.cells]
        write_raw(self.staging, cells, env)
        if on_raw is not None:
            on_raw(self.staging)
        write_manifest(self.staging, plan, complete=False)
        problems = validate_run(self.staging, require_complete=False)
        if problems:  # the run's own records: a bug in calbench, never to be reported as a result
            raise RunFolderError(f"the assembled records fail validation ({'; '.join(problems[:3])}); the cells "
                                 f"are kept in {self.staging / CELLS}")
        if derive is not None:
            derive(self.staging)
        write_manifest(self.staging, plan)
        shutil.rmtree(self.staging / CELLS)
        return self.swap_in()

    def swap_in(self, source: Path | None = None) -> Path:
        """Puts the complete folder ``source`` (default: the staging folder) in the target's place;
        the previous run, if any, is removed. Without ``renameat2`` (not Linux) the old run is moved
        aside first, so a kill between the two renames leaves it in ``.OUT.old``."""
        source = self.staging if source is None else source
        if self.target.exists():
            if not _exchange(source, self.target):
                old = self.beside("old")
                shutil.rmtree(old, ignore_errors=True)
                os.rename(self.target, old)
                os.rename(source, self.target)
                shutil.rmtree(old)
                return self.target
            shutil.rmtree(source)
        else:
            os.rename(source, self.target)
        return self.target

    def rebuild(self, derive: Callable[[Path], None]) -> Path:
        """Rewrites the derived files of the complete run in the target: a copy of the folder gets
        ``derive(copy)`` and takes the target's place in one swap, so a kill leaves the old files.
        ``run.json`` keeps its raw-file checksums as written by the run (a changed raw file is not
        blessed by a rebuild) and gains those of the derived files."""
        self.lock()
        work = self.beside("rebuild")
        shutil.rmtree(work, ignore_errors=True)
        try:
            shutil.copytree(self.target, work)
            derive(work)
            manifest_path = work / MANIFEST
            if manifest_path.is_file():
                manifest = json.loads(manifest_path.read_text())
                files = manifest.get("files", {})
                for path in sorted(p for p in work.iterdir() if p.is_file() and p.name != MANIFEST):
                    if path.name not in RAW_FILES:
                        files[path.name] = _file_entry(path)
                write_atomically(manifest_path, _json({**manifest, "files": files}))
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise
        return self.swap_in(work)

    def close(self) -> None:
        if self._lock is not None:
            release_lock(self._lock, self.lock_path)
            self._lock = None


def _json(doc: dict) -> bytes:
    return (json.dumps(doc, indent=2, default=str) + "\n").encode()


def write_raw(folder: Path, cells: list[Cell], env: dict) -> None:
    """The five raw CSV files of ``cells`` (in the given order) and ``env.json``."""
    for name, frame in frames(cells).items():
        write_atomically(folder / f"{name}.csv", frame.to_csv(index=False).encode())
    write_atomically(folder / "env.json", _json(env))


def _file_entry(path: Path) -> dict:
    """What ``run.json`` says of a file: sha256, size and, for a CSV file, its data rows."""
    rows = None
    if path.suffix == ".csv":
        with open(path, "rb") as handle:
            rows = max(sum(1 for _ in handle) - 1, 0)
    return {"sha256": sha256(path), "bytes": path.stat().st_size, "rows": rows}


def write_manifest(folder: Path, plan: Plan, complete: bool = True) -> None:
    """``run.json``: the plan and the sha256, size and data rows of every file in ``folder``;
    ``complete`` only once the derived files are written too (a resume swaps such a folder in)."""
    files = {path.name: _file_entry(path) for path in sorted(folder.iterdir())
             if path.is_file() and path.name != MANIFEST and not path.name.startswith(".")}
    write_atomically(folder / MANIFEST, _json({"format": FORMAT, "complete": complete, **plan.to_json(),
                                                "cells": len(plan.cells), "files": files}))


def read_plan(folder: Path) -> Plan:
    manifest = json.loads((Path(folder) / MANIFEST).read_text())
    return Plan(tuple(manifest["methods"]), tuple(manifest["cases"]), manifest["fingerprint"],
                tuple(manifest.get("rules", ("paper",))), manifest.get("repeats", 1),
                tuple(manifest.get("repeated", ())))


# --- validation --------------------------------------------------------------------------------


def validate_run(folder: str | Path, require_complete: bool = True) -> list[str]:
    """What is wrong with a run folder, one sentence each (``[]``: it is complete and consistent).

    Raises :class:`RunFolderError` when there is nothing to validate (no folder, no raw files)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RunFolderError(f"{folder}: not a complete run folder (no such folder)")
    missing = [name for name in RAW_FILES if not (folder / name).is_file()]
    if missing:
        raise RunFolderError(f"{folder}: not a complete run folder, missing {', '.join(missing)}")
    problems: list[str] = []
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError:
        return [f"no {MANIFEST}: the folder was not written by a complete calbench run, so nothing says which "
                f"methods and cases it should hold"]
    except ValueError as err:
        return [f"{MANIFEST} is not valid JSON ({err})"]
    if require_complete and manifest.get("complete") is not True:
        problems.append(f"{MANIFEST} says the run is not complete")
    for name in RAW_FILES:
        expected = manifest.get("files", {}).get(name)
        if expected is None:
            problems.append(f"{name} is not listed in {MANIFEST}")
        elif sha256(folder / name) != expected.get("sha256"):
            problems.append(f"{name} differs from its checksum in {MANIFEST} (changed or cut after the run: "
                            f"{(folder / name).stat().st_size} bytes, {expected.get('bytes')} written)")
    try:
        plan = read_plan(folder)
        tables = {name: read_raw(folder / f"{name}.csv", ()) for name in RECORD_KINDS}
        env = json.loads((folder / "env.json").read_text())
    except (KeyError, ValueError, pd.errors.ParserError) as err:
        return problems + [f"the raw files cannot be read ({type(err).__name__}: {err})"]
    if env.get("methods") != list(plan.methods) or env.get("cases") != len(plan.cases):
        problems.append(f"env.json (methods {env.get('methods')}, {env.get('cases')} cases) disagrees with {MANIFEST} "
                        f"(methods {list(plan.methods)}, {len(plan.cases)} cases)")
    return problems + _record_problems(plan, tables)


def _record_problems(plan: Plan, tables: dict[str, pd.DataFrame]) -> list[str]:
    tables = {name: (table if "repeat" in table.columns or name not in ("records", "params", "traces", "residuals")
                     else table.assign(repeat=0)) for name, table in tables.items()}  # written before --repeats
    records = tables["records"]
    problems = []
    needed = {"method", "case", "stop_rule", "status", *NON_NEGATIVE}
    absent = sorted(needed - set(records.columns))
    if absent:
        return [f"records.csv lacks the column(s) {', '.join(absent)}"]
    keys = list(zip(records["method"].astype(str), pd.to_numeric(records["case"], errors="coerce"),
                    records["stop_rule"].astype(str), pd.to_numeric(records["repeat"], errors="coerce")))
    expected = {(method, case, rule, repeat) for case, method, rule, repeat in plan.cells}
    seen = pd.Series(keys).value_counts()
    lacking = sorted(expected - set(keys), key=str)
    if lacking:
        def named(method: str, case: int, rule: str, repeat: int) -> str:
            again = f", repeat {repeat}" if plan.repeats > 1 else ""
            return f"{method} case {case} ({rule} rule{again})"
        problems.append(f"records.csv lacks {len(lacking)} of the {len(expected)} expected method × case records "
                        f"(first: {', '.join(named(*key) for key in lacking[:3])})")
    extra = [k for k in seen.index if k not in expected]
    if extra:
        problems.append(f"records.csv holds {len(extra)} records that {MANIFEST} does not list (first: {extra[0]})")
    repeated = [k for k, n in seen.items() if n > 1]
    if repeated:
        problems.append(f"records.csv repeats {len(repeated)} method × case records (first: {repeated[0]})")
    bad_status = sorted(set(records["status"].fillna("(empty)").astype(str)) - set(RECORD_STATUSES))
    if bad_status:
        problems.append(f"records.csv has unknown status(es) {', '.join(bad_status)}")
    reported = records[records["status"].isin(REPORTED_STATUSES)]
    for column in NON_NEGATIVE:
        values = pd.to_numeric(reported[column], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values) | (values < 0)
        if bad.any():
            row = reported.iloc[int(np.argmax(bad))]
            problems.append(f"records.csv: {column} must be a finite number ≥ 0 for a reported record, "
                            f"got {row[column]!r} for {row['method']} case {row['case']} ({int(bad.sum())} such)")
    usable = set(zip(reported["method"].astype(str), reported["case"], reported["stop_rule"].astype(str),
                     reported["repeat"]))
    problems += _companion_problems(tables, usable, reported)
    return problems


def _companion_problems(tables: dict[str, pd.DataFrame], usable: set, reported: pd.DataFrame) -> list[str]:
    """params, traces, residuals and cases rows that go with the reported records."""
    problems = []
    params = tables["params"]
    key = ["method", "case", "stop_rule", "repeat"]
    have = set(zip(params["method"].astype(str), params["case"], params["stop_rule"].astype(str),
                   params["repeat"])) if len(params) else set()
    if usable - have:
        problems.append(f"params.csv lacks the parameters of {len(usable - have)} reported records")
    cases = tables["cases"]
    split = cases.groupby("case")["role"].value_counts().unstack(fill_value=0) if len(cases) else pd.DataFrame()
    residuals = tables["residuals"]
    # one residual per validation sample, or the same number of each (x, y, z of a tracker reading)
    grouped = residuals.groupby(key)["sample"] if len(residuals) else None
    counts = grouped.size() if grouped is not None else pd.Series(dtype=int)
    samples = grouped.nunique() if grouped is not None else pd.Series(dtype=int)
    short = [key for key in usable
             if "validation" in split.columns and key[1] in split.index
             and (samples.get(key, 0) != split.loc[key[1], "validation"]
                  or counts.get(key, 0) % max(1, samples.get(key, 1)))]
    if short:
        problems.append(f"residuals.csv does not hold the residuals of every validation sample for {len(short)} "
                        f"reported records (first: {short[0][0]} case {short[0][1]})")
    traced = reported[reported["method"] != BEFORE]
    traces = tables["traces"]
    lengths = traces.groupby(key).size() if len(traces) else pd.Series(dtype=int)
    untraced = [(r.method, r.case) for r in traced.itertuples()
                if lengths.get((r.method, r.case, r.stop_rule, r.repeat), 0) != r.iterations + 1]
    if untraced:
        problems.append(f"traces.csv does not hold iterations + 1 rows for {len(untraced)} reported records "
                        f"(first: {untraced[0][0]} case {untraced[0][1]})")
    missing_cases = sorted(set(reported["case"]) - set(split.index))
    if missing_cases:
        problems.append(f"cases.csv lacks the split of case(s) {', '.join(map(str, missing_cases[:5]))}")
    optimum = tables["optimum"]
    solved = set(optimum["case"]) if "case" in optimum.columns else set()
    unsolved = sorted(set(reported["case"]) - solved)
    if unsolved:
        problems.append(f"optimum.csv lacks the reference optimum of case(s) {', '.join(map(str, unsolved[:5]))}")
    identify = tables["identify"]
    analysed = identify.groupby("case")["point"].nunique() if len(identify) else pd.Series(dtype=int)
    unanalysed = sorted(c for c in set(reported["case"]) if analysed.get(c, 0) != 2)
    if unanalysed:
        problems.append(f"identify.csv lacks the start and optimum analysis of case(s) "
                        f"{', '.join(map(str, unanalysed[:5]))}")
    return problems
