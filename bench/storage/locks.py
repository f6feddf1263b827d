"""The writer's lock beside a folder: an exclusive ``flock`` on ``.NAME.lock``, whose file goes when the lock does.

calbench follows no symbolic link for its lock and staging files: the lock is opened with ``O_NOFOLLOW``, and a
link where a lock or a staging folder goes is refused (:func:`refuse_link`), so that neither the lock nor a
discarded staging folder ever reaches a file outside ``--out``'s folder.

Why this is not ``filelock`` (issue 32 asked; checked on filelock 4.7.0, the version torch installs here). The lock
must (1) refuse a symbolic link at the lock path, (2) fail at once, with calbench's one-line message, when another
process writes, (3) leave no ``.NAME.lock`` once the writer ends and (4) be released by the kernel when a writer is
killed. ``filelock.UnixFileLock`` (``timeout=0``) keeps (1) (it opens with ``O_NOFOLLOW``: ``OSError`` ELOOP on an
existing or a dangling link, the target untouched), (2) (``filelock.Timeout``, also for a second holder in one
process) and (4), but not (3): its file stays after ``release()`` by design ("the file stays in place on release so
waiters share the same inode"; ``preserve_lock_file`` only governs Windows' unlink). Removing the file ourselves
while holding, as :func:`release_lock` does, breaks (2) in the race :func:`writer_lock` handles: a writer that
opened the file just before the holder removed it then locks the removed inode, which filelock rightly does not
count as held (``st_nlink == 0``), and with ``timeout=0`` gives up with ``Timeout``, i.e. "another calbench process
is writing" about a writer that has finished (reproduced by forcing that interleaving; ``timeout=0.2`` retries and
succeeds, so avoiding it means a blocking acquisition), and checking that the path is still the held file needs the
descriptor filelock keeps private. ``filelock.SoftFileLock`` keeps (3) (its marker is the lock) but reports a link at
the path as ``Timeout`` (contention, not a refusal) and replaces (4) with a heuristic: a killed holder's marker is
broken by checking its process id and start time, which cannot be decided for a holder on another host or in
another PID namespace sharing the folder. So the lock stays these ~40 lines of ``fcntl``;
``tests/test_locks.py`` checks the four properties and that filelock's native lock still leaves its file (when it
stops, replace this module by it)."""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

from bench.storage.errors import RunFolderError


def writer_lock(lock_path: Path, target: Path) -> int:
    """Takes the exclusive ``flock`` at ``lock_path`` (created with its folders) for writing ``target`` and
    returns its handle; a :class:`RunFolderError` when ``target`` is a file, the lock cannot be created, is a symbolic
    link or another process holds it."""
    if target.exists() and not target.is_dir():
        raise RunFolderError(f"--out {target} is a file, not a folder; choose another --out")
    while True:
        try:
            lock_path.parent.mkdir(parents=True, exist_ok=True)
            handle = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as err:
            if err.errno == errno.ELOOP:
                refuse_link(lock_path)
            raise RunFolderError(f"cannot write beside --out {target}: {err.strerror or err}") from None
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(handle)
            raise RunFolderError(f"another calbench process is writing {target} (lock {lock_path}); "
                                 f"wait for it or choose another --out") from None
        if _is_the_file_at(handle, lock_path):
            return handle
        os.close(handle)  # the holder removed it as it let go (release_lock): lock the path's file afresh


def _is_the_file_at(handle: int, path: Path) -> bool:
    """Whether the open file ``handle`` is still the file at ``path`` (not unlinked or replaced since it was opened)."""
    try:
        return os.fstat(handle).st_ino == os.lstat(path).st_ino
    except FileNotFoundError:
        return False


def refuse_link(path: Path) -> None:
    """A :class:`RunFolderError` naming ``path`` where it is a symbolic link (a lock or staging file of calbench)."""
    if path.is_symlink():
        raise RunFolderError(f"{path} is a symbolic link; calbench does not follow links for its lock and staging "
                             f"files; remove it")


def release_lock(handle: int, lock_path: Path) -> None:
    """Lets go of :func:`writer_lock`'s lock and removes its file, so no ``.NAME.lock`` stays beside a folder. The
    file is unlinked while the lock is held, and a process that opened it meanwhile finds, once it holds the lock,
    that the path is no longer its file and opens the path again (:func:`writer_lock`), so two writers never hold
    locks on two files of one path."""
    try:
        if _is_the_file_at(handle, lock_path):
            lock_path.unlink(missing_ok=True)
    finally:
        os.close(handle)
