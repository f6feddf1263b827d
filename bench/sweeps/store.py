"""A sweep's folder: checkpoints of finished cells, and one Parquet store of every cell's records.

Layout of a sweep folder ``DIR``:

* ``sweep.toml`` — the sweep file as given; ``sweep.json`` — the parsed grid; ``plan.parquet`` — every
  planned cell's :class:`~bench.sweeps.spec.CellKey` (a rerun with another grid replaces them; the store keeps
  the cells of earlier grids, and the report reads only the planned ones).
* ``cells/<id>.json`` — the checkpoint of a finished cell not yet in the store, written atomically
  (temp file, fsync, rename) by the process that runs the sweep the moment the cell is back; a
  kill at any point leaves whole checkpoints only.
* ``store/<kind>.parquet`` — one table per record kind of :data:`bench.records.RECORD_KINDS`
  (records, params, traces, residuals, cases, optimum, identify), each row led by its cell's key
  columns (:data:`bench.sweeps.spec.KEY_COLUMNS`: the content id ``cell``, scenario, data, noise, model,
  method, case size, train fraction, stop rule, seed, case). pandas (``pd.read_parquet``) and
  DuckDB (``SELECT * FROM 'DIR/store/records.parquet'``) read it as it is.
* ``store/checksums.json`` — the sha256 of each Parquet file, checked whenever the store is read.
* ``env.json`` — where and how each invocation ran (backend, workers, versions, seconds).

:meth:`SweepStore.compact` merges the checkpoints into the store: the new store is written beside
the old one and swapped in with one ``rename`` (``renameat2`` exchange on Linux), then the merged
checkpoints are removed. A cell already in the store is never added again (a kill between the
swap and the removal leaves checkpoints that the next compaction drops), so every cell is in the
store exactly once. JSON and Parquet both keep float64 exactly, so a store holds the same numbers
whichever backend, worker count or sequence of interruptions produced it.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path

import pandas as pd

from bench.records import RECORD_KINDS, Cell, cell_rows, frame_of
from bench.storage.locks import release_lock, writer_lock
from bench.storage.run_folder import RunFolderError, _exchange, sha256, write_atomically
from bench.sweeps.spec import KEY_COLUMNS, CellKey

CELLS = "cells"
STORE = "store"
PLAN = "plan.parquet"
SWEEP_FILE = "sweep.toml"
SWEEP_JSON = "sweep.json"
ENV = "env.json"
LOCK = ".sweep.lock"
CHECKSUMS = "checksums.json"
"""The sha256 of each of the store's Parquet files, written into the store by the compaction that wrote them."""


class SweepStore:
    """The checkpoints and the Parquet store of one sweep folder (see the module docstring)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder).absolute()  # a plug-in that changes the working directory moves nothing
        self.cells = self.folder / CELLS
        self.store = self.folder / STORE
        self._lock: int | None = None

    # --- the writer's lock and leftovers -----------------------------------------------------

    def lock(self) -> None:
        """Takes the folder's writer lock (``flock``), so two sweeps cannot write one folder."""
        self._lock = writer_lock(self.folder / LOCK, self.folder)

    def close(self) -> None:
        if self._lock is not None:
            release_lock(self._lock, self.folder / LOCK)
            self._lock = None

    def __enter__(self) -> SweepStore:
        self.lock()
        self.clean()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def clean(self) -> None:
        """Removes what a killed writer can leave: temp files of atomic writes, a half-written store. A
        kill between the two renames of the fallback swap (no ``renameat2``) leaves the old store aside
        and none in place: it is put back (its cells were in no checkpoint any more)."""
        for leftover in (*self.cells.glob(".*.tmp"), *self.folder.glob(".*.tmp")):
            leftover.unlink(missing_ok=True)
        aside = self.folder / f".{STORE}.old"
        if aside.is_dir() and not self.store.exists():
            os.rename(aside, self.store)
        for name in (f".{STORE}.new", f".{STORE}.old"):
            shutil.rmtree(self.folder / name, ignore_errors=True)

    # --- cells -------------------------------------------------------------------------------

    def put(self, key: CellKey, cell: Cell) -> None:
        """Checkpoints one finished cell, atomically."""
        self.cells.mkdir(parents=True, exist_ok=True)
        doc = {"key": asdict(key), "cell": cell.to_json()}
        write_atomically(self.cells / f"{key.cell}.json", json.dumps(doc).encode())

    def checkpoints(self) -> list[Path]:
        return sorted(self.cells.glob("*.json")) if self.cells.is_dir() else []

    def stored_ids(self) -> set[str]:
        path = self.store / "records.parquet"
        if not path.is_file():
            return set()
        return set(pd.read_parquet(path, columns=["cell"])["cell"])

    def done_ids(self) -> set[str]:
        """The ids of every finished cell: in the store or checkpointed."""
        return self.stored_ids() | {path.stem for path in self.checkpoints()}

    # --- the store ---------------------------------------------------------------------------

    def tables(self) -> dict[str, pd.DataFrame]:
        """The store's tables (empty ones for a store not written yet), each file checked against the checksum the
        compaction wrote beside it (:data:`CHECKSUMS`): an edited or truncated store is a :class:`RunFolderError`,
        never read as data. A store written before the checksums has none and is read as it is."""
        self._check_checksums()
        out = {}
        for name, kind in RECORD_KINDS.items():
            path = self.store / f"{name}.parquet"
            out[name] = pd.read_parquet(path) if path.is_file() else frame_of(kind, [], KEY_COLUMNS)
        return out

    def _check_checksums(self) -> None:
        path = self.store / CHECKSUMS
        if not path.is_file():
            return
        try:
            expected = json.loads(path.read_text())
        except ValueError as err:
            raise RunFolderError(f"{path}: not valid JSON ({err}); the store cannot be checked") from None
        for name, digest in expected.items():
            file = self.store / name
            if not file.is_file() or sha256(file) != digest:
                state = "is missing" if not file.is_file() else "differs from the checksum the sweep wrote"
                raise RunFolderError(f"{file} {state} (changed after the sweep wrote it): its records cannot be "
                                     f"trusted; delete {self.store} and run the sweep again to compute them")

    def compact(self) -> int:
        """Merges the checkpoints into the store (a cell already there is not added twice) and removes
        them; returns how many cells were added."""
        paths = self.checkpoints()
        if not paths:
            return 0
        have = self.stored_ids()
        rows: dict[str, list] = {name: [] for name in RECORD_KINDS}
        added: set[str] = set()
        for path in paths:
            try:
                doc = json.loads(path.read_text())
                key, cell = doc["key"], Cell.from_json(doc["cell"])
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise RunFolderError(f"{path}: unreadable checkpoint ({err}); delete it and rerun the sweep to "
                                     f"compute that cell again") from None
            if key["cell"] in have or key["cell"] in added:
                continue
            added.add(key["cell"])
            for name, part in cell_rows(cell).items():
                rows[name] += [{**key, **row} for row in part]
        old = self.tables()
        new = self.folder / f".{STORE}.new"
        new.mkdir(parents=True)
        for name, kind in RECORD_KINDS.items():
            frame = frame_of(kind, rows[name], KEY_COLUMNS)
            if not len(old[name]):
                merged = frame
            elif not len(frame):  # an empty frame would turn the old integer columns into floats
                merged = old[name]
            else:
                merged = pd.concat([old[name], frame], ignore_index=True)
            merged = merged.reindex(columns=list(dict.fromkeys([*old[name].columns, *frame.columns])))
            merged.to_parquet(new / f"{name}.parquet", index=False, engine="pyarrow")
        checksums = {path.name: sha256(path) for path in sorted(new.glob("*.parquet"))}
        (new / CHECKSUMS).write_text(json.dumps(checksums, indent=2) + "\n")
        for path in new.iterdir():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())
        if self.store.exists():
            if not _exchange(new, self.store):
                old_dir = self.folder / f".{STORE}.old"
                os.rename(self.store, old_dir)
                os.rename(new, self.store)
            shutil.rmtree(new if new.exists() else self.folder / f".{STORE}.old", ignore_errors=True)
        else:
            os.rename(new, self.store)
        for path in paths:
            path.unlink(missing_ok=True)
        return len(added)


def write_json(path: Path, doc: dict) -> None:
    write_atomically(path, (json.dumps(doc, indent=2, default=str) + "\n").encode())
