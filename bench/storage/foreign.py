"""Foreign files: what calbench did not write in a folder that ``--force`` is about to replace or discard.

``--force`` replaces a run folder (or a calibration) and discards an interrupted run's staging folder; a file in
them that calbench did not write (a note, a copy of the data, a link) would go with them, so it is named first and
removed only with ``--force-foreign``. calbench's own files in a run folder are those its ``run.json`` lists (the
manifest lists every file a complete run wrote, the derived ones included; ``calbench report`` adds what it
rebuilds), the names of a run's files (:data:`RUN_FILES`, :data:`DERIVED`: a staging folder has no such list yet),
the checkpoints in ``cells/``, what a kill leaves (the temporary files ``.NAME.XXXXXXXX.tmp``, a companion's
``.NAME.lock``, ``NAME.part`` of a file of calbench's) and, recursively, the run folders inside (a table's
companions ``sessions/`` and ``wide-box/``) with their staging folders (``.NAME.partial``, ``.NAME.rebuild``,
``.NAME.old``). Anything else is foreign, and so is every symbolic link: calbench writes none.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path

from bench.records import RECORD_KINDS
from bench.storage.errors import RunFolderError

MANIFEST = "run.json"
CELLS = "cells"
RUN_FILES = frozenset({f"{kind}.csv" for kind in RECORD_KINDS} | {"env.json", MANIFEST})
DERIVED = re.compile(r"(?:table\d+|friedman|ranks|verdicts)\.(?:md|csv)|fig\d+\.(?:png|svg)|report\.md"
                     r"|diagnose\.json|baseline(?:-sessions)?-records\.csv")
"""The derived files of ``calbench run`` and ``table`` (bench.reporting: tables, figures, report, the copies of
``--diagnosis`` and ``--baseline``), for a staging folder whose ``run.json`` does not list them yet."""
CHECKPOINT = re.compile(r"case\d{5}-[A-Za-z0-9_-]+\.json")  # bench.storage.run_folder.CellStore.path
LEFT_BY_A_KILL = re.compile(r"\..+\.(?:tmp|lock)")  # write_atomically's temporary files, a companion's lock
STAGING = re.compile(r"\..+\.(?:partial|rebuild|old)")  # a companion's staging folder
SHOWN = 5


def foreign_files(folder: Path, own: Callable[[str], bool] | None = None) -> list[str]:
    """The paths, relative to ``folder`` and sorted, of what calbench did not write in it: with ``own``, a flat
    folder whose own files are the names ``own`` accepts (and a kill's leftovers); without, a run folder or its
    staging folder (the module's rules). A foreign folder is named by its files, or as ``NAME/`` when empty."""
    found: list[str] = []
    if folder.is_dir() and not folder.is_symlink():
        _walk(folder, "", own, found)
    return found


def _walk(folder: Path, prefix: str, own: Callable[[str], bool] | None, found: list[str]) -> None:
    listed = _listed(folder) if own is None else set()
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        name, path = entry.name, Path(entry.path)
        if entry.is_symlink():
            found.append(prefix + name)
        elif entry.is_dir():
            if own is None and name == CELLS:
                _walk(path, f"{prefix}{name}/", lambda n: CHECKPOINT.fullmatch(n) is not None, found)
            elif own is None and (STAGING.fullmatch(name) or is_run_folder(path)):
                _walk(path, f"{prefix}{name}/", None, found)
            else:
                _everything(path, f"{prefix}{name}/", found)
        elif not (LEFT_BY_A_KILL.fullmatch(name) or _own(name, own, listed)
                  or name.endswith(".part") and _own(name.removesuffix(".part"), own, listed)):
            found.append(prefix + name)


def _own(name: str, own: Callable[[str], bool] | None, listed: set[str]) -> bool:
    return own(name) if own is not None else name in listed or name in RUN_FILES or DERIVED.fullmatch(name) is not None


def _everything(folder: Path, prefix: str, found: list[str]) -> None:
    before = len(found)
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        inside = Path(root).relative_to(folder)
        found += sorted(prefix + str(inside / name) if str(inside) != "." else prefix + name
                        for name in files + [d for d in dirs if os.path.islink(os.path.join(root, d))])
    if len(found) == before:
        found.append(prefix)


def _listed(folder: Path) -> set[str]:
    """The files the folder's ``run.json`` lists (none where it has none, or one that does not read)."""
    try:
        files = json.loads((folder / MANIFEST).read_text()).get("files", {})
    except (OSError, ValueError, AttributeError):
        return set()
    return set(files) if isinstance(files, dict) else set()


def is_run_folder(path: Path) -> bool:
    return (path / MANIFEST).is_file() or ((path / "records.csv").is_file() and (path / "env.json").is_file())


def refuse_foreign(folder: Path, what: str, allowed: bool, own: Callable[[str], bool] | None = None) -> None:
    """A :class:`RunFolderError` naming up to :data:`SHOWN` of :func:`foreign_files` (``what``: ``folder`` for the
    message) where there are any and ``allowed`` (``--force-foreign``) is not given."""
    found = [] if allowed else foreign_files(folder, own)
    if found:
        shown = ", ".join(found[:SHOWN]) + (f" and {len(found) - SHOWN} more" if len(found) > SHOWN else "")
        raise RunFolderError(f"{what} holds {len(found)} file(s) that calbench did not write ({shown}), which would "
                             f"go with it; pass --force-foreign to remove them as well, or move them out first")
